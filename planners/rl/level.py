"""The level-tray path of one known world on an s-grid, for the RL interfaces that move along it
(the residual's and the path env's): the level wrist q(s) with its s-derivatives, the tray's tilt
map, and the nominal model's joints and specific forces at a commanded chain state."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from waiter_env.scenario import Scenario

G = 9.81


class LevelGeometry:
    """The level-tray joint path q(s), q'(s), q''(s) (6,) and the tilt map (3, 2) on ``n_grid``
    points of s, from the nominal model of ``known`` (what a method knows, never the truth).

    Args:
        known: the scenario as the method knows it.
        n_grid: s-grid points.
    """

    def __init__(self, known: Scenario, n_grid: int = 1001):
        from ..toppra_baseline import LevelTrayPath

        self.known = known
        self.model = known.robot_model()
        self.mu = float(known.cups.mu)
        self.jerk_max = np.asarray(known.limits.chain_jerk_max, float)
        self.path = LevelTrayPath(self.model, known.wrist_path())
        self.s_grid = np.linspace(0.0, 1.0, n_grid)
        self.q_l, self.q_l1, self.q_l2 = (self.path(self.s_grid, k) for k in range(3))  # (n, 6) each
        self.tilt_map = np.array([self._tilt_map(q) for q in self.q_l])  # (n, 3, 2)

    def _tilt_map(self, q: np.ndarray) -> np.ndarray:
        """(3, 2): wrist offsets per unit rotation of E about its own x and y axes."""
        m = self.model
        J = pin.computeFrameJacobian(m.model, m.data, np.asarray(q, float), m.tray_frame, pin.LOCAL)
        return np.linalg.solve(J[3:6, 3:6], np.eye(3)[:, :2])

    def level(self, s: float):
        """Level-tray q, q', q'' (6,) each and the tilt map (3, 2) at s (linear interpolation)."""
        s = min(max(s, 0.0), 1.0)
        f = s * (len(self.s_grid) - 1)
        i = min(int(f), len(self.s_grid) - 2)
        w = f - i
        lerp = lambda a: (1 - w) * a[i] + w * a[i + 1]
        return lerp(self.q_l), lerp(self.q_l1), lerp(self.q_l2), lerp(self.tilt_map)

    def commanded_joints(self, x: np.ndarray):
        """q, qd, qdd (6,) of the commanded chain state x (12,): q1..q3 from the level path (the
        wrist centre depends on s alone), q4..q6 the chain's own."""
        s, sd, sdd = x[0], x[4], x[8]
        q_l, q1, q2, _ = self.level(s)
        q = np.concatenate([q_l[:3], x[1:4]])
        qd = np.concatenate([q1[:3] * sd, x[5:8]])
        qdd = np.concatenate([q2[:3] * sd * sd + q1[:3] * sdd, x[9:12]])
        return q, qd, qdd


class CupReadings:
    """What the controllers read of the cups from WaiterEnv's raw observation: the nominal model's
    mean specific force / g and largest stick ratio (eq. 18, the known mu) at the commanded chain
    state, and each cup's slip, its measured offset in E minus the one at the episode's first
    reading (what a cell senses of a cup placed by hand, whose true point it is not told).

    Args:
        geometry: a ``LevelGeometry`` of the known world.
        cups: the raw observation's slice of the cups' offsets (None: no cups).
    """

    def __init__(self, geometry: LevelGeometry, cups: slice | None):
        self.geo, self.cups = geometry, cups
        self.reset()

    def reset(self) -> None:
        self._offsets0 = None

    def read(self, obs: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """At the raw observation ``obs`` and chain state x: the mean specific force (x, y, z - g) / g
        (3,), (min(stick, 3), min(largest slip / 1 mm, 10)) (2,) and the mean slip (x, y) / 1 mm
        clipped to +-10 (2,)."""
        f = self.geo.model.cup_specific_forces(*self.geo.commanded_joints(x))
        stick = float(np.max(self.geo.known.cups.stick_ratios(f, self.geo.mu)))
        offsets = obs[self.cups].reshape(-1, 2) if self.cups is not None else np.zeros((1, 2))
        if self._offsets0 is None:
            self._offsets0 = offsets.copy()
        offsets = offsets - self._offsets0
        slip = float(np.max(np.hypot(offsets[:, 0], offsets[:, 1])))
        fm = f.mean(axis=0) / G
        return (np.array([fm[0], fm[1], fm[2] - 1.0]), np.array([min(stick, 3.0), min(slip / 1e-3, 10.0)]),
                np.clip(offsets.mean(axis=0) / 1e-3, -10, 10))
