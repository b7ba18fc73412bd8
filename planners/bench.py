"""The planner-vs-RL benchmark (``waiter bench``): the methods on the same scenarios and seeds.

Methods, all played in WaiterEnv's "jerk" mode on the same plant:
  planner  the time-optimal plan (planners.ocp.plan) for the scenario the methods know (below),
           replayed open loop by ``PlannedTrajectoryPolicy``;
  planner-robust  the robust plan (``plan(..., robust=True)``, planners.robust): its constraints
           hold in every world of the known scenario's ``[uncertainty]``; told a world exactly
           (no ranges), it is the planner's plan;
  oracle   the planner told the cups' true world (mu, points, mass, fill; ``oracle_scenario``),
           on the nominal robot like every method: the reference for t_e;
  mpc      the online re-planner (planners.mpc): the OCP re-solved from the measured state every
           period, learning mu from the friction that held and the first slip, and the cup points
           from the tray camera; it knows what the planner knows plus what the env observes;
  toppra   the TOPP-RA level-tray s(t) (planners.toppra_baseline) at the low end of the known
           mu range, replayed the same way (its s_ddot jumps: the env's jerk limit rounds them off);
  rl       the from-scratch RL policy (default: the shipped PPO, ``planners.rl.SHIPPED_POLICY``);
  rl-residual  residual RL on TOPP-RA's motion at the known mu (``planners.rl_residual``): the
           trained policy (default ``planners.rl.SHIPPED_RESIDUAL_POLICY``) tilts the tray and
           scales the timing of that reference;
  naive    a level-tray motion at a constant, low speed with smooth (jerk-continuous) ramps, its
           duration fixed once on the nominal scenario so that every cup sticks with margin
           (stick ratio <= ``naive_stick_ratio`` at mu - 15 %) and velocities and torques stay
           below ``naive_limit_ratio`` of their limits. It is not replanned.

Scenario families, and what the methods know of each world:
  paper       the paper's scenario, N episodes (the plant is deterministic: they repeat). The
              methods know it, ranges included; the plant runs its [truth] robot and nominal cups.
  randomized  N seeded draws around it: mu x U(0.85, 1.15); each cup's (x, y) in E shifted by
              U(-10, 10) mm; a seeded random true robot (``Scenario.with_random_truth``: link
              masses 5-20 % off, centres of mass 1-3 cm, friction 0.5-2x, a tray payload), and
              the cup mass x U(0.9, 1.1). The methods are told the true mu and cup positions
              exactly (no ranges), but not the robot or the cup mass.
  uncertain   N seeded draws of the cups' truth from the scenario's ``[uncertainty]`` (mu, mass
              factor, each cup's offset in its box, fill height), uniform in each range, and a
              seeded random true robot. Every method but the oracle knows only the nominal
              scenario and its ranges; the truth reaches the plant and the judge.
The env's feed-forward (eq. 11) is the known scenario's nominal model plus its nominal cups
(written as an identified-model file, see ``controller_model``).

Per episode: success (WaiterEnv's ``is_success``: s = 1 at rest, every cup within 1 mm, no joint
velocity or torque beyond its full limit; and every check of ``waiter_env.checks.outcome_checks``,
the ones `waiter run` and `waiter hil replay` judge by), t_e (the time of success), the largest cup
slip, the largest constraint ratio (joint velocity, torque and non-slip eq. (18) against the full
limits, and the chain's acceleration and jerk against theirs), the largest stick ratio against the
cups' full true mu and ``friction_overrun`` (it went above 1: reported, not failed, as in ``waiter_env.checks``),
and the energy, the integral of sum_j tau_j^2 over the episode (N^2 m^2 s).

Every episode is one call of ``run_episode_spec``, which depends on (method, draw, seed) alone: it
builds its own env, and motions come from a per-process cache (``worker_methods``) keyed by the
scenario the planner sees. The serial bench calls it in a loop; ``waiter bench --ray`` makes each
call a Ray task (``planners.cluster``); both give the same bench.csv.
"""
from __future__ import annotations

import contextlib
import csv
import ctypes
import io
import json
import sys
import tempfile
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from waiter_env.atomic import atomic_path, write_json
from waiter_env.checks import failures, friction_overrun, outcome_checks
from waiter_env.control import with_cup_payload
from waiter_env.env.waiter import EnvConfig, WaiterEnv
from waiter_env.errors import WaiterError
from waiter_env.figures import new_figure, save_png
from waiter_env.robot.model import stick_ratios
from waiter_env.scenario import PAPER_SCENARIO, Scenario, load_scenario
from waiter_env.trajectory import Trajectory

METHODS = ("planner", "planner-robust", "oracle", "mpc", "toppra", "rl", "rl-residual", "naive")
FAMILIES = ("paper", "randomized", "uncertain")
DEFAULT_FAMILIES = ("paper", "randomized")


class BenchError(WaiterError, ValueError):
    """A benchmark option is out of range."""


