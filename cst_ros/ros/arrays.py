"""numpy <-> ROS message conversion for state batches and joint states.

Wire layout of a batch in ``std_msgs/msg/Float64MultiArray``
------------------------------------------------------------
A ``(n, d)`` float64 array ``x`` is sent as::

    layout.dim[0] = {label: 'batch', size: n, stride: n*d}
    layout.dim[1] = {label: 'dim',   size: d, stride: d}
    layout.dim[2:] = tags: {label: <text>, size: 1, stride: 1}   (optional)
    layout.data_offset = 0
    data = x.ravel(order='C')            (row-major, n*d values)

Tags carry metadata (e.g. the RPC request id) without changing the data
shape: a trailing dimension of size 1 and stride 1 keeps the layout valid in
the sense of ``MultiArrayLayout`` (``dim[i].stride`` is the product of the
sizes from ``i`` on), so generic tools still read an ``(n, d)`` array.

Conversion copies the data once (numpy buffer -> ``array.array('d')``); the
generated message setters take ``array.array`` without the per-element checks
they run on lists, and reading back is a zero-copy ``np.frombuffer``.
"""

from __future__ import annotations

import array
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from cst_ros.core._validation import MAX_ROWS, as_batch

BATCH_LABEL = "batch"
DIM_LABEL = "dim"

# Limits every cst_ros node applies to the batches it receives (msg_docs/README.md,
# "Limits"); the magnitude bound MAX_ABS and the row limit MAX_ROWS are the core's
# (core/_validation.py), which checks task descriptions against the one and derives the
# sample limit of every command from the other (core/config.py, MAX_SAMPLES).
# Psi weights are no physical quantities and may legitimately be larger than states;
# a Psi beyond 1e12 comes from a diverged fit or a wrong sender.
MAX_ABS_PSI = 1e12
MAX_COLS = 4096  # Psi of the 105 squashed4 features is the widest row in the graph


def _to_double_array(values: np.ndarray) -> array.array:
    # One memcpy through the buffer protocol; the setter accepts array.array
    # as is, whereas a list would be checked element by element in Python.
    out = array.array("d")
    flat = np.ascontiguousarray(values, dtype=np.float64).reshape(-1)
    if flat.size:
        out.frombytes(memoryview(flat).cast("B"))
    return out


def batch_to_msg(
    states: ArrayLike,
    *,
    tags: Iterable[str] = (),
    dim: int | None = None,
    allow_empty: bool = False,
    check_finite: bool = True,
    msg: Float64MultiArray | None = None,
) -> Float64MultiArray:
    """Pack a ``(n, d)`` batch into a ``Float64MultiArray`` (layout: module docstring).

    Parameters
    ----------
    states : array_like, shape (n, d)
    tags : iterable of str
        Labels of extra size-1 dimensions appended after ``batch`` and ``dim``.
    dim, allow_empty, check_finite
        As in :func:`cst_ros.core._validation.as_batch`.
    msg : Float64MultiArray, optional
        Message to fill in place (saves an allocation in publish loops).
    """
    x = as_batch("states", states, dim, allow_empty, check_finite=check_finite)
    n, d = x.shape
    msg = Float64MultiArray() if msg is None else msg
    msg.layout.data_offset = 0
    msg.layout.dim = [
        MultiArrayDimension(label=BATCH_LABEL, size=n, stride=n * d),
        MultiArrayDimension(label=DIM_LABEL, size=d, stride=d),
    ] + [MultiArrayDimension(label=str(tag), size=1, stride=1) for tag in tags]
    msg.data = _to_double_array(x)
    return msg


def msg_tags(msg: Float64MultiArray) -> list:
    """Labels of the tag dimensions (``layout.dim[2:]``) of a batch message."""
    return [d.label for d in msg.layout.dim[2:]]


def msg_to_batch(
    msg: Float64MultiArray,
    *,
    dim: int | None = None,
    rows: int | None = None,
    allow_empty: bool = False,
    check_finite: bool = True,
    max_abs: float | None = None,
    max_rows: int = MAX_ROWS,
    max_cols: int = MAX_COLS,
) -> np.ndarray:
    """Unpack a batch message into a float64 ``(n, d)`` array.

    The layout must be the one in the module docstring, with at most
    ``max_rows`` rows and ``max_cols`` columns; anything else raises
    ``ValueError`` naming the expected layout. The result is a view of the
    message buffer (no copy); it stays valid after the message is dropped.
    """
    dims = msg.layout.dim
    if len(dims) < 2 or dims[0].label != BATCH_LABEL or dims[1].label != DIM_LABEL:
        got = [d.label for d in dims[:2]]
        raise ValueError(
            f"batch layout: expected dim labels ['{BATCH_LABEL}', "
            f"'{DIM_LABEL}', tags...], got {got}"
        )
    n, d = dims[0].size, dims[1].size
    if n > max_rows or d > max_cols:
        raise ValueError(
            f"batch layout: shape ({n}, {d}) exceeds the limit of {max_rows} rows "
            f"and {max_cols} columns"
        )
    if msg.layout.data_offset != 0:
        raise ValueError(f"batch layout: expected data_offset 0, got {msg.layout.data_offset}")
    if dims[0].stride != n * d or dims[1].stride != d:
        raise ValueError(
            f"batch layout: expected strides ({n * d}, {d}) for shape ({n}, {d}), "
            f"got ({dims[0].stride}, {dims[1].stride})"
        )
    for tag in dims[2:]:
        if tag.size != 1 or tag.stride != 1:
            raise ValueError(
                f"batch layout: tag '{tag.label}' must have size 1 and stride 1, "
                f"got size {tag.size}, stride {tag.stride}"
            )
    if len(msg.data) != n * d:
        raise ValueError(
            f"batch layout: shape ({n}, {d}) needs {n * d} values, got {len(msg.data)}"
        )
    x = np.frombuffer(msg.data, dtype=np.float64).reshape(n, d) if n * d else np.empty((n, d))
    return as_batch(
        "states", x, dim, allow_empty, rows=rows, check_finite=check_finite, max_abs=max_abs
    )


def joint_state_msg(
    names: Sequence[str],
    position: ArrayLike,
    velocity: ArrayLike | None = None,
    effort: ArrayLike | None = None,
    stamp: Any = None,
) -> JointState:
    """Build a ``sensor_msgs/JointState`` for one state (ros2_control style).

    Parameters
    ----------
    names : sequence of str, length J
    position : array_like, shape (J,)
        m or rad.
    velocity, effort : array_like, shape (J,), optional
        m/s or rad/s; N or Nm. Omitted fields are left empty, as allowed by
        the message definition.
    stamp : builtin_interfaces/Time, optional
    """
    names = list(names)
    msg = JointState(name=names)
    if stamp is not None:
        msg.header.stamp = stamp
    for field, values in (("position", position), ("velocity", velocity), ("effort", effort)):
        if values is None:
            continue
        v = np.asarray(values, dtype=np.float64)
        if v.shape != (len(names),):
            raise ValueError(
                f"joint state {field}: expected shape ({len(names)},) for joints "
                f"{names}, got {v.shape}"
            )
        if not np.isfinite(v).all():
            raise ValueError(f"joint state {field}: expected finite values, got {v.tolist()}")
        setattr(msg, field, _to_double_array(v))
    return msg
