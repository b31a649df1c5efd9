"""Input checks shared by the core: every public function validates at its boundary.

All checks raise ``ValueError`` naming the argument and what was expected, so a node
can turn them into an error reply verbatim.
"""

from __future__ import annotations

import numpy as np


def as_batch(
    name: str, value: object, dim: int | None = None, allow_empty: bool = False
) -> np.ndarray:
    """Return ``value`` as a finite float64 array of shape (n, dim).

    A 1-D input of length ``dim`` is accepted as a batch of one.
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(value).__name__}") from exc
    if arr.ndim == 1 and dim is not None and arr.shape[0] == dim:
        arr = arr[None, :]
    if arr.ndim != 2:
        want = f"(n, {dim})" if dim is not None else "(n, d)"
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if dim is not None and arr.shape[1] != dim:
        raise ValueError(f"{name}: expected {dim} columns, got shape {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name}: empty batch (shape {arr.shape}); at least one row is needed")
    if not np.all(np.isfinite(arr)):
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ValueError(f"{name}: contains {bad} NaN/inf value(s)")
    return arr


def as_vector(name: str, value: object, length: int | None = None) -> np.ndarray:
    """Return ``value`` as a finite 1-D float64 array (of ``length`` if given)."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric vector, got {type(value).__name__}") from exc
    if arr.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D vector, got shape {arr.shape}")
    if length is not None and arr.shape[0] != length:
        raise ValueError(f"{name}: expected length {length}, got {arr.shape[0]}")
    if arr.shape[0] == 0:
        raise ValueError(f"{name}: empty vector")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN/inf")
    return arr


def positive(name: str, value: object, allow_zero: bool = False) -> float:
    """Return ``value`` as float after checking it is finite and > 0 (or >= 0)."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a number, got {value!r}") from exc
    ok = np.isfinite(v) and (v >= 0 if allow_zero else v > 0)
    if not ok:
        raise ValueError(
            f"{name}: expected a finite number {'>=' if allow_zero else '>'} 0, got {value!r}"
        )
    return v


def positive_int(name: str, value: object, minimum: int = 1) -> int:
    """Return ``value`` as int after checking it is an integer >= ``minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        if not (isinstance(value, float) and value.is_integer()):
            raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    v = int(value)
    if v < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {value!r}")
    return v


def in_unit_interval(name: str, value: object) -> float:
    """Return ``value`` as float after checking 0 <= value < 1 (a discount factor)."""
    return _in_unit(name, value, closed=False)


def in_closed_unit_interval(name: str, value: object) -> float:
    """Return ``value`` as float after checking 0 <= value <= 1 (a share)."""
    return _in_unit(name, value, closed=True)


def _in_unit(name, value, closed):
    want = f"a number in [0, 1{']' if closed else ')'}"
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected {want}, got {value!r}") from exc
    if not (0.0 <= v <= 1.0 if closed else 0.0 <= v < 1.0):
        raise ValueError(f"{name}: expected {want}, got {value!r}")
    return v


def check_fitted(obj: object, attr: str, what: str) -> None:
    """Raise a ValueError if ``obj`` has not been fitted yet."""
    if getattr(obj, attr, None) is None:
        raise ValueError(f"{what}: not fitted yet; call fit(...) first")
