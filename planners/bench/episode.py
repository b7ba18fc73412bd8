"""One bench episode: the env on the true world, the policy, the energy meter and the outcome
(``run_episode_spec``, the unit the serial bench and the Ray tasks both run)."""
from __future__ import annotations

import contextlib
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import gymnasium as gym
import numpy as np

from waiter_env.checks import failures, friction_overrun, outcome_checks
from waiter_env.env.waiter import EnvConfig, WaiterEnv
from waiter_env.scenario import Scenario

from .config import BenchConfig, Variant, controller_model, oracle_scenario, variant_scenarios
from .methods import worker_methods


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


def make_bench_env(true: Scenario, ff_path: Path, max_steps: int) -> gym.Env:
    """WaiterEnv (jerk) on the true scenario with the nominal feed-forward, energy metered."""
    config = EnvConfig(feedforward="identified", identified_path=str(ff_path), cup_payload=False)
    env = WaiterEnv(true, "jerk", config=config)
    env.backend = EnergyMeter(env.backend)
    return gym.wrappers.TimeLimit(env, max_episode_steps=max_steps)


def episode_seed(config: BenchConfig, v: Variant) -> int:
    """The env's reset seed of draw ``v``: the same for every method."""
    return config.seed * 100_003 + v.index


@contextlib.contextmanager
def one_math_thread():
    """The block with every BLAS (numpy's, SciPy's, CasADi's MUMPS) and torch on one thread, as in a
    Ray worker of one CPU (Ray sets OMP_NUM_THREADS=1): sums then add up in one order whatever the
    process, and an episode's numbers do not depend on where it ran (two BLAS threads move a plan's
    t_e in the 16th digit). threadpoolctl restores the previous thread counts after it."""
    import casadi  # noqa: F401 (loads CasADi's OpenBLAS, and SciPy its own, so that threadpoolctl finds them)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    torch = sys.modules.get("torch")
    torch_threads = None if torch is None else torch.get_num_threads()
    with threadpool_limits(limits=1):
        if torch is not None:
            torch.set_num_threads(1)
        try:
            yield
        finally:
            if torch is not None:
                torch.set_num_threads(torch_threads)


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
            policy, options = methods.policy(method, known, env.unwrapped, told, v.family)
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


def episode_and_builds(config: BenchConfig, nominal: Scenario, v: Variant, method: str) -> tuple[Episode, dict]:
    """``run_episode_spec`` and what this process has built so far (the Ray executor's task)."""
    episode = run_episode_spec(config, nominal, v, method)
    methods = worker_methods(config, nominal)
    return episode, {"motions_built": dict(methods.built), "ocps_built": methods.transcriptions.built}