@dataclass(frozen=True)
class BenchConfig:
    """What ``run_bench`` runs (see the module docstring)."""

    episodes: int = 20
    seed: int = 0
    policy: str | None = None
    scenario: str = str(PAPER_SCENARIO)
    residual_policy: str | None = None  # rl-residual's policy zip (None: the shipped one)
    families: tuple[str, ...] = DEFAULT_FAMILIES
    methods: tuple[str, ...] = METHODS
    mu_spread: float = 0.15
    cup_shift_m: float = 0.010
    mass_spread: float = 0.10
    naive_stick_ratio: float = 0.5
    naive_limit_ratio: float = 0.5
    max_steps: int = 1000  # control steps per episode (10 s)
    progress: bool = True

    @classmethod
    def from_cli(cls, episodes: int, seed: int, policy, scenario: str, families: str, methods: str | None,
                 residual_policy=None):
        fam = tuple(f.strip() for f in families.split(",") if f.strip())
        meth = METHODS if methods is None else tuple(m.strip() for m in methods.split(",") if m.strip())
        config = cls(episodes=episodes, seed=seed, policy=None if policy is None else str(policy),
                     scenario=str(scenario), families=fam, methods=meth,
                     residual_policy=None if residual_policy is None else str(residual_policy))
        config.check()
        return config

    def check(self) -> None:
        if self.episodes < 1:
            raise BenchError(f"--episodes must be >= 1, got {self.episodes}")
        bad = [f for f in self.families if f not in FAMILIES] or ([] if self.families else ["(none)"])
        if bad:
            raise BenchError(f"unknown scenario family {bad[0]!r} (known: {', '.join(FAMILIES)})")
        bad = [m for m in self.methods if m not in METHODS] or ([] if self.methods else ["(none)"])
        if bad:
            raise BenchError(f"unknown method {bad[0]!r} (known: {', '.join(METHODS)})")
        for policy in (self.policy, self.residual_policy):
            if policy is not None and not Path(policy).is_file():
                raise BenchError(f"policy file not found: {policy}")
        load_scenario(self.scenario)


# --- scenarios -----------------------------------------------------------------------------
@dataclass(frozen=True)
class Variant:
    """One scenario draw: factors and shifts applied to the nominal scenario (1 / 0: none).

    In the randomized family the planners are told mu_factor and cup_shift_m; in the uncertain
    family nobody is: cup_shift_m, payload_factor, true_mu and com_height_factor are the cups'
    truth (``[truth]``), drawn from the scenario's ``[uncertainty]``.
    """

    family: str
    index: int
    mu_factor: float = 1.0
    cup_shift_m: tuple = ()  # (n_cups, 2) x, y shifts in E, m
    truth_seed: int | None = None  # the plant's random true robot (None: the scenario's [truth])
    payload_factor: float = 1.0  # the cups' true mass over the nominal
    true_mu: float | None = None  # the cups' true mu (uncertain family; None: the known one)
    com_height_factor: float = 1.0  # the cups' true centre-of-mass height over the nominal

    @property
    def perturbed(self) -> bool:
        return self.family != "paper"


def draw_variants(config: BenchConfig, nominal: Scenario) -> list[Variant]:
    """The episodes' scenarios, family by family; the randomized ones from one seeded generator."""
    rng = np.random.default_rng(config.seed)
    hidden = np.random.default_rng([config.seed, 1])  # the uncertain family's: the others' draws stay as they were
    out = []
    for family in config.families:
        for k in range(config.episodes):
            if family == "paper":
                out.append(Variant("paper", k))
                continue
            if family == "uncertain":
                truth = nominal.uncertainty.draw(hidden, nominal.cups.mu, nominal.cups.count)
                out.append(Variant("uncertain", k, cup_shift_m=tuple(map(tuple, truth["cup_offsets_m"].tolist())),
                                   truth_seed=int(hidden.integers(2**31)), payload_factor=truth["cup_mass_factor"],
                                   true_mu=truth["mu"], com_height_factor=truth["com_height_factor"]))
                continue
            out.append(Variant(
                "randomized", k,
                mu_factor=float(rng.uniform(1 - config.mu_spread, 1 + config.mu_spread)),
                cup_shift_m=tuple(map(tuple, rng.uniform(-config.cup_shift_m, config.cup_shift_m,
                                                         (nominal.cups.count, 2)))),
                truth_seed=int(rng.integers(2**31)),
                payload_factor=float(rng.uniform(1 - config.mass_spread, 1 + config.mass_spread))))
    return out


def variant_scenarios(nominal: Scenario, v: Variant) -> tuple[Scenario, Scenario]:
    """(known, true): the scenario the planners see and the one the plant runs.

    paper: both the nominal scenario. randomized: the planners are told the draw's mu and cup
    positions exactly (no ``[uncertainty]``), not the robot or the cup mass. uncertain: they know
    the nominal scenario and its ranges; the plant runs the draw's true robot and cups.
    """
    if not v.perturbed:
        return nominal, nominal
    if v.family == "uncertain":
        true = nominal.with_random_truth(v.truth_seed).with_cup_truth(
            v.true_mu, v.payload_factor, np.asarray(v.cup_shift_m, float), v.com_height_factor)
        return nominal, true
    cups = np.asarray(nominal.cups.positions_m, float).copy()
    cups[:, :2] += np.asarray(v.cup_shift_m)
    known = nominal.replace(cups__mu=nominal.cups.mu * v.mu_factor, cups__positions_m=cups, uncertainty={})
    true = known.with_random_truth(v.truth_seed).replace(cups__mass_kg=nominal.cups.mass_kg * v.payload_factor)
    return known, true


def oracle_scenario(known: Scenario, true: Scenario) -> Scenario:
    """What the oracle is told: the cups' true world (mu, points, mass, fill) exactly, on the
    nominal robot like every method."""
    cups = true.true_cups()
    return known.replace(cups__mu=cups.mu, cups__positions_m=cups.positions_m, cups__mass_kg=cups.mass_kg,
                         cups__com_height_m=cups.com_height, uncertainty={})


