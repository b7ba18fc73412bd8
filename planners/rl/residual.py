"""Residual RL on the TOPP-RA level-tray motion: the agent learns tilt and timing corrections.

What the method knows (stated, as for every ``waiter bench`` row): the scenario as a user knows it
(the nominal robot model, the true mu and cup positions, the nominal cup mass) through
  - the reference timing: TOPP-RA's time-optimal s(t) along the level-tray path at 90 % of the
    limits (``planners.toppra_baseline``), replanned per world as the bench's ``toppra`` row;
  - the reference tilt, one physics rule: a cup sticks while |f_t| <= mu f_n for its specific
    force f = a - g in E (eq. 18), so leaning the tray's normal toward a - g moves force from
    f_t into f_n. The reference tilts by tilt_gain_rad (-f_y, f_x) / g (about E's x, y) for the
    level reference's mean in-plane f: half of the full alignment, which keeps the tilt small;
  - the level-tray wrist q4..q6(s) and the tray's angular Jacobian of the nominal kinematics, so
    that a tilt is a rotation of the tray about its own x and y axes;
  - the nominal model's specific forces at the cups, observed along the reference and at the
    commanded state (what the planner's non-slip constraint uses).
It never sees the true robot; the plant runs it.

Action a in [-1, 1]^3, held for one control step (10 ms):
  a[0]  the clock rate: the reference's time tau advances at lambda = lambda_ref(s) + lambda_span
        a[0] through a critically damped second-order filter (``lambda_omega``), and the commanded
        s_ddot = s_ref'' lambda^2 + s_ref' lambda_dot; lambda = 1 is TOPP-RA's timing, and the
        reference's own rate lambda_ref is 1 over the start and 1.1 after s = 0.2;
  a[1:] a tilt theta_max a[1:] about E's x and y axes added to the reference tilt. The sum passes
        a critically damped third-order filter (poles at -tilt_omega) and becomes wrist offsets
        dq = A(s)^-1 (theta_x, theta_y, 0), A the tray's angular Jacobian over q4..q6; a quintic
        fade over the reference's last ``tilt_taper_s`` brings the tray level and to rest by t_e.
The commanded p = (s, q4..q6) = (s_ref(tau), level wrist(s) + dq) becomes the env's normalized
jerk by the same three-step dead-beat tracker as ``PlannedTrajectoryPolicy``. Zero action is the
reference: TOPP-RA sped up 10 % after the start, with the rule's tilt (``lambda_boost = 0`` and
``tilt_gain_rad = 0``: the bench's toppra row).

Why residual: TOPP-RA's level tray runs every cup at 0.88-0.89 of mu all along and keeps no
margin for the tracking errors of a robot 5-20 % off its model (55 % success on the bench's
randomized worlds); the reference tilt restores a margin at the same timing, and the agent learns
where that margin can be spent on speed (lambda > 1) and where it must slow down (at the start,
which TOPP-RA begins at full acceleration, and in the final deceleration, where the tilt fades).
Starting from a reference that already succeeds, every episode the agent tries is nearly a
success: a short PPO run improves it, where from-scratch PPO does not learn to carry the cups.

Observation (float32, 26): phase tau / t_e, lambda - 1, s, s_dot / 0.5, s_ddot, the tilt filter's
(theta, theta_dot, theta_ddot) scaled by theta_max, omega and omega^2, the nominal specific force
at the commanded state (mean over cups, x, y, z - g, / g), the level reference's in-plane force
at tau, tau + 0.1 s, tau + 0.2 s (/ g), the largest stick ratio at the commanded state, the
largest cup slip / 1 mm, the mean cup slip (x, y) / 1 mm, the known mu / 0.34 - 1, and t - tau
(the time lost against the reference clock, s). A cup's slip is its measured offset in E minus
the one at the episode's first observation: what a cell senses of a cup placed by hand, whose
true point it is not told (the bench's uncertain family).

Training worlds (``families``, ``interface.ControllerEnv``): the paper's world (probability
``paper_probability``), randomized worlds of WaiterEnv's domain randomization
(``waiter_env.env.randomization``: the ranges of the bench's randomized family, mu and the cup
points told) and uncertain worlds (the bench's uncertain family: the cups' mu, mass, points and
fill drawn from the scenario's ``[uncertainty]`` and hidden, the reference the nominal one), drawn
from their own generator seeded with (seed, "worlds"), so they are not the bench's; a worker
keeps ``world_pool`` randomized worlds and replaces one with a fresh draw with probability
``new_world_probability`` per episode.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

from waiter_env.env.policies import chain_state, deadbeat_gain
from waiter_env.scenario import Scenario
from waiter_env.trajectory import Trajectory, propagate, sample_chain

from .. import RESIDUAL_ENV_ID, RESIDUAL_MAX_STEPS  # noqa: F401 (registered by planners/__init__)
from .interface import FAMILIES, ControllerEnv
from .level import G, CupReadings, LevelGeometry

OBS_SIZE = 26
MU_NOMINAL = 0.34


@dataclass(frozen=True)
class ResidualConfig:
    """The residual action's ranges and the training reward (module docstring).

    Attributes:
        lambda_base, lambda_boost, boost_s: the reference's clock rate at a[0] = 0, lambda_base
            + lambda_boost w(s) with w a smoothstep from 0 at s = boost_s[0] to 1 at boost_s[1]:
            TOPP-RA's timing over the start, which it begins at full acceleration, and 10 % faster
            after it, which the tilt rule leaves the margin for. The clock starts at the first
            action's rate.
        lambda_span: a[0] = +-1 sets the clock rate to lambda_base +- lambda_span.
        lambda_omega: pole of the clock rate's critically damped second-order filter, rad/s
            (its rate enters the commanded s_ddot = s_ref'' lambda^2 + s_ref' lambda_dot).
        theta_max_rad: a[1:] = +-1 tilts the tray by this much about E's x / y axis.
        tilt_gain_rad, tilt_lead_s: the reference's own tilt, to which the action's is added:
            (theta_x, theta_y) = tilt_gain_rad (-f_y, f_x) / g of the level reference's mean
            in-plane specific force tilt_lead_s ahead (the physics rule: lean the tray's normal
            toward a - g; 0: no reference tilt).
        tilt_omega: pole of the tilt's critically damped third-order filter, rad/s.
        tilt_taper_s: the filtered tilt is multiplied by a quintic fade w (smootherstep: w, w_dot
            and w_ddot vanish at the end) over the reference's last tilt_taper_s, so the tray is
            level and at rest exactly when tau reaches t_e.
        horizon_steps: the dead-beat tracker's horizon (control steps).
        time_cost_per_s, progress, slip_per_mm, stick_soft, stick_weight, success_bonus,
        failure_penalty: the training reward per step, r = progress ds - time_cost dt
            - slip_per_mm sum_i (slip_i increase / 1 mm) - stick_weight sum_i max(0, stick_i - stick_soft)
            + success_bonus [success] - failure_penalty [failure], a failure being the env's (a cup
            slipped failure_slip_m or fell, a joint limit) or the stop at stop_slip_m.
        stop_slip_m: training only (None: off): an episode ends as a failure (failure_penalty) when
            a cup has slipped more than this from its start. The env's own failure is at
            failure_slip_m (10 mm), and a cup that slips 1-10 mm fails the bench's success rule
            (1 mm) while its only cost would be the success bonus, discounted by gamma over the
            rest of the episode: at 1 mm the penalty lands on the steps that caused the slip.
            The bench's episodes never stop here.
        max_steps: control steps per training episode.
        families: the training worlds' families, of "paper", "randomized", "uncertain".
        paper_probability, world_pool, new_world_probability: training worlds (module docstring).
    """

    lambda_base: float = 1.0
    lambda_boost: float = 0.1
    boost_s: tuple[float, float] = (0.1, 0.2)
    lambda_span: float = 0.35
    lambda_omega: float = 4.0
    theta_max_rad: float = 0.25
    tilt_gain_rad: float = 0.5
    tilt_lead_s: float = 0.0
    tilt_omega: float = 10.0
    tilt_taper_s: float = 0.3
    horizon_steps: int = 3
    time_cost_per_s: float = 8.0
    progress: float = 10.0
    slip_per_mm: float = 0.25
    stick_soft: float = 1.0
    stick_weight: float = 0.5
    success_bonus: float = 10.0
    failure_penalty: float = 30.0
    stop_slip_m: float | None = None
    max_steps: int = RESIDUAL_MAX_STEPS
    families: tuple[str, ...] = ("paper", "randomized")
    paper_probability: float = 0.3
    world_pool: int = 6
    new_world_probability: float = 0.25

    @classmethod
    def from_dict(cls, values: dict) -> "ResidualConfig":
        """A ResidualConfig from a dict of its fields (an rl-zoo3 YAML's ``env_kwargs: {config: ...}``);
        an unknown field is a ValueError that names it."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ValueError(f"ResidualConfig has no field {unknown[0]!r} (known: {', '.join(sorted(known))})")
        return cls(**values)

    def __post_init__(self):
        for name in ("lambda_span", "lambda_omega", "theta_max_rad", "tilt_omega", "tilt_taper_s", "max_steps",
                     "world_pool"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.lambda_span < self.lambda_base:
            raise ValueError(f"lambda_span must be in (0, lambda_base), got {self.lambda_span}")
        object.__setattr__(self, "boost_s", tuple(float(v) for v in self.boost_s))  # YAML gives a list
        families = (self.families,) if isinstance(self.families, str) else tuple(self.families)
        object.__setattr__(self, "families", families)
        unknown = sorted(set(families) - set(FAMILIES))
        if unknown or not families:
            raise ValueError(f"families: unknown world family {unknown[0] if unknown else '(none)'!r} "
                             f"(known: {', '.join(FAMILIES)})")
        if not (self.lambda_boost >= 0 and len(self.boost_s) == 2 and 0.0 <= self.boost_s[0] < self.boost_s[1] <= 1.0):
            raise ValueError(f"lambda_boost must be >= 0 and boost_s increasing in [0, 1], got "
                             f"{self.lambda_boost}, {self.boost_s}")
        if self.stop_slip_m is not None and not self.stop_slip_m > 0:
            raise ValueError(f"stop_slip_m must be > 0 or None, got {self.stop_slip_m}")
        if self.horizon_steps < 3:
            raise ValueError(f"horizon_steps must be >= 3, got {self.horizon_steps}")
        for name in ("paper_probability", "new_world_probability"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")


def toppra_reference(known: Scenario) -> Trajectory:
    """The bench's ``toppra`` motion for ``known``: TOPP-RA's level-tray s(t) as a Trajectory."""
    from ..toppra_baseline import level_tray_trajectory, plan_level_tray

    model = known.robot_model()
    base = plan_level_tray(known, model)
    return level_tray_trajectory(known, model, base.path, base.t_e, base.sample, {"method": "toppra", "t_e": base.t_e})


class ResidualReference(LevelGeometry):
    """Everything the residual controller needs of one known world, precomputed on grids: the
    level-tray geometry (``LevelGeometry``) and TOPP-RA's timing along it.

    Args:
        known: the scenario as the method knows it.
        trajectory: its TOPP-RA level-tray motion (default: planned here).
        control_dt_s: the env's control step, s.
        n_grid: s-grid points of the level wrist and the tilt map.
    """

    def __init__(self, known: Scenario, trajectory: Trajectory | None = None, control_dt_s: float = 0.01,
                 n_grid: int = 1001):
        super().__init__(known, n_grid)
        self.trajectory = trajectory if trajectory is not None else toppra_reference(known)
        self.t_e = float(self.trajectory.t_e)
        # the level reference's mean in-plane specific force on the control grid, and beyond t_e
        self.t_grid = np.arange(0.0, self.t_e + 0.5, control_dt_s)
        x = self.states(self.t_grid)
        q, qd, qdd = self.path.joint_motion(x[:, 0], x[:, 4], x[:, 8])
        self.f_ref = np.array([self.model.cup_specific_forces(*k).mean(axis=0)[:2] for k in zip(q, qd, qdd)]) / G
        self.wrist0 = self.trajectory.x_nodes[0, 1:4].copy()

    def states(self, t_s) -> np.ndarray:
        """The reference's chain state (m, 12) at times t_s (its end state after t_e)."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, float)), 0.0, self.t_e)
        traj = self.trajectory
        return sample_chain(traj.t_nodes, traj.x_nodes, traj.u, t)

    def s_state(self, tau: float) -> np.ndarray:
        """(s, s_dot, s_ddot) of the reference at its own time tau."""
        if tau >= self.t_e:
            return np.array([1.0, 0.0, 0.0])
        x = self.states(tau)[0]
        return x[[0, 4, 8]]

    def force_ahead(self, tau: float, ahead_s: float) -> np.ndarray:
        i = min(int(round((tau + ahead_s) / (self.t_grid[1] - self.t_grid[0]))), len(self.t_grid) - 1)
        return self.f_ref[i]


def critical_filter(order: int, omega: float, dt: float):
    """Exact ZOH discretization (A_d, B_d) of the critically damped filter of ``order`` 2 or 3
    with all poles at -omega: x = (y, y', [y'']) follows a held input y_des with unit gain."""
    if order == 2:
        A = np.array([[0.0, 1.0], [-omega**2, -2 * omega]])
    else:
        A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-omega**3, -3 * omega**2, -3 * omega]])
    B = np.zeros(order)
    B[-1] = omega**order
    M = np.zeros((order + 1, order + 1))
    M[:order, :order], M[:order, order] = A * dt, B * dt
    E = expm(M)
    return E[:order, :order], E[:order, order]


class ResidualController:
    """Turns the residual action into WaiterEnv's normalized jerk; keeps the clock and tilt state.

    Works from WaiterEnv's raw observation alone, so the training wrapper and the bench's policy
    run the very same code.
    """

    def __init__(self, reference: ResidualReference, control_dt_s: float, config: ResidualConfig | None = None,
                 obs_slices: dict | None = None):
        self.ref = reference
        self.cfg = ResidualConfig.from_dict(config) if isinstance(config, dict) else (config or ResidualConfig())
        self.dt = float(control_dt_s)
        self.H = self.cfg.horizon_steps
        self._gain = deadbeat_gain(self.dt, self.H)
        self._Ad, self._Bd = critical_filter(3, self.cfg.tilt_omega, self.dt)
        self._AdH = np.linalg.matrix_power(self._Ad, self.H)
        self._BdH = sum(np.linalg.matrix_power(self._Ad, k) @ self._Bd for k in range(self.H))
        self._Ld, self._Lb = critical_filter(2, self.cfg.lambda_omega, self.dt)
        self._LdH = np.linalg.matrix_power(self._Ld, self.H)
        self._LbH = sum(np.linalg.matrix_power(self._Ld, k) @ self._Lb for k in range(self.H))
        self.readings = CupReadings(reference, (obs_slices or {}).get("cups"))
        self.reset()

    def reset(self) -> None:
        self.tau, self.clock = 0.0, None  # clock: lambda, lambda_dot; the first action sets lambda
        self.readings.reset()
        self.theta = np.zeros((3, 2))  # rows: angle, rate, acceleration; columns: about x, y

    def observation(self, obs: np.ndarray) -> np.ndarray:
        """The agent's observation (OBS_SIZE,) float32 from WaiterEnv's raw observation."""
        obs = np.asarray(obs, float)
        x = chain_state(obs)
        force, stick_slip, mean_slip = self.readings.read(obs, x)
        w, c = self.cfg.tilt_omega, self.cfg.theta_max_rad
        th = self.theta / np.array([[c], [c * w], [c * w * w]])
        out = np.concatenate([
            [min(self.tau / self.ref.t_e, 1.0), self.lam - 1.0, x[0], x[4] / 0.5, x[8]],
            th.ravel(), force,
            self.ref.force_ahead(self.tau, 0.0), self.ref.force_ahead(self.tau, 0.1),
            self.ref.force_ahead(self.tau, 0.2),
            stick_slip, mean_slip, [self.ref.mu / MU_NOMINAL - 1.0, min(obs[-1] - self.tau, 3.0)]])
        return out.astype(np.float32)

    @property
    def lam(self) -> float:
        """The reference clock's rate lambda (lambda_base before the first action)."""
        return self.cfg.lambda_base if self.clock is None else float(self.clock[0])

    def _fade(self, tau: float, theta: np.ndarray) -> np.ndarray:
        """The commanded tilt (3, 2): w(tau) theta with its time derivatives (tilt_taper_s)."""
        T = self.cfg.tilt_taper_s
        x = min(max((self.ref.t_e - tau) / T, 0.0), 1.0)
        w = x**3 * (10 - 15 * x + 6 * x * x)
        dx = -self.lam / T if 0.0 < x < 1.0 else 0.0  # dx/dt
        w1 = 30 * x * x * (1 - x) ** 2 * dx
        w2 = 60 * x * (1 - x) * (1 - 2 * x) * dx * dx
        th, th1, th2 = theta
        return np.array([w * th, w1 * th + w * th1, w2 * th + 2 * w1 * th1 + w * th2])

    def command(self, action, obs: np.ndarray) -> np.ndarray:
        """Normalized jerk (4,) for this step; advances the clock and the tilt filter by one step."""
        a = np.clip(np.asarray(action, float).reshape(-1), -1.0, 1.0)
        x = chain_state(np.asarray(obs, float))
        if self.tau >= self.ref.t_e:
            theta_des = np.zeros(2)
        else:
            f = self.ref.force_ahead(self.tau, self.cfg.tilt_lead_s)
            theta_des = self.cfg.theta_max_rad * a[1:3] + self.cfg.tilt_gain_rad * np.array([-f[1], f[0]])
        s0, s1 = self.cfg.boost_s
        w = min(max((x[0] - s0) / (s1 - s0), 0.0), 1.0)
        lam_des = self.cfg.lambda_base + self.cfg.lambda_boost * w * w * (3 - 2 * w) + self.cfg.lambda_span * a[0]
        if self.clock is None:
            self.clock = np.array([lam_des, 0.0])
        lam, lam_d = self._LdH @ self.clock + self._LbH * lam_des  # at t + H dt
        tau_h = self.tau + self.H * self.dt * 0.5 * (self.lam + lam)
        theta_h = self._fade(tau_h, self._AdH @ self.theta + np.outer(self._BdH, theta_des))
        s, sd, sdd = self.ref.s_state(tau_h)
        if tau_h < self.ref.t_e:
            sd, sdd = sd * lam, sdd * lam * lam + sd * lam_d
        q_l, q1, q2, M = self.ref.level(s)
        wrist = q_l[3:] + M @ theta_h[0]
        wrist_d = q1[3:] * sd + M @ theta_h[1]
        wrist_dd = q2[3:] * sd * sd + q1[3:] * sdd + M @ theta_h[2]
        target = np.concatenate([[s], wrist, [sd], wrist_d, [sdd], wrist_dd])
        free = propagate(x, np.zeros(4), self.H * self.dt)
        u = self._gain @ (target - free).reshape(3, 4)
        new_clock = self._Ld @ self.clock + self._Lb * lam_des
        self.tau = min(self.tau + self.dt * 0.5 * (self.clock[0] + new_clock[0]), self.ref.t_e)
        self.clock = new_clock
        self.theta = self._Ad @ self.theta + np.outer(self._Bd, theta_des)
        return np.clip(u / self.ref.jerk_max, -1.0, 1.0).astype(np.float32)


# --- the training env -----------------------------------------------------------------------
class WaiterResidualEnv(ControllerEnv):
    """Residual RL on the TOPP-RA level-tray motion (module docstring) over WaiterEnv's worlds
    (``interface.ControllerEnv``); a world's TOPP-RA reference costs about a second. The reward is
    ``interface.shaped_reward``'s; with ``config.stop_slip_m`` an episode also ends as a failure
    (``failure_penalty``) on the step a cup's slip, measured by the plant, passes it: the reward
    reads the truth, the observation never does.

    Args:
        scenario: the nominal scenario TOML (default: the paper's).
        config: ResidualConfig.
        families: of "paper", "randomized", "uncertain" (the mix of ``paper_probability``; default
            ``config.families``).
    """

    def __init__(self, scenario: str | None = None, config: ResidualConfig | dict | None = None,
                 families: tuple[str, ...] | None = None, render_mode: str | None = None):
        self.cfg = ResidualConfig.from_dict(config) if isinstance(config, dict) else (config or ResidualConfig())
        super().__init__(scenario, self.cfg.families if families is None else families, render_mode, OBS_SIZE)

    def _build(self, known: Scenario) -> ResidualReference:
        return ResidualReference(known, control_dt_s=self.dt)

    def _controller(self, reference: ResidualReference) -> ResidualController:
        return ResidualController(reference, self.dt, self.cfg, self.env.unwrapped.obs_slices())

    def _reset_options(self, reference: ResidualReference) -> dict:
        return {"wrist0_rad": reference.wrist0}

    def step(self, action):
        obs, r, term, trunc, info = super().step(action)
        stop = self.cfg.stop_slip_m
        if stop is not None and not term and float(np.max(info["cup_slip_m"], initial=0.0)) > stop:
            r -= self.cfg.failure_penalty  # the episode ends here as a failure (stop_slip_m)
            term, info = True, {**info, "failure": f"training stop: a cup slipped more than {stop * 1e3:g} mm"}
        return obs, r, term, trunc, info


# --- the trained policy in WaiterEnv -------------------------------------------------------
class ReferenceAction:
    """The residual's reference as a policy model: ``predict`` gives the zero action (TOPP-RA's
    timing with the reference's boost and the tilt rule, the module docstring). ``ResidualPolicy``
    with it plays what the trained residual starts from: the bench's ``rl-residual-reference``."""

    def predict(self, obs, state=None, episode_start=None, deterministic: bool = True):
        return np.zeros(3, np.float32), None


class ResidualPolicy:
    """A trained residual model as a ``waiter_env.env.protocols.Policy`` for WaiterEnv (jerk mode).

    Args:
        env: the WaiterEnv it acts in.
        model: the SB3 model.
        reference: the known world's ResidualReference (or a Scenario to build it from).
        config: the ResidualConfig it was trained with.
        deterministic: act with the mean action.
    """

    def __init__(self, env, model, reference, config: ResidualConfig | None = None, deterministic: bool = True):
        env = env.unwrapped
        if isinstance(reference, Scenario):
            reference = ResidualReference(reference, control_dt_s=env.control_dt_s)
        self.model, self.reference, self.deterministic = model, reference, deterministic
        self.controller = ResidualController(reference, env.control_dt_s, config, env.obs_slices())

    def predict(self, obs, state=None, episode_start=None, deterministic: bool | None = None):
        """SB3's ``predict`` on the raw WaiterEnv observation: (normalized jerk, None)."""
        return self.act(obs), None

    def act(self, obs: np.ndarray) -> np.ndarray:
        if float(np.asarray(obs)[-1]) == 0.0:  # a new episode: t = 0
            self.controller.reset()
        a, _ = self.model.predict(self.controller.observation(obs), deterministic=self.deterministic)
        return self.controller.command(a, obs)

    def reset_options(self) -> dict:
        return {"wrist0_rad": self.reference.wrist0.copy()}
