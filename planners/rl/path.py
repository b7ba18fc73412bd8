"""From-scratch RL on the path (``WaiterPath-v0``): the agent sets how fast the motion runs and how
far the tray leans into it, with no planned motion to follow.

What the method knows (stated, as for every ``waiter bench`` row): the scenario as a user knows it,
through the nominal model's level-tray path (``level.LevelGeometry``: the arm's q1..q3(s) and the
level wrist, the joint-speed limits along s), the nominal model's specific forces at the cups and
the known mu; the true robot, mu and cups only as the plant's motion and the cups' slip show
them.

Action a in [-1, 1]^2, held for one control step (10 ms):
  a[0]  the clock's rate 1 + rate_span a[0]. The path runs s = sigma(tau), sigma the rest-to-rest
        polynomial of degree 9 (0 to 1 with its first four derivatives zero at both ends), and
        tau_dot = rate / clock_s; the rate follows its demand through a critically damped
        fourth-order lag. So every action ends at s = 1 at rest, and a[0] = 0 takes clock_s.
  a[1]  the tilt gain k = tilt_gain + tilt_gain_span a[1] (through a lag of the same kind). A cup
        sticks while |f_t| <= mu f_n for its specific force f = a - g in E (eq. 18); the tray's
        normal leans toward (k f_x, k f_y, f_z) of the nominal mean f of the level motion at the
        commanded path state, which at k = 1 would leave no cup any friction to need. The tray
        turns about the wrist centre, 0.2-0.3 m from the cups, so leaning fast costs normal
        force and the best gain is below 1 (0.65 by default).
The tray's orientation becomes q4..q6 by the exact wrist IK (``RobotModel.wrist_angles``); the
commanded p = (s, q4..q6) three steps on, with velocities and accelerations by central
differences, becomes the env's normalized jerk by the three-step dead-beat tracker of
``PlannedTrajectoryPolicy``. The lags keep d^5 s / dt^5 bounded, so the wrist's jerk is too.

Why this interface: on WaiterEnv's own jerk action PPO never finds a motion that carries the
cups; here the zero action already does (the bench's ``rl-reference``: 100 % of the paper and
randomized worlds tried, t_e 2.78 s), and exploration noise of 0.37 on both channels still
succeeds, so PPO learns from successes where to run faster and how far to lean.

Observation (float32, ``OBS_SIZE`` = 23): s, s_dot / 1.5, s_ddot, tau, rate - 1, rate_dot / omega,
the joint-speed cap at s, s + 0.05 and s + 0.1 (/ 1.5), 1 - s, the gain's offset and rate, the
target tray normal's (x, y) in the level frame, the nominal specific force at the commanded state
(mean over cups, x, y, z - g, / g), the largest stick ratio there (eq. 18 with the known mu), the
largest cup slip / 1 mm, the mean cup slip (x, y) / 1 mm, the known mu / 0.34 - 1 and the time /
5 s. A cup's slip is its measured offset in E minus the one at the episode's first observation:
what a cell senses of a cup placed by hand, whose true point it is not told.

Reward per step (``interface.shaped_reward``): progress ds - time_cost dt - slip_per_mm (slip
increase / 1 mm) - stick_weight sum_i max(0, stick_i - stick_soft) + success_bonus [success] -
failure_penalty [failure, or no success settle_s after the clock ran out]. Training worlds: the
paper's and WaiterEnv's randomized ones (``interface.ControllerEnv``).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from math import comb

import gymnasium as gym
import numpy as np
from scipy.linalg import expm

from waiter_env.env.policies import chain_state, deadbeat_gain
from waiter_env.scenario import Scenario
from waiter_env.trajectory import propagate

from .. import PATH_ENV_ID, PATH_MAX_STEPS  # noqa: F401 (registered by planners/__init__)
from .interface import ControllerEnv
from .level import CupReadings, LevelGeometry
from .residual import MU_NOMINAL

OBS_SIZE = 23
SPEED_SCALE = 1.5  # 1/s, the observation's scale of s_dot and the caps


@dataclass(frozen=True)
class PathConfig:
    """The path action's ranges, its lags and the training reward (module docstring).

    Attributes:
        clock_s: the duration of the motion at a[0] = 0, s (the clock's rate 1).
        rate_span: a[0] = +-1 sets the clock's rate to 1 +- rate_span.
        rate_omega: the rate follows its demand through a critically damped fourth-order lag with
            its poles here, rad/s (so d^5 s / dt^5, which the tilt's wrist jerk follows, stays bounded).
        speed_limit_ratio: the observation's joint-speed cap on s_dot keeps every joint of the
            level path at this fraction of its qd_max.
        tilt_gain: the tilt gain at a[1] = 0: the tray's normal leans toward (k f_x, k f_y, f_z)
            of the nominal mean specific force f (1: along f, 0: level).
        tilt_gain_span: a[1] = +-1 moves the gain by this much.
        gain_omega: the gain follows its demand through a critically damped fourth-order lag with
            its poles here, rad/s.
        tilt_corrections: passes that re-lean the tray toward the tilted motion's own force at the
            target (0: none; 1 and 2 slid a cup within half a second at every rate tried: leaning
            toward the force swings the cups further, a loop that does not converge).
        horizon_steps: the dead-beat tracker's horizon (control steps).
        time_cost_per_s, progress, slip_per_mm, stick_soft, stick_weight, success_bonus,
        failure_penalty: the training reward (``interface.shaped_reward``).
        max_steps: control steps per training episode.
        settle_s: an episode that has not succeeded this long after its clock ran out ends.
        paper_probability, world_pool, new_world_probability: training worlds
            (``interface.ControllerEnv``).
    """

    clock_s: float = 2.8
    rate_span: float = 0.5
    rate_omega: float = 6.0
    speed_limit_ratio: float = 0.9
    tilt_gain: float = 0.65
    tilt_gain_span: float = 0.35
    gain_omega: float = 6.0
    tilt_corrections: int = 0
    horizon_steps: int = 3
    time_cost_per_s: float = 8.0
    progress: float = 10.0
    slip_per_mm: float = 0.25
    stick_soft: float = 1.0
    stick_weight: float = 0.5
    success_bonus: float = 10.0
    failure_penalty: float = 30.0
    max_steps: int = PATH_MAX_STEPS
    settle_s: float = 0.5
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
        for name in ("clock_s", "rate_omega", "gain_omega", "max_steps", "world_pool", "settle_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PathConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 <= self.rate_span < 1.0:
            raise ValueError(f"PathConfig.rate_span must be in [0, 1) (the clock never stops), got {self.rate_span}")
        if not 0.0 < self.speed_limit_ratio <= 1.0:
            raise ValueError(f"PathConfig.speed_limit_ratio must be in (0, 1], got {self.speed_limit_ratio}")
        if not (0.0 <= self.tilt_gain - self.tilt_gain_span and self.tilt_gain + self.tilt_gain_span <= 1.2):
            raise ValueError(f"PathConfig.tilt_gain +- tilt_gain_span must lie in [0, 1.2], got "
                             f"{self.tilt_gain} +- {self.tilt_gain_span}")
        if self.horizon_steps < 3:
            raise ValueError(f"PathConfig.horizon_steps must be >= 3, got {self.horizon_steps}")
        if self.tilt_corrections < 0:
            raise ValueError(f"PathConfig.tilt_corrections must be >= 0, got {self.tilt_corrections}")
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


def _critical_lag(order: int, omega: float) -> np.ndarray:
    """(order + 1, order + 1): the continuous system (x, x', ..., x^(order-1), u) of a critically
    damped lag of ``order`` with all poles at -omega that follows a held u with unit gain."""
    A = np.zeros((order + 1, order + 1))
    A[np.arange(order - 1), np.arange(1, order)] = 1.0
    A[order - 1, :order] = [-comb(order, k) * omega ** (order - k) for k in range(order)]
    A[order - 1, order] = omega**order
    return A


def _discrete(A: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretization (A_d, B_d) of the system ``A`` whose last state is the held input."""
    E = expm(A * dt)
    return E[:-1, :-1], E[:-1, -1]


def _clock_chain(omega: float, dt: float, clock_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(A_d (5, 5), B_d (5,)) of the clock (tau, its rate and the rate's three derivatives):
    tau_dot = rate / clock_s, and the rate follows a held demand through a critically damped
    fourth-order lag."""
    A = np.zeros((6, 6))
    A[0, 1] = 1.0 / clock_s
    A[1:, 1:] = _critical_lag(4, omega)
    return _discrete(A, dt)


def _rest_to_rest(tau: float) -> tuple[float, float, float]:
    """sigma(tau) = 126 t^5 - 420 t^6 + 540 t^7 - 315 t^8 + 70 t^9 and its first two derivatives:
    0 to 1 with its first four derivatives zero at both ends."""
    t = min(max(tau, 0.0), 1.0)
    return (t**5 * (126 + t * (-420 + t * (540 + t * (-315 + 70 * t)))),
            630 * t**4 * (1 - t) ** 4, 2520 * t**3 * (1 - t) ** 3 * (1 - 2 * t))


def _aligned_rotation(f: np.ndarray, gain: float) -> np.ndarray:
    """Rx(theta_x) Ry(theta_y) (3, 3): the rotation of the level tray whose normal points along
    (gain f_x, gain f_y, f_z) (gain 1: along the specific force f, where no cup needs friction)."""
    n = np.array([gain * f[0], gain * f[1], max(f[2], 1e-6)])
    tx, ty = np.arctan2(-n[1], n[2]), np.arctan2(n[0], np.hypot(n[1], n[2]))
    cx, sx, cy, sy = np.cos(tx), np.sin(tx), np.cos(ty), np.sin(ty)
    return np.array([[1.0, 0.0, 0.0], [0.0, cx, -sx], [0.0, sx, cx]]) @ np.array(
        [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]])


class PathController:
    """Turns the path action into WaiterEnv's normalized jerk; keeps the commanded path chain and
    the tilt gain's filter (module docstring). Works from WaiterEnv's raw observation alone, so the
    training env and a trained policy in the bench run the very same code."""

    def __init__(self, geometry: PathGeometry, control_dt_s: float, config: PathConfig | dict | None = None,
                 obs_slices: dict | None = None):
        self.geo = geometry
        self.cfg = PathConfig.from_dict(config) if isinstance(config, dict) else (config or PathConfig())
        self.dt = float(control_dt_s)
        self.H = self.cfg.horizon_steps
        self._gain = deadbeat_gain(self.dt, self.H)
        self._Az, self._Bz = _clock_chain(self.cfg.rate_omega, self.dt, self.cfg.clock_s)
        self._Ag, self._Bg = _discrete(_critical_lag(4, self.cfg.gain_omega), self.dt)
        self.readings = CupReadings(geometry, (obs_slices or {}).get("cups"))
        self.reset()

    def reset(self) -> None:
        self.z = np.array([0.0, 1.0, 0.0, 0.0, 0.0])  # the clock: tau, the rate and its derivatives
        self.g = np.array([self.cfg.tilt_gain, 0.0, 0.0, 0.0])  # the tilt gain and its three rates
        self.tilt = np.zeros(2)  # the target tray normal's x, y in the level frame
        self.readings.reset()

    def path_state(self, z: np.ndarray | None = None) -> np.ndarray:
        """(s, s_dot, s_ddot) of the clock state z (default: the current one)."""
        tau, rate, rate_dot = (self.z if z is None else z)[:3]
        if tau >= 1.0:
            return np.array([1.0, 0.0, 0.0])
        sig, sig1, sig2 = _rest_to_rest(tau)
        tau_d, tau_dd = rate / self.cfg.clock_s, rate_dot / self.cfg.clock_s
        return np.array([sig, sig1 * tau_d, sig2 * tau_d * tau_d + sig1 * tau_dd])

    def speed_cap(self, s: float) -> float:
        """The level path's joint-speed cap on s_dot at s (observed, not enforced)."""
        return self.geo.joint_speed_cap(s)

    def _advance(self, z: np.ndarray, g: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The clock and the tilt gain one control step on, the action held."""
        c = self.cfg
        z = self._Az @ z + self._Bz * (1.0 + c.rate_span * a[0])
        return z, self._Ag @ g + self._Bg * (c.tilt_gain + c.tilt_gain_span * a[1])

    def _level_joints(self, z: np.ndarray):
        s, sd, sdd = self.path_state(z)
        q_l, q1, q2, _ = self.geo.level(s)
        return q_l, q1 * sd, q2 * sd * sd + q1 * sdd

    def _wrists(self, states, near: np.ndarray, R_corr: np.ndarray) -> list[np.ndarray]:
        """q4..q6 (3,) at each (clock, gain) state: the tray tilted toward the level motion's mean
        specific force f by the state's gain (``_aligned_rotation``), then by R_corr."""
        out = []
        for z, g in states:
            q, qd, qdd = self._level_joints(z)
            R = _aligned_rotation(self.geo.model.cup_specific_forces(q, qd, qdd).mean(axis=0), float(g[0]))
            c, s = np.cos(q[0]), np.sin(q[0])
            R_level = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
            near = self.geo.model.wrist_angles(q[:3], R_level @ R @ R_corr, near=near)
            out.append(near)
            self.tilt = (R @ R_corr)[:2, 2]  # the last state's tray normal (x, y) in the level frame
        return out

    def _stencil_target(self, states, wrists) -> tuple[np.ndarray, tuple]:
        """The chain target (12,) at the middle of three states one step apart (central
        differences of the wrist), and the nominal joints (q, qd, qdd) it commands."""
        (wm, w0, wp), h = wrists, self.dt
        p = self.path_state(states[1][0])
        target = np.concatenate([[p[0]], w0, [p[1]], (wp - wm) / (2 * h), [p[2]], (wp - 2 * w0 + wm) / h**2])
        return target, self.geo.commanded_joints(target)

    def command(self, action, obs: np.ndarray) -> np.ndarray:
        """Normalized jerk (4,) for this step; advances the clock and the gain by one step.

        The lean toward the level motion's force leaves out what the leaning itself does to the
        cups (the tray turns about the wrist centre, 0.2-0.3 m from them); ``tilt_corrections``
        passes re-lean it toward the tilted motion's own force at the target."""
        a = np.clip(np.asarray(action, float).reshape(-1), -1.0, 1.0)
        x = chain_state(np.asarray(obs, float))
        states = [self._advance(self.z, self.g, a)]
        for _ in range(self.H):  # the dead-beat target H steps on, and one more for its derivatives
            states.append(self._advance(*states[-1], a))
        stencil, R_corr = states[-3:], np.eye(3)
        target, joints = self._stencil_target(stencil, self._wrists(stencil, x[1:4], R_corr))
        for _ in range(self.cfg.tilt_corrections):
            f = self.geo.model.cup_specific_forces(*joints).mean(axis=0)
            R_corr = R_corr @ _aligned_rotation(f, float(stencil[1][1][0]))
            target, joints = self._stencil_target(stencil, self._wrists(stencil, x[1:4], R_corr))
        free = propagate(x, np.zeros(4), self.H * self.dt)
        u = self._gain @ (target - free).reshape(3, 4)
        self.z, self.g = states[0]
        return np.clip(u / self.geo.jerk_max, -1.0, 1.0).astype(np.float32)

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """The agent's observation (OBS_SIZE,) float32 from WaiterEnv's raw observation."""
        obs = np.asarray(obs, float)
        x = chain_state(obs)
        force, stick_slip, mean_slip = self.readings.read(obs, x)
        c = self.cfg
        s, sd, sdd = self.path_state()
        tau, rate, rate_d = self.z[:3]
        caps = [self.speed_cap(s + ds) / SPEED_SCALE for ds in (0.0, 0.05, 0.1)]
        out = np.concatenate([[s, sd / SPEED_SCALE, sdd, min(tau, 1.0), rate - 1.0, rate_d / c.rate_omega],
                              caps, [1.0 - s, self.g[0] - c.tilt_gain, self.g[1] / c.gain_omega], self.tilt,
                              force, stick_slip, mean_slip, [self.geo.mu / MU_NOMINAL - 1.0, obs[-1] / 5.0]])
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
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def _build(self, known: Scenario) -> PathGeometry:
        return PathGeometry(known, self.cfg.speed_limit_ratio)

    def _controller(self, geometry: PathGeometry) -> PathController:
        return PathController(geometry, self.dt, self.cfg, self.env.unwrapped.obs_slices())

    def _reset_options(self, geometry: PathGeometry) -> dict:
        return {"wrist0_rad": geometry.wrist0}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._settling = 0
        return super().reset(seed=seed, options=options)

    def step(self, action):
        """ControllerEnv's step; and once the clock has run out, ``settle_s`` without success ends
        the episode as a failure (a cup moved more than success allows, and no action can undo it)."""
        obs, r, term, trunc, info = super().step(action)
        self._settling += self.controller.z[0] >= 1.0
        if not (term or trunc) and self._settling * self.dt > self.cfg.settle_s:
            r -= self.cfg.failure_penalty
            trunc = True
        return obs, r, term, trunc, info


class PathPolicy:
    """A trained path model as a ``waiter_env.env.protocols.Policy`` for WaiterEnv (jerk mode);
    ``model`` None plays the zero action, the interface's reference (the bench's ``rl-reference``).

    Args:
        env: the WaiterEnv it acts in.
        model: the SB3 model (or None).
        known: the Scenario as the method knows it (its level path and nominal model).
        config: the PathConfig it was trained with.
        deterministic: act with the mean action.
    """

    def __init__(self, env, model, known: Scenario, config: PathConfig | dict | None = None,
                 deterministic: bool = True):
        env = env.unwrapped
        cfg = PathConfig.from_dict(config) if isinstance(config, dict) else (config or PathConfig())
        self.model, self.deterministic = model, deterministic
        self.geometry = PathGeometry(known, cfg.speed_limit_ratio)
        self.controller = PathController(self.geometry, env.control_dt_s, cfg, env.obs_slices())

    def predict(self, obs, state=None, episode_start=None, deterministic: bool | None = None):
        """SB3's ``predict`` on the raw WaiterEnv observation: (normalized jerk, None)."""
        return self.act(obs), None

    def act(self, obs: np.ndarray) -> np.ndarray:
        if float(np.asarray(obs)[-1]) == 0.0:  # a new episode: t = 0
            self.controller.reset()
        if self.model is None:
            return self.controller.command(np.zeros(2), obs)
        a, _ = self.model.predict(self.controller.observation(obs), deterministic=self.deterministic)
        return self.controller.command(a, obs)

    def reset_options(self) -> dict:
        return {"wrist0_rad": self.geometry.wrist0.copy()}