def lowest_mu(known: Scenario) -> Scenario:
    """``known`` at the low end of its mu range (TOPP-RA's row plans for it)."""
    low = known.uncertainty.mu_range(known.cups.mu)[0]
    return known if low == known.cups.mu else known.replace(cups__mu=low)


def controller_model(known: Scenario, path: Path) -> Path:
    """The feed-forward's belief: the known scenario's nominal model carrying the nominal cups,
    written as an identified-model file (``standard_equivalent``) for EnvConfig(feedforward="identified")."""
    model = with_cup_payload(known.robot_model(), known.cups)
    write_json(path, {"standard_equivalent": model.standard_parameters().tolist(),
                      "note": "nominal parameters with the cups as a rigid payload (waiter bench)"})
    return path


# --- trajectories for the level-tray methods ----------------------------------------------
def smooth_cruise(T: float, ramp_fraction: float = 0.25):
    """s(t) on [0, T]: constant speed with jerk-continuous ramps (acceleration 1 - cos) of
    ramp_fraction * T at both ends, from rest at s = 0 to rest at s = 1."""
    Tr = ramp_fraction * T
    v = 1.0 / (T - Tr)

    def up(t):  # the ramp from rest: s, sd, sdd at 0 <= t <= Tr
        w = 2 * np.pi / Tr
        sdd = v / Tr * (1 - np.cos(w * t))
        sd = v / Tr * (t - np.sin(w * t) / w)
        s = v / Tr * (t * t / 2 + (np.cos(w * t) - 1) / (w * w))
        return s, sd, sdd

    def sample(t):
        t = np.clip(np.asarray(t, float), 0.0, T)
        s1, sd1, sdd1 = up(np.minimum(t, Tr))
        s3, sd3, sdd3 = up(np.minimum(T - t, Tr))
        cruise = (t > Tr) & (t < T - Tr)
        s = np.where(t <= Tr, s1, np.where(cruise, v * Tr / 2 + v * (t - Tr), 1.0 - s3))
        sd = np.where(t <= Tr, sd1, np.where(cruise, v, sd3))
        sdd = np.where(t <= Tr, sdd1, np.where(cruise, 0.0, -sdd3))
        return s, sd, sdd

    return sample


def naive_duration(scenario: Scenario, model, level_path, config: BenchConfig, step_s: float = 0.25,
                   t_max_s: float = 9.0) -> tuple[float, dict]:
    """The shortest T (multiple of step_s) whose smooth cruise keeps every cup's stick ratio at
    mu x (1 - mu_spread) and every velocity and torque ratio below the naive margins."""
    lim = scenario.limits
    mu_low = scenario.cups.mu * (1 - config.mu_spread)
    for T in np.arange(1.0, t_max_s + 1e-9, step_s):
        t = np.linspace(0.0, T, 801)
        q, qd, qdd = level_path.joint_motion(*smooth_cruise(T)(t))
        f = np.array([model.cup_specific_forces(*k) for k in zip(q, qd, qdd)])
        stick = float(stick_ratios(f, mu_low).max())
        qd_ratio = float((np.abs(qd) / np.asarray(lim.qd_max_rad_s)).max())
        tau = model.inverse_dynamics(q, qd, qdd)
        tau_ratio = float((np.abs(tau) / np.asarray(lim.tau_max_nm)).max())
        if stick <= config.naive_stick_ratio and max(qd_ratio, tau_ratio) <= config.naive_limit_ratio:
            return float(T), {"stick_ratio_at_mu_low": stick, "qd_ratio": qd_ratio, "tau_ratio": tau_ratio}
    raise BenchError(f"no naive duration up to {t_max_s} s keeps the stick ratio below {config.naive_stick_ratio}")


# --- episodes ------------------------------------------------------------------------------
class EnergyMeter:
    """Wraps a backend (``waiter_env.env.protocols.Backend``): integrates sum_j tau_j^2 dt over every
    block it runs and keeps, on the 400 us grid, the joints' lowest and highest positions and their
    largest speeds (for ``outcome_checks``); everything else passes through to the real backend."""

    def __init__(self, backend):
        self._backend = backend
        self.energy = 0.0
        self.q_range = None  # (2, 6): lowest and highest joint positions since reset, rad
        self.qd_abs_max = np.zeros(6)  # largest |qd| per joint since reset, rad/s

    def __getattr__(self, name):
        return getattr(self._backend, name)

    def reset(self, seed=None, q0=None):
        self.energy = 0.0
        self.q_range = None
        self.qd_abs_max = np.zeros(6)
        return self._backend.reset(seed=seed, q0=q0)

    def _count(self, block):
        self.energy += float(np.sum(block.tau_nm ** 2)) * self._backend.dt_s
        q = np.asarray(block.q, float).reshape(-1, 6)
        if len(q):
            lo, hi = q.min(axis=0), q.max(axis=0)
            if self.q_range is not None:
                lo, hi = np.minimum(lo, self.q_range[0]), np.maximum(hi, self.q_range[1])
            self.q_range = np.stack([lo, hi])
            self.qd_abs_max = np.maximum(self.qd_abs_max, np.abs(np.asarray(block.qd, float)).max(axis=0))
        return block

    def track(self, q_ref, qd_ref, tau_ff):
        return self._count(self._backend.track(q_ref, qd_ref, tau_ff))

    def apply_torque(self, tau, n_steps):
        return self._count(self._backend.apply_torque(tau, n_steps))


