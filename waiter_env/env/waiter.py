"""WaiterEnv: the waiter problem as a Gymnasium environment.

Registered ids (``waiter_env/__init__.py``; docs/env.md has the tables and the version history):
``waiter_env/Waiter-v0`` (jerk actions, the paper's scenario), ``waiter_env/Waiter-torque-v0``
(torque actions plus the gravity torque) and ``waiter_env/WaiterRandomized-v0`` (jerk actions,
domain randomization as ``waiter bench``'s randomized family). In a fresh process, such as a
forkserver worker of SB3's ``SubprocVecEnv``, make them as ``"waiter_env:waiter_env/Waiter-v0"``:
the ``module:`` prefix imports the package, which registers the ids.

Action modes (constructor argument ``action_mode``):
  "jerk" (default): a in [-1, 1]^4 is the normalized jerk of p = (s, q4, q5, q6), the planner's
      own input (eq. 20): u = a * (s_ddd_max, wrist_jerk_max x 3) of the scenario, held for
      ``control_dt_s``. The env integrates the chain exactly (eq. 22), gets q, qd, qdd from the
      IK (eq. 13; ``env.reference``), and the backend tracks them with feed-forward (eq. 11) plus
      cascaded PD at 400 us. The chain stops at s = 0: s cannot go below the path's start, and
      s_dot, s_ddot are then held >= 0 (``env.reward``: trying must pay).
  "torque": a in [-1, 1]^6 is the normalized motor torque, tau = a * tau_max (plus the gravity
      torque at the step's start if ``EnvConfig.torque_offset == "gravity"``), held for
      ``control_dt_s`` without feedback.

Observation: a bounded Box of float64 (``obs_layout``; ``WaiterEnv.obs_slices()`` names the blocks):
  path    3        s, s_dot 1/s, s_ddot 1/s^2
  wrist   9        q4..q6 rad, their rates rad/s, their accelerations rad/s^2
  joints  12       q1..q6 rad, qd1..qd6 rad/s, as the backend measures them
  cups    2 n_cups each cup's offset (x, y) in the tray frame E from its start, m
  time    1        t since reset, s
In jerk mode path and wrist are the integrator chain's state (the reference); in torque mode
they are measured: s is the nearest path point to the wrist centre, rates and accelerations
come from the joints and finite differences over the last inner step. The bounds come from the
scenario (``observation_bounds``): s in [0, 1 + path_margin], joint positions within their
limits, rates and accelerations within OBS_HEADROOM times their limits, cup offsets within
OBS_HEADROOM times the failure slip, t within max_episode_s. A value beyond its bound (only in
a step that fails, or a motion far past every limit) is clipped to it.

Reward and termination: ``waiter_env.env.reward`` (its docstring lists the terms). The env
truncates itself after ``EnvConfig.max_episode_s`` (10 s) whatever ``control_dt_s`` is
(``max_episode_steps`` steps); ``step`` after the episode ended raises ``ResetNeededError``.

Info: ``cup_slip_m`` (n_cups,), ``constraint_ratios`` (dict: qd (6,) and tau (6,) maxima over the
step, stick (n_cups,) = |f_t| / (c f_n) at the step's end with c = min(mu, r / h_com) (eq. 18 and
the tip-over cone, ``CupSpec.stick_ratios``), acc (4,) and jerk (4,) of p against their limits),
``is_success`` (s = 1 at rest, slip within 1 mm, and a legal motion),
``failure`` (None or the reason), ``episode_max_ratios`` (qd, tau, stick: their maxima since
reset against the full limits), ``limits_ok`` (no joint velocity above its limit and no torque
cut at its limit since reset, ``checks.motion_within_limits``), ``friction_overrun`` (the stick
ratio exceeded 1 against the full mu since reset, ``checks.friction_overrun``), ``world`` (the
episode's ``World`` as a dict), ``reward_terms``, ``t_s``, ``saturated_steps``.

Render modes: "rgb_array" (TinyRenderer, headless) and "human" (PyBullet's GUI, paced to real
time; needs a display, so a headless instance lists only "rgb_array" in its metadata). Backends by
name (``waiter_env.env.protocols``): "sim", "hil" (no domain randomization).
"""
from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import gymnasium as gym
import numpy as np
import pinocchio as pin

