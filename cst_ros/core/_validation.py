"""Input checks shared by the core: every public function validates at its boundary.

All checks raise ``ValueError`` naming the argument and what was expected, so a node
can turn them into an error reply verbatim. Arrays and numbers are coerced (``as_batch``,
``positive``, ...: "name: expected ..."); values decoded from JSON, where a bool is no
number and a string no list, are taken only as they are (``json_names``, ``json_numbers``,
...: "name must be ...").
"""

from __future__ import annotations

import json
import math
from collections.abc import Collection, Sequence

import numpy as np

# The magnitude bound of what a node accepts (msg_docs/README.md, "Limits"): states,
# actions and model inputs are physical quantities of order 1-100 (m, rad, m/s, N); 1e6
# keeps squared distances, RK4 stages and LWR kernels far from overflow, which at 1e308
# turned into IndexErrors deep in the KD-tree instead of a reason the sender can act on.
MAX_ABS = 1e6
# The rows of one batch message a node accepts (msg_docs/README.md, "Limits"; the nodes'
# decoders apply it, cst_ros/ros/arrays.py): 10^6 rows of 5 columns is a 40 MB message.
# Here, in the core, because the sample limit of every command derives from it
# (config.MAX_SAMPLES, config.sample_limit): the graph's largest request per sample is
# Algorithm 1's, every sample's successors under each of the |A| actions.
MAX_ROWS = 1_000_000


def as_batch(
    name: str,
    value: object,
    dim: int | None = None,
    allow_empty: bool = False,
    *,
    rows: int | None = None,
    check_finite: bool = True,
    max_abs: float | None = None,
) -> np.ndarray:
    """Return ``value`` as a float64 array of shape (n, dim), finite unless told not.

    A 1-D input of length ``dim`` is accepted as a batch of one. ``rows`` requires n,
    ``max_abs`` bounds |x| (the limits a node applies to what it receives).
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a numeric array, got {type(value).__name__}") from exc
    if arr.ndim == 1 and dim is not None and arr.shape[0] == dim:
        arr = arr[None, :]
    want = f"({'n' if rows is None else rows}, {'d' if dim is None else dim})"
    if arr.ndim != 2:
        hint = " (use x[None, :] for a single state)" if arr.ndim == 1 else ""
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}{hint}")
    if dim is not None and arr.shape[1] != dim:
        # both phrasings: the core's errors said the first, the wire's the second
        raise ValueError(
            f"{name}: expected {dim} columns (expected shape {want}, got {arr.shape})"
        )
    if rows is not None and arr.shape[0] != rows:
        raise ValueError(f"{name}: expected shape {want}, got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name}: empty batch, expected shape {want} with n >= 1")
    if check_finite and not np.isfinite(arr).all():
        raise ValueError(f"{name}: {_describe_bad_rows(arr)}, expected finite values")
    if max_abs is not None and arr.size and np.abs(arr).max() > max_abs:
        big = np.flatnonzero((np.abs(arr) > max_abs).any(axis=1))
        raise ValueError(
            f"{name}: {big.size} row(s) exceed the magnitude bound |x| <= "
            f"{max_abs:g} (first: row {big[0]}, max |x| = {np.abs(arr).max():.3g})"
        )
    return arr


def _describe_bad_rows(x: np.ndarray) -> str:
    bad_rows = np.flatnonzero(~np.isfinite(x).all(axis=1))
    shown = ", ".join(str(i) for i in bad_rows[:5])
    more = f" (+{bad_rows.size - 5} more)" if bad_rows.size > 5 else ""
    return f"contains NaN/inf in {bad_rows.size} row(s) (rows {shown}{more})"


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


# -- values decoded from JSON ----------------------------------------------------------------
def shown(value: object) -> str:
    """``value`` as an error text quotes it: JSON, at most 80 characters."""
    text = json.dumps(value) if not isinstance(value, str) else repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def is_json_number(value: object) -> bool:
    """A finite int or float, not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def json_names(
    name: str,
    value: object,
    *,
    max_count: int,
    max_chars: int,
    allow_empty: bool = False,
    within: Sequence[str] | None = None,
    within_name: str = "",
) -> list:
    """``value`` as a list of distinct non-empty strings (of ``within`` if given)."""
    v = value
    if not isinstance(v, list) or not all(isinstance(n, str) for n in v):
        raise ValueError(f"{name} must be a list of strings, got {shown(v)}")
    if not allow_empty and not v:
        raise ValueError(f"{name} must not be empty")
    if len(v) > max_count:
        raise ValueError(f"{name} has {len(v)} entries, at most {max_count}")
    if any(not n or len(n) > max_chars for n in v):
        raise ValueError(f"{name} entries must be 1-{max_chars} characters")
    if within is None and len(set(v)) != len(v):
        raise ValueError(f"{name} has duplicate names {v}")
    if within is not None and (any(n not in within for n in v) or len(set(v)) != len(v)):
        raise ValueError(f"{name} must be distinct names of {within_name} {list(within)}, got {v}")
    return v


def json_numbers(
    name: str, value: object, *, bound: float = MAX_ABS, length: int | None = None
) -> list:
    """``value`` as a non-empty list of finite numbers with |x| <= ``bound``."""
    v = value
    if not isinstance(v, list) or not v or not all(is_json_number(x) for x in v):
        raise ValueError(f"{name} must be a non-empty list of finite numbers, got {shown(v)}")
    if length is not None and len(v) != length:
        raise ValueError(f"{name} has {len(v)} entries, expected {length}")
    if any(abs(x) > bound for x in v):
        raise ValueError(f"{name} exceeds the magnitude bound {bound:g}")
    return v


def json_integer(name: str, value: object, low: int = 0, high: int | None = None) -> int:
    """``value`` as an int (not a bool) in [low, high]."""
    ok = isinstance(value, int) and not isinstance(value, bool)
    if not ok or value < low or (high is not None and value > high):
        want = (
            "a non-negative integer"
            if low == 0 and high is None
            else f"an integer in [{low}, {high}]"
            if high is not None
            else f"an integer >= {low}"
        )
        raise ValueError(f"{name} must be {want}, got {shown(value)}")
    return value


def json_bool(name: str, value: object) -> bool:
    """``value`` as a JSON true or false."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be true or false, got {shown(value)}")
    return value


def json_choice(name: str, value: object, choices: Collection[str], want: str = "") -> str:
    """``value`` as one of ``choices`` (``want``: how the error names them)."""
    if not isinstance(value, str) or value not in choices:
        want = want or f"one of {list(choices)}"
        raise ValueError(f"{name} must be {want}, got {shown(value)}")
    return value