@dataclass
class Episode:
    """One method on one scenario draw."""

    method: str
    family: str
    index: int
    success: bool
    t_e_s: float | None
    max_slip_m: float
    max_ratio: float
    energy_nm2s: float
    episode_return: float
    failure: str | None
    ratios: dict = field(default_factory=dict)
    planned_t_e_s: float | None = None  # the motion's own duration (plans), s
    max_stick_ratio: float = float("nan")  # the largest |f_t| / (mu f_n) against the full (true) mu
    friction_overrun: bool | None = None  # max_stick_ratio above 1 (checks.friction_overrun)
    checks: dict = field(default_factory=dict)  # waiter_env.checks.outcome_checks of the episode
    replan: dict = field(default_factory=dict)  # an online re-planner's timing (MpcPolicy.replan_stats)
    wall_s: float = float("nan")  # wall time of the whole episode (planning included), s


def run_episode(env: gym.Env, policy, method: str, v: Variant, seed: int, reset_options=None,
                true_mu: float | None = None) -> Episode:
    """Play ``policy`` in ``env`` (a TimeLimit over WaiterEnv whose backend is an EnergyMeter) and
    judge it: WaiterEnv's ``is_success`` (a legal motion included) and every check of ``outcome_checks``.
    The env's stick ratio is against the mu the controller knows; ``true_mu`` rescales it to the
    cups' true mu (at the nominal cup points)."""
    obs, info = env.reset(seed=seed, options=reset_options)
    total = 0.0
    slip = np.zeros(len(info["cup_slip_m"]))
    family_max = {k: 0.0 for k in ("qd", "tau", "stick", "acc", "jerk")}
    term = trunc = False
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(policy.act(obs))
        total += r
        slip = np.maximum(slip, np.asarray(info["cup_slip_m"], float))
        for k in family_max:
            family_max[k] = max(family_max[k], float(np.max(info["constraint_ratios"][k], initial=0.0)))
    wrapped = env.unwrapped
    meter, state = wrapped.backend, wrapped.backend.state()
    q_seen = meter.q_range if meter.q_range is not None else np.asarray(state.q, float)[None]
    checks = outcome_checks(slip, state.cup_fell, q_seen, wrapped.q_min_rad, wrapped.q_max_rad,
                            int(info["saturated_steps"]), qd=meter.qd_abs_max, qd_max_rad_s=wrapped.qd_max_rad_s)
    success = bool(info["is_success"]) and all(c["ok"] for c in checks.values())
    failure = info["failure"]
    if failure is None and not success:
        failure = "; ".join(failures(checks)) or "time limit: not at rest at s = 1"
    stick = float(info["episode_max_ratios"]["stick"]) * (1.0 if true_mu is None else wrapped.mu / true_mu)
    return Episode(method, v.family, v.index, success, float(info["t_s"]) if success else None,
                   float(slip.max(initial=0.0)), max(family_max.values()), meter.energy, total, failure, family_max,
                   max_stick_ratio=stick, friction_overrun=friction_overrun(stick), checks=checks)


def failed_episode(method: str, v: Variant, reason: str) -> Episode:
    """A method that could not produce a motion for this scenario (planning failed)."""
    return Episode(method, v.family, v.index, False, None, float("nan"), float("nan"), float("nan"),
                   float("nan"), reason)


PLAN_CACHE_SIZE = 8  # motions kept per process: the paper family's repeat, randomized draws do not


