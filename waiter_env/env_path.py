"""Nearest point of the wrist path to a wrist position: the path state in the env's torque mode."""
from __future__ import annotations

import numpy as np

from .path import WristPath


class PathProjector:
    """s* = argmin_s |r_W(s) - r| on [0, 1]: a dense table, then Newton steps on (r_W - r) . r_W'.

    Args:
        path: the wrist path.
        n_table: table points over [0, 1].
    """

    def __init__(self, path: WristPath, n_table: int = 1001):
        self.path = path
        self.s_table = np.linspace(0.0, 1.0, n_table)
        self.r_table = path.position(self.s_table)

    def project(self, r) -> tuple[float, float]:
        """(s*, distance in m) for the point r (3,) m."""
        r = np.asarray(r, float)
        s = float(self.s_table[np.argmin(np.sum((self.r_table - r) ** 2, axis=1))])
        for _ in range(3):
            e, t, c = self.path.position(s) - r, self.path.tangent(s), self.path.curvature_vector(s)
            s = float(np.clip(s - (e @ t) / (t @ t + e @ c), 0.0, 1.0))
        return s, float(np.linalg.norm(self.path.position(s) - r))

    def rate(self, s: float, v) -> float:
        """s_dot in 1/s whose path velocity r_W'(s) s_dot best matches the wrist velocity v (3,) m/s."""
        t = self.path.tangent(s)
        return float(t @ np.asarray(v, float) / (t @ t))