from .. import MAX_EPISODE_S, MAX_EPISODE_STEPS  # noqa: F401 (planners.rl reads them here)
from ..checks import friction_overrun, motion_within_limits
from ..control import FEEDFORWARD_KINDS, CascadedPDGains, FeedForward, feedforward_model, with_cup_payload
from ..errors import UnreachableError, WaiterError
from ..plant.backend import display_available
from ..plant.simulation import default_start
from ..robot.wrist_ik import wrist_position
from ..scenario import Scenario, load_scenario
from ..trajectory import propagate
from .path_state import PathProjector
from .protocols import make_backend
from .randomization import RandomizeConfig, RandomizeError, World
from .reference import BlockReference
from .reward import RewardConfig, StepOutcome, TerminationConfig, failure_reason, is_success, reward

ACTION_MODES = ("jerk", "torque")
TORQUE_OFFSETS = ("none", "gravity")
STICK_RATIO_CAP = 1e3
OBS_CHAIN_ORDER = [0, 4, 8, 1, 2, 3, 5, 6, 7, 9, 10, 11]  # the chain state as observed: s, s_dot, s_ddot, wrist
OBS_HEADROOM = 2.0  # observation bounds: this many times a rate, acceleration or slip limit


class EnvError(WaiterError, ValueError):
    """A WaiterEnv argument or action is malformed."""


class ResetNeededError(WaiterError, RuntimeError):
    """``step`` was called before ``reset`` or after the episode ended."""