class Methods:
    """Builds each method's policy for a scenario draw. Motions (a plan with its compiled OCP, a
    TOPP-RA or naive trajectory) are cached per known scenario, the last ``PLAN_CACHE_SIZE`` of
    them; ``built`` counts the motions computed, per method."""

    def __init__(self, config: BenchConfig, nominal: Scenario):
        self.config = config
        self.nominal = nominal
        self._plans: OrderedDict = OrderedDict()
        self.built: dict = {}
        self._models: dict = {}  # the RL policies and the MPC policies, built when first asked for
        self._naive_found: tuple | None = None
        from .ocp_nlp import TranscriptionCache
        self.transcriptions = TranscriptionCache()  # one compiled OCP serves every draw

    @property
    def _rl_model(self):
        if "rl" not in self._models:
            from .rl import load_model
            self._models["rl"] = load_model(self.config.policy)
        return self._models["rl"]

    @property
    def residual_path(self):
        from .rl import SHIPPED_RESIDUAL_POLICY
        return self.config.residual_policy or SHIPPED_RESIDUAL_POLICY

    @property
    def _residual_model(self):
        if "rl-residual" not in self._models:
            from .rl import load_model
            self._models["rl-residual"] = load_model(self.residual_path)
        return self._models["rl-residual"]

    @property
    def naive_T(self) -> float:
        """The naive motion's duration (``naive_duration`` on the nominal scenario, found once)."""
        return self._naive_duration()[0]

    @property
    def naive_check(self) -> dict:
        return self._naive_duration()[1]

    def _naive_duration(self) -> tuple:
        from .toppra_baseline import LevelTrayPath

        if self._naive_found is None:
            model = self.nominal.robot_model()
            self._naive_found = naive_duration(self.nominal, model, LevelTrayPath(model, self.nominal.wrist_path()),
                                               self.config)
        return self._naive_found

    def _cached(self, key: str, known: Scenario, build, ignore: tuple = ()):
        """``build(known)``, computed once per (key, known without the sections ``ignore``)."""
        seen = {name: part for name, part in known.to_dict().items() if name not in ignore}
        k = (key, json.dumps(seen, sort_keys=True, default=str))
        if k in self._plans:
            self._plans.move_to_end(k)
            return self._plans[k]
        try:
            value = build(known)
        except WaiterError as exc:
            value = exc
        self.built[key] = self.built.get(key, 0) + 1
        self._plans[k] = value
        while len(self._plans) > PLAN_CACHE_SIZE:
            self._plans.popitem(last=False)
        return value

    def policy(self, method: str, known: Scenario, env: WaiterEnv, oracle: Scenario | None = None):
        """(policy, reset options), or a WaiterError if the method has no motion for ``known``;
        ``oracle``: what the oracle is told (``oracle_scenario``; default ``known``)."""
        from .policies import PlannedTrajectoryPolicy
        from .rl import RLPolicy

        if method == "rl":
            return RLPolicy(env, self._rl_model), None
        if method == "mpc":
            return self._mpc_policy(known, env.control_dt_s), None
        if method == "rl-residual":
            from .rl import residual_policy
            traj = self._cached("toppra", known, self._toppra)
            if isinstance(traj, Exception):
                return traj, None
            policy = residual_policy(env, known, self.residual_path, self._residual_model, traj)
            return policy, policy.reset_options()
        traj = self.motion(method, known, oracle or known)
        if isinstance(traj, Exception):
            return traj, None
        policy = PlannedTrajectoryPolicy(traj, env.control_dt_s, scenario=known)
        return policy, policy.reset_options()

    def motion(self, method: str, known: Scenario, oracle: Scenario):
        """The trajectory (or the WaiterError) a planning method replays; the nominal plan ignores
        ``[uncertainty]``, so the oracle and the planner share one when they are told the same."""
        if method in ("planner", "oracle"):
            return self._cached("planner", known if method == "planner" else oracle, self._plan, ("uncertainty",))
        if method == "planner-robust":
            if known.uncertainty.is_empty:  # told exactly: nothing to be robust against
                return self._cached("planner", known, self._plan, ("uncertainty",))
            return self._cached(method, known, self._plan_robust)
        if method == "toppra":
            return self._cached(method, lowest_mu(known), self._toppra)
        return self._cached(method, self.nominal, self._naive)

    def _mpc_policy(self, known: Scenario, control_dt_s: float):
        """One ``MpcPolicy`` per known scenario, kept: it starts afresh each episode, and its
        compiled OCP serves them all."""
        from .mpc import MpcPolicy
        key = ("mpc", json.dumps(known.to_dict(), sort_keys=True, default=str), control_dt_s)
        if key not in self._models:
            self._models[key] = MpcPolicy(known, control_dt_s, transcriptions=self.transcriptions)
        return self._models[key]

    def _plan(self, known: Scenario) -> Trajectory:
        from .ocp import plan
        return plan(known, known.robot_model(), self._plan_options(), transcriptions=self.transcriptions)

    def _plan_robust(self, known: Scenario) -> Trajectory:
        from .ocp import plan
        return plan(known, known.robot_model(), self._plan_options(), transcriptions=self.transcriptions,
                    robust=True)

    def compile_planner(self, known: Scenario) -> None:
        """The planner's OCP for ``known`` built and compiled, not solved (``ocp.compile_ocp``)."""
        from .ocp import compile_ocp
        compile_ocp(known, known.robot_model(), self._plan_options(), self.transcriptions)

    @staticmethod
    def _plan_options():
        from .ocp import OcpOptions
        return OcpOptions(progress=False, level_check=False)

    @staticmethod
    def _toppra(known: Scenario) -> Trajectory:
        from .toppra_baseline import level_tray_trajectory, plan_level_tray
        model = known.robot_model()
        base = plan_level_tray(known, model)
        return level_tray_trajectory(known, model, base.path, base.t_e, base.sample,
                                     {"method": "toppra", "t_e": base.t_e})

    def _naive(self, known: Scenario) -> Trajectory:
        from .toppra_baseline import LevelTrayPath, level_tray_trajectory
        model = known.robot_model()
        return level_tray_trajectory(known, model, LevelTrayPath(model, known.wrist_path()), self.naive_T,
                                     smooth_cruise(self.naive_T), {"method": "naive", "t_e": self.naive_T})


_WORKER: dict = {}  # this process's Methods: {"key": ..., "methods": Methods}


def worker_methods(config: BenchConfig, nominal: Scenario) -> Methods:
    """This process's ``Methods`` for ``config`` and ``nominal``, built once and kept (a Ray worker
    keeps it across its episodes: the RL policy is loaded and the naive duration found once)."""
    key = json.dumps({"methods": list(config.methods), "policy": config.policy,
                      "residual_policy": config.residual_policy, "mu_spread": config.mu_spread,
                      "naive": [config.naive_stick_ratio, config.naive_limit_ratio],
                      "scenario": nominal.sha256()})
    if _WORKER.get("key") != key:
        _WORKER.clear()
        _WORKER.update(key=key, methods=Methods(config, nominal))
    return _WORKER["methods"]


def naive_for(config: BenchConfig, nominal: Scenario) -> tuple[float, dict]:
    """The naive motion's duration and its check (this process's ``Methods`` has them if it ran)."""
    from .toppra_baseline import LevelTrayPath

    held = _WORKER.get("methods")
    if held is not None and held.nominal.sha256() == nominal.sha256() and held.config.mu_spread == config.mu_spread:
        return held.naive_T, held.naive_check
    model = nominal.robot_model()
    return naive_duration(nominal, model, LevelTrayPath(model, nominal.wrist_path()), config)


