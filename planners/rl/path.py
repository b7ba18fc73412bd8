"""From-scratch RL on the path (``WaiterPath-v0``): the agent commands the path acceleration and a
tray-tilt correction, with no reference motion.

What the method knows (stated, as for every ``waiter bench`` row): the scenario as a user knows it,
through the nominal model's level-tray path (``level.LevelGeometry``: the wrist q4..q6(s) that
keeps the tray level, the tray's angular Jacobian, the joint-speed limits along s) and the nominal
specific forces at the cups; the true mu and cup positions only as the camera and the cups' slips
show them. It never sees the true robot; the plant runs it. No time profile is given: the agent
decides when to speed up and when to brake.

Action a in [-1, 1]^3, held for one control step (10 ms):
  a[0]  the path acceleration asked for, s_ddot_des = sdd_max a[0]. s_ddot follows it through a
        first-order lag (``sdd_lag_s``, jerk-limited), the way a drive's acceleration follows its
        demand. A speed governor, as an industrial robot's speed override, keeps s_dot below the
        joint-speed cap of the level path (``speed_limit_ratio`` of each qd_max) and below the
        braking envelope min(sqrt(2 brake (1 - s)), end_rate (1 - s)), whose linear tail brings s
        to 1 at rest without a switch. So any action ends at s = 1; what the agent learns is how
        fast it may go, and where to brake itself, without a cup sliding.
  a[1:] a tilt theta_max a[1:] about E's x and y axes, added to the physics rule's: a cup sticks
        while |f_t| <= mu f_n for its specific force f = a - g in E (eq. 18), and leaning the tray's
        normal toward a - g turns f_t into f_n. The rule tilts by tilt_gain (-f_y, f_x) / g of the
        commanded level motion's mean f (half of the full alignment by default). The sum passes a
        critically damped third-order filter (poles at -tilt_omega), fades to zero over the path's
        last ``tilt_fade`` (a smootherstep in s, so the tray arrives level and at rest), and
        becomes wrist offsets dq = A(s)^-1 (theta_x, theta_y, 0), A the tray's angular Jacobian.
The commanded p = (s, level wrist(s) + dq) becomes the env's normalized jerk by the three-step
dead-beat tracker of ``PlannedTrajectoryPolicy``.

Observation (float32, ``OBS_SIZE`` = 22): s, s_dot / 1.5, s_ddot / sdd_max, the speed cap at s,
s + 0.05 and s + 0.1 (/ 1.5), 1 - s, the tilt filter's (theta, theta_dot, theta_ddot) scaled by
theta_max, omega and omega^2, the nominal specific force at the commanded state (mean over cups, x,
y, z - g, / g), the largest stick ratio there (eq. 18 with the known mu), the largest cup offset /
1 mm, the mean cup offset (x, y) / 1 mm, mu / 0.34 - 1 and the time / 5 s.

Reward per step (``interface.shaped_reward``): progress ds - time_cost dt - slip_per_mm (slip
increase / 1 mm) - stick_weight sum_i max(0, stick_i - stick_soft) + success_bonus [success] -
failure_penalty [failure]. Training worlds: the paper's and WaiterEnv's randomized ones
(``interface.ControllerEnv``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from waiter_env.env.policies import chain_state, deadbeat_gain
from waiter_env.scenario import Scenario
from waiter_env.trajectory import propagate

from .. import PATH_ENV_ID, PATH_MAX_STEPS  # noqa: F401 (registered by planners/__init__)
from .interface import ControllerEnv
from .level import G, LevelGeometry
from .residual import MU_NOMINAL, critical_filter

OBS_SIZE = 22
SPEED_SCALE = 1.5  # 1/s, the observation's scale of s_dot and the caps


@dataclass(frozen=True)
class PathConfig:
    """The path action's ranges, the governor and the training reward (module docstring).

    Attributes:
        sdd_max_1_s2: a[0] = +-1 asks for this path acceleration, 1/s^2.
        sdd_lag_s: time constant of s_ddot's first-order lag behind its demand, s.
        speed_gain_1_s: the governor's gain from the speed cap's excess to s_ddot, 1/s.
        brake_1_s2: the deceleration the braking envelope plans with, 1/s^2 (below sdd_max, so
            the lag leaves room).
        end_rate_1_s: the envelope's linear tail, s_dot <= end_rate (1 - s): s reaches 1 as
            exp(-end_rate t).
        speed_limit_ratio: the speed cap keeps every joint of the level path at this fraction
            of its qd_max.
        theta_max_rad: a[1:] = +-1 tilts the tray by this much about E's x / y axis.
        tilt_gain: the rule's tilt, tilt_gain (-f_y, f_x) / g (0: the tray level but for a[1:]).
        tilt_omega: pole of the tilt's critically damped third-order filter, rad/s.
        tilt_fade: the tilt fades to zero over this last fraction of the path.
        horizon_steps: the dead-beat tracker's horizon (control steps).
        time_cost_per_s, progress, slip_per_mm, stick_soft, stick_weight, success_bonus,
        failure_penalty: the training reward (``interface.shaped_reward``).
        max_steps: control steps per training episode.
        paper_probability, world_pool, new_world_probability: training worlds
            (``interface.ControllerEnv``).
    """

    sdd_max_1_s2: float = 1.5
    sdd_lag_s: float = 0.03
    speed_gain_1_s: float = 12.0
    brake_1_s2: float = 0.6
    end_rate_1_s: float = 4.0
    speed_limit_ratio: float = 0.9
    theta_max_rad: float = 0.35
    tilt_gain: float = 0.5
    tilt_omega: float = 20.0
    tilt_fade: float = 0.02
    horizon_steps: int = 3
    time_cost_per_s: float = 4.0
    progress: float = 10.0
    slip_per_mm: float = 0.25
    stick_soft: float = 1.0
    stick_weight: float = 0.5
    success_bonus: float = 10.0
    failure_penalty: float = 30.0
    max_steps: int = PATH_MAX_STEPS
    paper_probability: float = 0.3
    world_pool: int = 6
    new_world_probability: float = 0.25

    @classmethod
    def from_dict(cls, values: dict) -> "PathConfig":
        """A PathConfig from a dict of its fields (an rl-zoo3 YAML's ``env_kwargs: {config: ...}``)."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"PathConfig has no field {unknown[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**values)

    def __post_init__(self):
        for name in ("sdd_max_1_s2", "sdd_lag_s", "speed_gain_1_s", "brake_1_s2", "end_rate_1_s", "theta_max_rad",
                     "tilt_omega", "tilt_fade", "max_steps", "world_pool"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PathConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.speed_limit_ratio <= 1.0:
            raise ValueError(f"PathConfig.speed_limit_ratio must be in (0, 1], got {self.speed_limit_ratio}")
        if self.horizon_steps < 3:
            raise ValueError(f"PathConfig.horizon_steps must be >= 3, got {self.horizon_steps}")
        for name in ("paper_probability", "new_world_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"PathConfig.{name} must be in [0, 1], got {getattr(self, name)}")


class PathGeometry(LevelGeometry):
    """``LevelGeometry`` plus the level path's joint-speed cap on s_dot (n_grid,) at ``ratio`` of qd_max."""

    def __init__(self, known: Scenario, ratio: float, n_grid: int = 1001):
        super().__init__(known, n_grid)
        qd_max = ratio * np.asarray(known.limits.qd_max_rad_s, float)
        with np.errstate(divide="ignore"):
            self.speed_cap = np.min(qd_max / np.abs(self.q_l1), axis=1)
        self.wrist0 = self.q_l[0, 3:].copy()

    def joint_speed_cap(self, s: float) -> float:
        return float(np.interp(min(max(s, 0.0), 1.0), self.s_grid, self.speed_cap))


def _smootherstep(x: float) -> tuple[float, float, float]:
    """w(x) = x^3 (10 - 15 x + 6 x^2) on [0, 1] and its first two derivatives."""
    if x <= 0.0 or x >= 1.0:
        return (0.0 if x <= 0.0 else 1.0), 0.0, 0.0
    return x**3 * (10 - 15 * x + 6 * x * x), 30 * x * x * (1 - x) ** 2, 60 * x * (1 - x) * (1 - 2 * x)


class PathController:
    """Turns the path action into WaiterEnv's normalized jerk; keeps the commanded path state and the
    tilt filter (module docstring). Works from WaiterEnv's raw observation alone, so the training
    env and a trained policy in the bench run the very same code."""

    def __init__(self, geometry: PathGeometry, control_dt_s: float, config: PathConfig | dict | None = None,
                 obs_slices: dict | None = None):
        self.geo = geometry
        self.cfg = PathConfig.from_dict(config) if isinstance(config, dict) else (config or PathConfig())
        self.dt = float(control_dt_s)
        self.H = self.cfg.horizon_steps
        self._gain = deadbeat_gain(self.dt, self.H)
        self._Ad, self._Bd = critical_filter(3, self.cfg.tilt_omega, self.dt)
        self._AdH = np.linalg.matrix_power(self._Ad, self.H)
        self._BdH = sum(np.linalg.matrix_power(self._Ad, k) @ self._Bd for k in range(self.H))
        self.cups = (obs_slices or {}).get("cups")
        self.reset()

    def reset(self) -> None:
        self.p = np.zeros(3)  # the commanded s, s_dot, s_ddot
        self.theta = np.zeros((3, 2))  # rows: angle, rate, acceleration; columns: about x, y

    def speed_cap(self, s: float) -> float:
        """The governor's bound on s_dot at s: the joint-speed cap and the braking envelope."""
        c, rest = self.cfg, max(1.0 - s, 0.0)
        return min(self.geo.joint_speed_cap(s), float(np.sqrt(2 * c.brake_1_s2 * rest)), c.end_rate_1_s * rest)

    def _demand(self, a0: float, p: np.ndarray) -> float:
        """s_ddot asked for at path state p: the action, under the governor."""
        c, (s, sd, _) = self.cfg, p
        demand = min(a0 * c.sdd_max_1_s2, c.speed_gain_1_s * (self.speed_cap(s) - sd))
        return float(np.clip(demand, -c.sdd_max_1_s2, c.sdd_max_1_s2))

    def _advance(self, p: np.ndarray, a0: float) -> np.ndarray:
        """The path state one control step on (constant jerk over the step)."""
        jerk_max = self.geo.jerk_max[0]
        j = float(np.clip((self._demand(a0, p) - p[2]) / self.cfg.sdd_lag_s, -jerk_max, jerk_max))
        s, sd, sdd = p
        h = self.dt
        return np.array([s + sd * h + sdd * h * h / 2 + j * h**3 / 6, sd + sdd * h + j * h * h / 2, sdd + j * h])

    def _level_force(self, p: np.ndarray) -> np.ndarray:
        """The nominal mean specific force at the cups (3,) / g of the level motion at path state p."""
        s, sd, sdd = p
        q_l, q1, q2, _ = self.geo.level(s)
        x = np.concatenate([[s], q_l[3:], [sd], q1[3:] * sd, [sdd], q2[3:] * sd * sd + q1[3:] * sdd])
        return self.geo.model.cup_specific_forces(*self.geo.commanded_joints(x)).mean(axis=0) / G

    def _faded(self, theta: np.ndarray, p: np.ndarray) -> np.ndarray:
        """The commanded tilt (3, 2): w(s) theta with its time derivatives (the fade of ``tilt_fade``)."""
        s, sd, sdd = p
        w, ws, wss = _smootherstep((1.0 - s) / self.cfg.tilt_fade)
        ws, wss = -ws / self.cfg.tilt_fade, wss / self.cfg.tilt_fade**2  # d/ds of w((1 - s) / fade)
        w1, w2 = ws * sd, wss * sd * sd + ws * sdd  # dw/dt, d2w/dt2
        th, th1, th2 = theta
        return np.array([w * th, w1 * th + w * th1, w2 * th + 2 * w1 * th1 + w * th2])

    def command(self, action, obs: np.ndarray) -> np.ndarray:
        """Normalized jerk (4,) for this step; advances the path state and the tilt filter by one step."""
        a = np.clip(np.asarray(action, float).reshape(-1), -1.0, 1.0)
        x = chain_state(np.asarray(obs, float))
        nxt = self._advance(self.p, a[0])
        ahead = nxt
        for _ in range(self.H - 1):
            ahead = self._advance(ahead, a[0])
        f = self._level_force(ahead)  # the rule leans toward where the motion is going
        theta_des = self.cfg.theta_max_rad * a[1:3] + self.cfg.tilt_gain * np.array([-f[1], f[0]])
        theta_h = self._faded(self._AdH @ self.theta + np.outer(self._BdH, theta_des), ahead)
        s, sd, sdd = ahead
        q_l, q1, q2, M = self.geo.level(s)
        wrist = q_l[3:] + M @ theta_h[0]
        wrist_d = q1[3:] * sd + M @ theta_h[1]
        wrist_dd = q2[3:] * sd * sd + q1[3:] * sdd + M @ theta_h[2]
        target = np.concatenate([[s], wrist, [sd], wrist_d, [sdd], wrist_dd])
        free = propagate(x, np.zeros(4), self.H * self.dt)
        u = self._gain @ (target - free).reshape(3, 4)
        self.p = nxt
        self.theta = self._Ad @ self.theta + np.outer(self._Bd, theta_des)
        return np.clip(u / self.geo.jerk_max, -1.0, 1.0).astype(np.float32)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """The agent's observation (OBS_SIZE,) float32 from WaiterEnv's raw observation."""
        obs = np.asarray(obs, float)
        x = chain_state(obs)
        f = self.geo.model.cup_specific_forces(*self.geo.commanded_joints(x))
        stick = float(np.max(self.geo.known.cups.stick_ratios(f, self.geo.mu)))
        offsets = obs[self.cups].reshape(-1, 2) if self.cups is not None else np.zeros((1, 2))
        slip = float(np.max(np.hypot(offsets[:, 0], offsets[:, 1])))
        fm = f.mean(axis=0) / G
        c = self.cfg
        th = self.theta / np.array([[c.theta_max_rad], [c.theta_max_rad * c.tilt_omega],
                                    [c.theta_max_rad * c.tilt_omega**2]])
        s, sd, sdd = self.p
        caps = [self.speed_cap(s + ds) / SPEED_SCALE for ds in (0.0, 0.05, 0.1)]
        out = np.concatenate([[s, sd / SPEED_SCALE, sdd / c.sdd_max_1_s2], caps, [1.0 - s], th.ravel(),
                              [fm[0], fm[1], fm[2] - 1.0], [min(stick, 3.0), min(slip / 1e-3, 10.0)],
                              np.clip(offsets.mean(axis=0) / 1e-3, -10, 10),
                              [self.geo.mu / MU_NOMINAL - 1.0, obs[-1] / 5.0]])
        return out.astype(np.float32)


class WaiterPathEnv(ControllerEnv):
    """From-scratch RL on the path (module docstring) over WaiterEnv's worlds (``interface.ControllerEnv``).

    Args:
        scenario: the nominal scenario TOML (default: the paper's).
        config: PathConfig (or a dict of its fields).
        families: "paper", "randomized" or both (the mix of ``paper_probability``).
    """

    def __init__(self, scenario: str | None = None, config: PathConfig | dict | None = None,
                 families: tuple[str, ...] = ("paper", "randomized"), render_mode: str | None = None):
        self.cfg = PathConfig.from_dict(config) if isinstance(config, dict) else (config or PathConfig())
        super().__init__(scenario, families, render_mode, OBS_SIZE)

    def _build(self, known: Scenario) -> PathGeometry:
        return PathGeometry(known, self.cfg.speed_limit_ratio)

    def _controller(self, geometry: PathGeometry) -> PathController:
        return PathController(geometry, self.dt, self.cfg, self.env.unwrapped.obs_slices())

    def _reset_options(self, geometry: PathGeometry) -> dict:
        return {"wrist0_rad": geometry.wrist0}