@dataclass(frozen=True)
class EnvConfig:
    """How WaiterEnv runs; validated when built. ``reward``, ``termination`` and ``randomize``
    may be given as dicts of their fields (as a YAML's ``env_kwargs`` holds them).

    Attributes:
        control_dt_s: action hold time, s; a whole number of plant steps.
        max_episode_s: the episode's time limit, s (truncation); steps = round(max_episode_s / control_dt_s).
        feedforward: "nominal", "identified" (needs identified_path) or "none" (PD alone).
        identified_path: identified.json for feedforward="identified".
        cup_payload: the feed-forward model carries the cups as a rigid payload on the tray.
        gains: cascaded PD gains (None: the backend's defaults).
        start_noise_rad: half-width of a uniform, seeded perturbation of the start's q4..q6.
        torque_offset: "none" or "gravity" (torque mode: add the gravity torque).
        randomize: domain randomization of every episode's world (None: the scenario's world).
        reward, termination: see waiter_env.env.reward.
        render_size: (width, height) of rgb_array frames, px.
    """

    control_dt_s: float = 0.01
    max_episode_s: float = MAX_EPISODE_S
    feedforward: str = "nominal"
    identified_path: str | None = None
    cup_payload: bool = True
    gains: CascadedPDGains | None = None
    start_noise_rad: float = 1e-4  # a start repeatable to ~17 counts of a 20-bit encoder: seeds matter
    torque_offset: str = "none"
    randomize: RandomizeConfig | None = None
    reward: RewardConfig = field(default_factory=RewardConfig)
    termination: TerminationConfig = field(default_factory=TerminationConfig)
    render_size: tuple[int, int] = (480, 360)

    def __post_init__(self):
        for name, cls in (("reward", RewardConfig), ("termination", TerminationConfig), ("randomize", RandomizeConfig)):
            value = getattr(self, name)
            if isinstance(value, dict):
                object.__setattr__(self, name, _from_dict(cls, value, f"EnvConfig.{name}"))
            elif value is not None and not isinstance(value, cls):
                raise EnvError(f"EnvConfig.{name} must be a {cls.__name__} or a dict, got {value!r}")
        for name in ("control_dt_s", "max_episode_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0.0 < value < math.inf):
                raise EnvError(f"EnvConfig.{name} must be a positive number of seconds, got {value!r}")
        if self.feedforward not in FEEDFORWARD_KINDS:
            raise EnvError(f"EnvConfig.feedforward {self.feedforward!r} is unknown "
                           f"(known: {', '.join(FEEDFORWARD_KINDS)})")
        if self.torque_offset not in TORQUE_OFFSETS:
            raise EnvError(f"EnvConfig.torque_offset {self.torque_offset!r} is unknown "
                           f"(known: {', '.join(TORQUE_OFFSETS)})")
        if not (isinstance(self.start_noise_rad, (int, float)) and 0.0 <= self.start_noise_rad <= 0.5):
            raise EnvError(f"EnvConfig.start_noise_rad must be in [0, 0.5] rad, got {self.start_noise_rad!r}")
        size = tuple(self.render_size)
        if len(size) != 2 or not all(isinstance(v, (int, np.integer)) and v > 0 for v in size):
            raise EnvError(f"EnvConfig.render_size must be two positive integers (width, height), "
                           f"got {self.render_size!r}")
        object.__setattr__(self, "render_size", (int(size[0]), int(size[1])))

    @classmethod
    def from_dict(cls, values: dict) -> "EnvConfig":
        """An EnvConfig from a dict of its fields (unknown fields are an EnvError)."""
        return _from_dict(cls, values, "EnvConfig")


def _from_dict(cls, values: dict, where: str):
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise EnvError(f"{where} has no field {unknown[0]!r} (known: {', '.join(sorted(known))})")
    return cls(**values)


def obs_layout(n_cups: int) -> tuple[tuple[str, int], ...]:
    """(name, size) of the observation's blocks, in order."""
    return (("path", 3), ("wrist", 9), ("joints", 12), ("cups", 2 * n_cups), ("time", 1))


def observation_bounds(scenario: Scenario, q_min_rad, q_max_rad, n_cups: int, config: EnvConfig):
    """(low, high) of the observation (module docstring), from the scenario's limits, the
    termination's path margin and failure slip, and the time limit."""
    lim, term, k = scenario.limits, config.termination, OBS_HEADROOM
    s_max = 1.0 + term.path_margin
    qd_max = np.asarray(lim.qd_max_rad_s, float)
    # the fastest s_dot an s_ddot within its limit reaches over the whole path, with headroom
    path_hi = [s_max, k * math.sqrt(2.0 * lim.s_dd_max_1_s2 * s_max), k * lim.s_dd_max_1_s2]
    path_lo = [0.0, -path_hi[1], -path_hi[2]]
    wrist_rates = np.concatenate([k * qd_max[3:], np.full(3, k * lim.wrist_qdd_max_rad_s2)])
    cups = np.full(2 * n_cups, k * term.failure_slip_m)
    high = np.concatenate([path_hi, q_max_rad[3:], wrist_rates, q_max_rad, k * qd_max, cups, [config.max_episode_s]])
    low = np.concatenate([path_lo, q_min_rad[3:], -wrist_rates, q_min_rad, -k * qd_max, -cups, [0.0]])
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise EnvError("the scenario's joint limits must be finite for a bounded observation space")
    return low, high


class WaiterEnv(gym.Env):
    """The waiter problem: carry the cups along the path as fast as possible without slip.

    Args:
        scenario: a Scenario or a TOML path (default: the paper's).
        action_mode: "jerk" or "torque" (module docstring).
        render_mode: None, "rgb_array" or "human".
        backend: backend name, "sim" or "hil".
        config: EnvConfig, or a dict of its fields.
        backend_options: extra keyword arguments for the backend.

    Raises:
        EnvError: a malformed argument; RandomizeError: randomization ranges that move a cup off
        the tray; BackendError: an unknown backend.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 100}  # 1 / control_dt_s by default

    def __init__(self, scenario: Scenario | str | None = None, action_mode: str = "jerk",
                 render_mode: str | None = None, backend: str = "sim", config: EnvConfig | dict | None = None,
                 backend_options: dict | None = None):
        if action_mode not in ACTION_MODES:
            raise EnvError(f"unknown action_mode {action_mode!r} (known: {', '.join(ACTION_MODES)})")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise EnvError(f"unknown render_mode {render_mode!r} (known: rgb_array, human)")
        self.scenario = (scenario if isinstance(scenario, Scenario)
                         else load_scenario(*(() if scenario is None else (scenario,))))
        self.config = EnvConfig.from_dict(config) if isinstance(config, dict) else (config or EnvConfig())
        self.action_mode, self.render_mode = action_mode, render_mode
        if self.config.randomize is not None:
            self.config.randomize.check_fits(self.scenario)
        self.model = self.scenario.robot_model()
        self.path = self.scenario.wrist_path()
        self.q_start = default_start(self.scenario)
        options = {"gains": self.config.gains, "q0": self.q_start, "gui": render_mode == "human",
                   "visual_shapes": render_mode is not None, **(backend_options or {})}
        self.backend = make_backend(backend, self.scenario, **options)
        if self.config.randomize is not None and not hasattr(self.backend, "set_world"):
            raise EnvError(f"backend {backend!r} cannot change the world per episode: EnvConfig.randomize needs 'sim'")
        self.dt_s = self.backend.dt_s
        self.n_inner = self._inner_steps(self.config.control_dt_s)
        self.control_dt_s = self.n_inner * self.dt_s
        self.max_episode_steps = max(1, int(round(self.config.max_episode_s / self.control_dt_s)))
        # "human" needs a display: on a headless machine this instance offers rgb_array only
        modes = [m for m in self.metadata["render_modes"] if m != "human" or display_available()]
        self.metadata = {**self.metadata, "render_modes": modes, "render_fps": int(round(1.0 / self.control_dt_s))}
        self._ff_base = feedforward_model(self.model, self.config.feedforward, self.config.identified_path)
        self._inner_t = np.arange(self.n_inner) * self.dt_s
        self._chain_x, self._chain_u = chain_matrices(np.append(self._inner_t, self.control_dt_s))
        self._reference = BlockReference(self.model, self.path, self._inner_t, self.control_dt_s)
        self._set_limits()
        self._set_spaces()
        self._projector = PathProjector(self.path) if action_mode == "torque" else None
        self._x = np.zeros(12)
        self._last_wall = None
        self._world: World | None = None
        self._use_world(World())
        self._ended: str | None = "reset() has not been called"

    # --- construction -----------------------------------------------------------------------
    def _inner_steps(self, control_dt_s: float) -> int:
        n = int(round(control_dt_s / self.dt_s))
        if n < 1 or abs(n * self.dt_s - control_dt_s) > 1e-9:
            raise EnvError(f"control_dt_s = {control_dt_s} s is not a whole number of plant steps "
                           f"of {self.dt_s} s")
        return n

    def _set_limits(self) -> None:
        lim = self.scenario.limits
        self.jerk_max = lim.chain_jerk_max
        self.acc_max = lim.chain_acc_max
        self.tau_max_nm = np.array(lim.tau_max_nm, float)
        self.qd_max_rad_s = np.array(lim.qd_max_rad_s, float)
        self.q_min_rad, self.q_max_rad = self.model.q_min_rad, self.model.q_max_rad

    def _set_spaces(self) -> None:
        n_act = 4 if self.action_mode == "jerk" else 6
        self.action_space = gym.spaces.Box(-1.0, 1.0, (n_act,), np.float32)
        self.layout = obs_layout(self.backend.n_cups)
        low, high = observation_bounds(self.scenario, self.q_min_rad, self.q_max_rad, self.backend.n_cups, self.config)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float64)

    def obs_slices(self) -> dict[str, slice]:
        """The observation's blocks by name (``obs_layout``)."""
        out, i = {}, 0
        for name, n in self.layout:
            out[name] = slice(i, i + n)
            i += n
        return out

    def _use_world(self, world: World) -> None:
        """Make ``world`` the plant's and the controller's (randomization module docstring)."""
        if world == self._world:
            return
        if not world.is_nominal and not hasattr(self.backend, "set_world"):
            raise EnvError("this backend cannot change the world per episode (options['world'] needs 'sim')")
        known = world.known(self.scenario)
        if hasattr(self.backend, "set_world"):
            self.backend.set_world(known, world.truth_seed, self.scenario.cups.mass_kg * world.mass_factor,
                                   world.cup_truth())
        self.mu = float(known.cups.mu)
        self._stick_coefficients = known.cups.contact_coefficients(self.mu).tolist()  # eq. (18) and tip-over
        self.cups_start_E = np.array(known.cups.positions_m, float)
        models = [self.model] + ([self._ff_base] if self._ff_base not in (None, self.model) else [])
        for m in models:
            _place_cup_frames(m, self.cups_start_E)
        ff = self._ff_base
        if ff is not None and self.config.cup_payload:
            ff = with_cup_payload(ff, known.cups)
        self.feedforward = FeedForward(ff)
        self._world = world

    # --- episode ----------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Back to rest at s = 0 with a level tray, seeded (``seed``): the start noise on q4..q6,
        the world's draw when ``EnvConfig.randomize`` is set, and the backend's noise.

        Options: ``wrist0_rad`` (3,) q4..q6 rad instead of the level tray; ``world``: this
        episode's world (a ``World``, a dict of its fields, or "nominal"), instead of a draw.
        """
        super().reset(seed=seed)
        options = options or {}
        unknown = sorted(set(options) - {"wrist0_rad", "world"})
        if unknown:
            raise EnvError(f"unknown reset option {unknown[0]!r} (known: wrist0_rad, world)")
        wrist0 = np.asarray(options.get("wrist0_rad", self.q_start[3:]), float)
        if wrist0.shape != (3,) or not np.all(np.isfinite(wrist0)):
            raise EnvError(f"options['wrist0_rad'] must be 3 finite angles, got {wrist0!r}")
        if "world" in options:
            world = World.from_option(options["world"])
            if len(world.cup_shift_m):
                try:
                    self.scenario.replace(cups__positions_m=world.known(self.scenario).cups.positions_m)
                except WaiterError as exc:
                    raise RandomizeError(f"options['world'] moves a cup off the tray: {exc}") from None
        elif self.config.randomize is not None:
            world = self.config.randomize.draw(self.np_random, self.backend.n_cups)
        else:
            world = World()
        self._use_world(world)
        wrist0 = wrist0 + self.config.start_noise_rad * self.np_random.uniform(-1.0, 1.0, 3)
        q0 = np.concatenate([self.q_start[:3], wrist0])
        self.backend.reset(seed=int(self.np_random.integers(2**31 - 1)), q0=q0)
        self._x = np.zeros(12)
        self._x[1:4] = wrist0
        st = self.backend.state()
        self._state = st
        self._p_meas = None
        if self.action_mode == "torque":
            self._projector.reset()
            self._p_meas = self._measured_p(st.q, st.qd, np.zeros(6))
        self._last_wall = None
        self._steps = 0
        self._episode_max = {"qd": 0.0, "tau": 0.0, "stick": 0.0}
        self._ended = None
        return self._obs(st), self._info(st, self._empty_ratios(), {}, False, None)

    def step(self, action):
        if self._ended is not None:
            raise ResetNeededError(f"step() needs reset() first: {self._ended}")
        a = np.asarray(action, float).reshape(-1)
        if a.shape != self.action_space.shape or not np.isfinite(a).all():
            raise EnvError(f"action must be {self.action_space.shape[0]} finite numbers, got {action!r}")
        a = np.minimum(np.maximum(a, -1.0), 1.0)
        old = self._state
        s_old = self._path_s()
        if self.action_mode == "jerk":
            ratios, failure = self._step_jerk(a)
        else:
            ratios, failure = self._step_torque(a)
        st = self.backend.state()
        self._state = st
        self._steps += 1
        s_new = self._path_s()
        deviation = ratios.pop("_deviation_m", 0.0)
        failure = failure or failure_reason(self.config.termination, s_new, st.cup_slip_m, st.cup_fell,
                                            st.q, self.q_min_rad, self.q_max_rad, deviation)
        for k, peak in self._episode_max.items():
            ratio = ratios[k]
            if ratio.size:
                self._episode_max[k] = max(peak, float(ratio.max()))
        legal = motion_within_limits(self._episode_max["qd"], st.saturated_steps)
        p_dot, p_ddot = self._p_rates()
        success = failure is None and is_success(self.config.termination, s_new, p_dot, p_ddot, st.qd,
                                                 st.cup_slip_m, legal=legal)
        sat_fraction = (st.saturated_steps - old.saturated_steps) / self.n_inner
        outcome = StepOutcome(s_old, s_new, old.cup_slip_m, st.cup_slip_m, ratios["qd"], ratios["stick"],
                              sat_fraction)
        r, terms = reward(self.config.reward, outcome, self.control_dt_s, success, failure is not None)
        terminated = bool(success or failure)
        truncated = not terminated and self._steps >= self.max_episode_steps
        if terminated or truncated:
            self._ended = (f"the episode ended ({'success' if success else failure or 'time limit'}) "
                           f"at t = {st.t_s:.2f} s")
        if self.render_mode == "human":
            self._pace()
        return self._obs(st), r, terminated, truncated, self._info(st, ratios, terms, success, failure)

    # --- the two action modes ---------------------------------------------------------------
    def _step_jerk(self, a: np.ndarray):
        u = a * self.jerk_max
        xs = self._chain_x @ self._x + self._chain_u @ u  # propagate() at the inner times and at dt
        xs, x_new = xs[:-1], xs[-1]
        if x_new[0] < 0.0:  # the path's start is a wall: no way back (env.reward, trying must pay)
            x_new[0], x_new[4], x_new[8] = 0.0, max(x_new[4], 0.0), max(x_new[8], 0.0)
        chain = {"acc": np.abs(x_new[8:]) / self.acc_max, "jerk": np.abs(a)}
        margin = self.config.termination.path_margin
        s_end = x_new[0]
        if s_end > 1.0 + margin:
            self._x = x_new  # the path ends there: nothing to track
            return {**self._empty_ratios(), **chain}, f"s = {s_end:.4f} left the path"
        try:
            q, qd, qdd = self._reference.joints(xs, x_new)
        except UnreachableError as exc:
            return {**self._empty_ratios(), **chain}, f"the path point is out of reach: {exc}"
        self._x = x_new
        outside = (q < self.q_min_rad) | (q > self.q_max_rad)
        if outside.any():
            return ({**self._empty_ratios(), **chain},
                    f"the reference for joint {np.flatnonzero(outside)[0] % 6 + 1} leaves its limits")
        tau_ff = self.feedforward.torque(q, qd, qdd)
        stick = self._stick_ratios(q[-1], qd[-1], qdd[-1])  # from the reference: before the plant runs
        return {**self._peak_ratios(self.backend.track(q, qd, tau_ff)), "stick": stick, **chain}, None

    def _step_torque(self, a: np.ndarray):
        tau = a * self.tau_max_nm
        if self.config.torque_offset == "gravity":
            tau = tau + self.model.gravity_torque(self._state.q)
        block = self.backend.apply_torque(tau, self.n_inner)
        qdd = (block.qd[-1] - (block.qd[-2] if len(block.qd) > 1 else self._state.qd)) / self.dt_s
        ratios = {**self._peak_ratios(block), "stick": self._stick_ratios(block.q[-1], block.qd[-1], qdd)}
        old_p = self._p_meas
        self._p_meas = self._measured_p(block.q[-1], block.qd[-1], qdd)
        ratios["acc"] = np.abs(self._p_meas[8:]) / self.acc_max
        ratios["jerk"] = np.abs(self._p_meas[8:] - old_p[8:]) / self.control_dt_s / self.jerk_max
        ratios["_deviation_m"] = self._deviation_m
        return ratios, None

    def _measured_p(self, q, qd, qdd) -> np.ndarray:
        """Torque mode: (s, q4..q6) and rates from the measured joints (module docstring)."""
        g = self.model.geometry
        r = np.array(wrist_position(g, *q[:3]))
        eps = 1e-6
        v = (np.array(wrist_position(g, *(q[:3] + eps * qd[:3]))) - r) / eps
        s, self._deviation_m = self._projector.project(r)
        sd = self._projector.rate(s, v)
        sdd = 0.0 if self._p_meas is None else (sd - self._p_meas[4]) / self.control_dt_s
        return np.concatenate([[s], q[3:], [sd], qd[3:], [sdd], qdd[3:]])

    def _peak_ratios(self, block) -> dict:
        """The ratios qd and tau: their maxima over the block."""
        return {"qd": np.abs(block.qd).max(axis=0) / self.qd_max_rad_s,
                "tau": np.abs(block.tau_nm).max(axis=0) / self.tau_max_nm}

    def _stick_ratios(self, q, qd, qdd) -> np.ndarray:
        """The cups' stick ratios in the state q, qd, qdd (6,) (the block's end)."""
        f = self.model.cup_specific_forces(q, qd, qdd)
        ratios = []  # robot.model.stick_ratios capped, on a handful of Python floats: the same divisions
        for ft, fz, c in zip(np.hypot(f[:, 0], f[:, 1]).tolist(), f[:, 2].tolist(), self._stick_coefficients):
            r = ft / (c * fz) if fz > 0 else math.inf
            ratios.append(STICK_RATIO_CAP if r > STICK_RATIO_CAP else r)
        return np.array(ratios)

    def _empty_ratios(self) -> dict:
        n = self.backend.n_cups
        return {"qd": np.zeros(6), "tau": np.zeros(6), "stick": np.zeros(n), "acc": np.zeros(4),
                "jerk": np.zeros(4)}

    # --- readouts ---------------------------------------------------------------------------
    def _chain(self) -> np.ndarray:
        return self._x if self.action_mode == "jerk" else self._p_meas

    def _path_s(self) -> float:
        return float(self._chain()[0])

    def _p_rates(self):
        x = self._chain()
        return x[4:8], x[8:]

    def _obs(self, st) -> np.ndarray:
        offsets = (st.cup_positions_E - self.cups_start_E)[:, :2].ravel() if self.backend.n_cups else []
        obs = np.concatenate([self._chain()[OBS_CHAIN_ORDER], st.q, st.qd, offsets, [st.t_s]])
        return np.minimum(np.maximum(obs, self.observation_space.low), self.observation_space.high)

    def _info(self, st, ratios: dict, terms: dict, success: bool, failure: str | None) -> dict:
        peak = dict(self._episode_max)
        return {"cup_slip_m": st.cup_slip_m.copy(), "constraint_ratios": ratios, "is_success": bool(success),
                "failure": failure, "episode_max_ratios": peak,
                "limits_ok": motion_within_limits(peak["qd"], st.saturated_steps),
                "friction_overrun": friction_overrun(peak["stick"]), "world": self._world.to_dict(),
                "reward_terms": terms, "t_s": st.t_s, "saturated_steps": st.saturated_steps}

    def render(self):
        if self.render_mode == "rgb_array":
            return self.backend.render(*self.config.render_size)
        return None

    def _pace(self) -> None:
        now = time.perf_counter()
        if self._last_wall is not None:
            time.sleep(max(0.0, self.control_dt_s - (now - self._last_wall)))
        self._last_wall = time.perf_counter()

    def close(self) -> None:
        if getattr(self, "backend", None) is not None:
            self.backend.close()
            self.backend = None


def _place_cup_frames(model, positions_E) -> None:
    """Move the model's cup frames to the points (n_cups, 3) in E (a world's cup positions)."""
    frames = model.model.frames
    tray = frames[model.tray_frame].placement
    for f, p in zip(model.cup_frames, positions_E):
        frames[f].placement = tray * pin.SE3(np.eye(3), np.asarray(p, float))


def chain_matrices(t_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 12, 12) and (k, 12, 4): x(t_i) = Phi_i x0 + Gamma_i u, eq. (22) solved exactly."""
    eye = np.eye(12)
    phi = np.stack([propagate(eye, np.zeros((12, 4)), np.full(12, t)).T for t in t_s])
    gamma = np.stack([propagate(np.zeros((4, 12)), np.eye(4), np.full(4, t)).T for t in t_s])
    return phi, gamma