def make_bench_env(true: Scenario, ff_path: Path, max_steps: int) -> gym.Env:
    """WaiterEnv (jerk) on the true scenario with the nominal feed-forward, energy metered."""
    config = EnvConfig(feedforward="identified", identified_path=str(ff_path), cup_payload=False)
    env = WaiterEnv(true, "jerk", config=config)
    env.backend = EnergyMeter(env.backend)
    return gym.wrappers.TimeLimit(env, max_episode_steps=max_steps)


def episode_seed(config: BenchConfig, v: Variant) -> int:
    """The env's reset seed of draw ``v``: the same for every method."""
    return config.seed * 100_003 + v.index


# (set, get) entry points of the OpenBLAS builds that numpy, SciPy and CasADi (MUMPS) ship
OPENBLAS_THREADS = (("openblas_set_num_threads", "openblas_get_num_threads"),
                    ("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
                    ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"))


def _openblas_libraries() -> list:
    """(set, get) ctypes functions of every OpenBLAS loaded in this process (Linux; elsewhere none)."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    found = []
    for path in sorted({line.split()[-1] for line in maps.splitlines() if "openblas" in line and "/" in line}):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in OPENBLAS_THREADS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                found.append((getattr(lib, set_name), getattr(lib, get_name)))
                break
    return found


@contextlib.contextmanager
def one_math_thread():
    """The block with every OpenBLAS (numpy's, SciPy's, CasADi's) and torch on one thread, as in a
    Ray worker of one CPU (Ray sets OMP_NUM_THREADS=1): sums then add up in one order whatever the
    process, and an episode's numbers do not depend on where it ran (two BLAS threads move a plan's
    t_e in the 16th digit). The previous thread counts come back after it."""
    import casadi  # noqa: F401 (loads CasADi's OpenBLAS, and SciPy its own, so that they are found below)
    import scipy.linalg  # noqa: F401

    restore = []
    for set_threads, get_threads in _openblas_libraries():
        restore.append((set_threads, int(get_threads())))
        set_threads(1)
    torch = sys.modules.get("torch")
    if torch is not None:
        restore.append((torch.set_num_threads, torch.get_num_threads()))
        torch.set_num_threads(1)
    try:
        yield
    finally:
        for set_threads, n in reversed(restore):
            set_threads(n)


def run_episode_spec(config: BenchConfig, nominal: Scenario, v: Variant, method: str) -> Episode:
    """``method`` on draw ``v``, from its arguments alone: a fresh env, the motion from this process's
    cache (``worker_methods``), one math thread (``one_math_thread``). The serial bench and the Ray
    tasks both call this."""
    start = time.perf_counter()
    methods = worker_methods(config, nominal)
    known, true = variant_scenarios(nominal, v)
    with one_math_thread(), tempfile.TemporaryDirectory(prefix="waiter_bench_") as tmp:
        env = make_bench_env(true, controller_model(known, Path(tmp) / "controller.json"), config.max_steps)
        try:
            told = oracle_scenario(known, true) if method == "oracle" else None  # a validated copy: ~20 ms
            policy, options = methods.policy(method, known, env.unwrapped, told)
            if isinstance(policy, Exception):
                episode = failed_episode(method, v, f"no motion: {policy}")
            else:
                episode = run_episode(env, policy, method, v, episode_seed(config, v), options,
                                      true_mu=true.true_cups().mu)
                traj = getattr(policy, "trajectory", None)
                episode.planned_t_e_s = None if traj is None else traj.t_e
                if hasattr(policy, "replan_stats"):
                    episode.replan = policy.replan_stats()
        finally:
            env.close()
    episode.wall_s = time.perf_counter() - start
    return episode


# --- the whole benchmark -------------------------------------------------------------------
@dataclass
class BenchReport:
    episodes: list
    rows: list  # one dict per method, over all episodes
    family_rows: list  # one dict per (family, method)
    markdown: str
    files: dict
    meta: dict


def run_bench(config: BenchConfig, out: str | Path, cluster=None) -> BenchReport:
    """Run every method on every scenario draw; write bench.csv, bench.md, bench.json, bench.png.

    ``cluster``: a ``planners.cluster.ClusterConfig`` to run each episode as a Ray task (None: one
    after another in this process). The table is the same either way.
    """
    config.check()
    out = Path(out)
    start = time.perf_counter()
    nominal = load_scenario(config.scenario)
    variants = draw_variants(config, nominal)
    specs = [(v, m) for v in variants for m in config.methods]
    records = partial(write_controller_records, nominal, variants, out / "variants")
    report = partial(bench_report, config, nominal, variants, out, start)
    if cluster is None:
        records()
        episodes = []
        for v, method in tqdm(specs, desc="bench", unit="episode", disable=not config.progress):
            episodes.append(run_episode_spec(config, nominal, v, method))
        methods = worker_methods(config, nominal)
        return report(episodes, {"executor": "serial", "retries": 0, "motions_built": dict(methods.built),
                                 "ocps_built": methods.transcriptions.built})
    # local workers share this machine's compile cache: fill it while Ray starts; the records need
    # a core the episodes leave free (planners.cluster.run_bench_episodes)
    prepare = [partial(compile_for_workers, config, nominal, variants)] if cluster.address is None else []
    # the cluster gets this module: planners.cluster does not import planners.bench, nor it cluster
    return cluster.run_bench_episodes(sys.modules[__name__], config, nominal, specs, prepare=prepare,
                                      spare=[records], finish=report)


def compile_for_workers(config: BenchConfig, nominal: Scenario, variants: list) -> None:
    """The planner's OCP compiled into this machine's compile cache (``ocp_nlp.jit_cache_dir``), so
    that workers on this machine load it instead of compiling it. One OCP serves every draw (its
    cups, payload and mu are parameters). A draw the planner cannot plan is left to its episode."""
    if "planner" not in config.methods or not variants:
        return
    try:
        Methods(config, nominal).compile_planner(variant_scenarios(nominal, variants[0])[0])
    except WaiterError:
        return


def write_controller_records(nominal: Scenario, variants: list, folder: Path) -> None:
    """The records of each draw: its feed-forward model, ``folder/<family>_<index>_controller.json``,
    and the world the plant simulated, robot and cups (``Scenario.truth_report``), ``..._truth.json``."""
    for v in variants:
        known, true = variant_scenarios(nominal, v)
        name = f"{v.family}_{v.index:03d}"
        controller_model(known, folder / f"{name}_controller.json")
        write_json(folder / f"{name}_truth.json", true.truth_report())


def bench_report(config: BenchConfig, nominal: Scenario, variants: list, out: Path, start: float,
                 episodes: list, executor: dict) -> BenchReport:
    """Aggregate the episodes and write the report files (``run_bench``)."""
    naive_T, naive_check = naive_for(config, nominal) if "naive" in config.methods else (None, None)
    rows = [aggregate([e for e in episodes if e.method == m], m, "all") for m in config.methods]
    family_rows = [aggregate([e for e in episodes if e.method == m and e.family == f], m, f)
                   for f in config.families for m in config.methods]
    meta = {"config": asdict(config), "wall_s": time.perf_counter() - start, "naive_duration_s": naive_T,
            "naive_check": naive_check, "retries": executor["retries"], "executor": executor}
    md = markdown(rows, family_rows, config, meta)
    files = write_report(out, episodes, rows, family_rows, md, meta, variants)
    return BenchReport(episodes, rows, family_rows, md, files, meta)


def aggregate(eps: list, method: str, family: str) -> dict:
    """The table row of ``eps``: success rate, t_e mean/min over successes, worst slip and ratio, mean
    energy, the largest stick ratio against the full mu, and ``friction_overrun_rate``, the share of
    episodes whose stick ratio went above 1 (more friction asked than the full mu gives)."""
    ok = [e.t_e_s for e in eps if e.success]
    finite = lambda xs: [x for x in xs if np.isfinite(x)]
    slips, ratios, energies, sticks = (finite([getattr(e, a) for e in eps])
                                       for a in ("max_slip_m", "max_ratio", "energy_nm2s", "max_stick_ratio"))
    overruns = [bool(e.friction_overrun) for e in eps if e.friction_overrun is not None]
    replans = [e.replan for e in eps if e.replan]
    return {"method": method, "family": family, "episodes": len(eps),
            "success_rate": len(ok) / len(eps) if eps else float("nan"),
            "t_e_mean_s": float(np.mean(ok)) if ok else float("nan"),
            "t_e_min_s": float(np.min(ok)) if ok else float("nan"),
            "max_slip_mm": 1e3 * max(slips) if slips else float("nan"),
            "max_constraint_ratio": max(ratios) if ratios else float("nan"),
            "friction_overrun_rate": float(np.mean(overruns)) if overruns else float("nan"),
            "energy_mean_nm2s": float(np.mean(energies)) if energies else float("nan"),
            "max_stick_ratio": max(sticks) if sticks else float("nan"), **_replan_columns(replans)}


def _replan_columns(replans: list) -> dict:
    """An online re-planner's timing over the episodes (NaN and 0 for the methods that plan once)."""
    nan = float("nan")
    return {"replan_period_s": replans[0]["period_s"] if replans else nan,
            "replan_p50_s_median": float(np.median([r["solve_p50_s"] for r in replans])) if replans else nan,
            "replan_p99_s_max": max(r["solve_p99_s"] for r in replans) if replans else nan,
            "replan_max_s": max(r["solve_max_s"] for r in replans) if replans else nan,
            "replans": sum(r["replans"] for r in replans), "replans_late": sum(r["late"] for r in replans),
            "replans_failed": sum(r["failed"] for r in replans),
            "replans_unfinished": sum(r.get("unfinished", 0) for r in replans),
            "episodes_p99_at_period": sum(r["solve_p99_s"] >= r["period_s"] for r in replans)}


COLUMNS = (("method", "method", "{}"), ("episodes", "episodes", "{}"), ("success_rate", "success", "{:.0%}"),
           ("t_e_mean_s", "mean t_e (s)", "{:.3f}"), ("t_e_min_s", "min t_e (s)", "{:.3f}"),
           ("max_slip_mm", "max slip (mm)", "{:.2f}"), ("max_constraint_ratio", "max constraint ratio", "{:.3f}"),
           ("friction_overrun_rate", "friction overrun", "{:.0%}"),
           ("energy_mean_nm2s", "energy ∫τ² (N²m²s)", "{:.3g}"),
           ("max_stick_ratio", "max stick ratio (full mu)", "{:.3f}"))


KNEW = {  # what each method is told, beside what the env observes (docs/env.md)
    "planner": "the known scenario's nominal cups (mu, points, mass, fill), open loop",
    "planner-robust": "the known scenario and its [uncertainty] ranges, open loop",
    "oracle": "the cups' true mu, points, mass and fill, open loop",
    "toppra": "the known scenario at the low end of its mu range, open loop",
    "mpc": "the known scenario and its ranges, then what the env observes: it re-plans from the measured state",
    "rl": "what the env observes (path and joint state, each cup's offset on the tray)",
    "rl-residual": "what the env observes, on TOPP-RA's reference at the known mu",
    "naive": "the nominal scenario, open loop",
}
FAMILY_KNOWN = {"paper": "the paper's scenario as it is (the plant runs its [truth] robot)",
                "randomized": "the draw's mu and cup points exactly, not its robot or cup mass",
                "uncertain": "the nominal scenario and its ranges; the cups' truth and the robot are hidden"}


def _knowledge(config: BenchConfig) -> list[str]:
    """The markdown lines saying what each family's methods knew and what each method was told."""
    lines = ["", "What the methods knew. No method is told the true robot."]
    lines += [f"- family `{f}`: {FAMILY_KNOWN[f]}" for f in config.families]
    lines += [f"- `{m}`: {KNEW[m]}" for m in config.methods]
    return lines


def _table(rows: list) -> str:
    head = "| " + " | ".join(c[1] for c in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    body = ["| " + " | ".join("-" if isinstance(r[k], float) and not np.isfinite(r[k]) else f.format(r[k])
                              for k, _, f in COLUMNS) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def markdown(rows, family_rows, config: BenchConfig, meta: dict) -> str:
    fams = ", ".join(config.families)
    parts = [f"## Benchmark: {config.episodes} episodes per method and family ({fams}), seed {config.seed}",
             "", "All scenarios:", "", _table(rows)]
    for f in config.families:
        parts += ["", f"Family `{f}`:", "", _table([r for r in family_rows if r["family"] == f])]
    parts += _knowledge(config)
    parts += [f"\n`{r['method']}` re-planned every {1e3 * r['replan_period_s']:.0f} ms: {r['replans']} re-plans, "
              f"solve time median p50 {1e3 * r['replan_p50_s_median']:.0f} ms, worst episode's p99 "
              f"{1e3 * r['replan_p99_s_max']:.0f} ms, max {1e3 * r['replan_max_s']:.0f} ms; {r['replans_late']} late, "
              f"{r['replans_failed']} failed, {r['replans_unfinished']} cut short by the iteration budget (not "
              f"played); p99 at or above the period in {r['episodes_p99_at_period']} episodes."
              for r in rows if r["replans"]]
    parts += ["", "t_e: time to rest at s = 1 (successful episodes only). "
                  + ("" if meta["naive_duration_s"] is None else
                     f"Naive motion: {meta['naive_duration_s']:.2f} s smooth cruise. ")
                  + f"Wall time {meta['wall_s']:.0f} s"
                  f"{_executor_note(meta['executor'])}."]
    return "\n".join(parts)


def _executor_note(executor: dict) -> str:
    if executor["executor"] != "ray":
        return ""
    retried = f", {executor['retries']} episode(s) retried after a worker died" if executor["retries"] else ""
    return f" on Ray ({executor['cluster_cpus']:g} CPUs{retried})"


def write_report(out: Path, episodes, rows, family_rows, md: str, meta: dict, variants) -> dict:
    files = {"csv": out / "bench.csv", "family_csv": out / "bench_families.csv", "md": out / "bench.md",
             "json": out / "bench.json", "png": out / "bench.png"}
    for key, data in (("csv", rows), ("family_csv", family_rows)):
        buf = io.StringIO()
        writer = csv.DictWriter(buf, fieldnames=list(data[0]))
        writer.writeheader()
        writer.writerows(data)
        with atomic_path(files[key]) as tmp:
            tmp.write_text(buf.getvalue())
    with atomic_path(files["md"]) as tmp:
        tmp.write_text(md + "\n")
    write_json(files["json"], {**meta, "rows": rows, "family_rows": family_rows,
                               "episodes": [asdict(e) for e in episodes], "variants": [asdict(v) for v in variants]})
    plot_bench(family_rows, files["png"])
    return files


def plot_bench(family_rows: list, path: Path) -> None:
    """Bars per method and family: success rate, mean t_e, worst slip, mean energy (PNG; drawn on
    its own Agg canvas, matplotlib's global backend is left alone)."""
    methods = list(dict.fromkeys(r["method"] for r in family_rows))
    families = list(dict.fromkeys(r["family"] for r in family_rows))
    panels = (("success_rate", "success rate"), ("t_e_mean_s", "mean t_e (s)"),
              ("max_slip_mm", "max cup slip (mm)"), ("energy_mean_nm2s", "mean ∫τ² dt (N²m²s)"))
    fig = new_figure((14, 4.3), constrained=False)
    axes = fig.subplots(1, len(panels))
    width = 0.8 / len(families)
    x = np.arange(len(methods))
    for ax, (key, label) in zip(axes, panels):
        for i, fam in enumerate(families):
            vals = [next(r[key] for r in family_rows if r["method"] == m and r["family"] == fam) for m in methods]
            ax.bar(x + (i - (len(families) - 1) / 2) * width, np.nan_to_num(vals, nan=0.0), width, label=fam)
        ax.set_xticks(x, methods, rotation=30, ha="right", fontsize=8)
        ax.set_title(label)
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    save_png(fig, path)
