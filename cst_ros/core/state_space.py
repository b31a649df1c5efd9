"""What Algorithm 2 knows of a task's states: its variables, which are angles, and the
common subspace S_c they span.

Below both the systems (a System names its StateSpace) and the inter-state mapping
(which matches patterns in it), so neither imports the other.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from collections.abc import Sequence

    from numpy.typing import ArrayLike


@dataclass(frozen=True)
class StateSpace:
    """What Algorithm 2 needs to know of a task's states.

    state_names : names of the state variables, in order.
    angle_names : the variables that are angles [rad], wrapped to [-pi, pi).
    subspace : the variables spanning the common subspace S_c, in matching order.
    """

    state_names: tuple
    angle_names: tuple = ()
    subspace: tuple = field(default=())

    def __post_init__(self):
        object.__setattr__(self, "state_names", tuple(self.state_names))
        object.__setattr__(self, "angle_names", tuple(self.angle_names))
        object.__setattr__(self, "subspace", tuple(self.subspace))
        for n in self.angle_names + self.subspace:
            if n not in self.state_names:
                raise ValueError(
                    f"subspace variable {n!r} is not a state variable; "
                    f"expected one of {list(self.state_names)}"
                )
        if len(set(self.subspace)) != len(self.subspace):
            raise ValueError(f"subspace: duplicate variables in {list(self.subspace)}")

    @property
    def dim(self) -> int:
        return len(self.state_names)

    def _idx(self, names):
        return [self.state_names.index(n) for n in names]

    def embed(self, states: ArrayLike, names: Sequence[str] | None = None) -> np.ndarray:
        """Columns ``names`` of states (n, d) with each angle as (cos, sin): (n, d')."""
        names = self.state_names if names is None else names
        cols = []
        for n in names:
            c = states[:, self.state_names.index(n)]
            cols += [np.cos(c), np.sin(c)] if n in self.angle_names else [c]
        return np.stack(cols, axis=1)

    def unembed(self, z: ArrayLike) -> np.ndarray:
        """Inverse of ``embed`` over all state variables (angles by atan2)."""
        out, j = np.empty((z.shape[0], self.dim)), 0
        for i, n in enumerate(self.state_names):
            if n in self.angle_names:
                out[:, i] = np.arctan2(z[:, j + 1], z[:, j])
                j += 2
            else:
                out[:, i] = z[:, j]
                j += 1
        return out

    def difference(self, a: ArrayLike, b: ArrayLike) -> np.ndarray:
        """a - b with angle columns wrapped to [-pi, pi): same shape as a."""
        return wrap_angles(np.asarray(a, dtype=np.float64) - b, self._idx(self.angle_names))


def wrap_angles(x: np.ndarray, columns: Sequence[int] | np.ndarray) -> np.ndarray:
    """x (..., d) with its last-axis ``columns`` wrapped to [-pi, pi), in place; returns x."""
    if len(columns):
        x[..., columns] = (x[..., columns] + np.pi) % (2 * np.pi) - np.pi
    return x
