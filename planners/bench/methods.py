"""Each method's policy for a scenario draw (``Methods``), with the motions cached per process."""
from __future__ import annotations

import json
from collections import OrderedDict

from waiter_env.env.waiter import WaiterEnv
from waiter_env.errors import WaiterError
from waiter_env.scenario import Scenario
from waiter_env.trajectory import Trajectory

from .config import BenchConfig, lowest_mu
from .naive import naive_duration, smooth_cruise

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
        from ..ocp.nlp import TranscriptionCache
        self.transcriptions = TranscriptionCache()  # one compiled OCP serves every draw

    @property
    def rl_path(self):
        from ..rl import SHIPPED_POLICY
        return self.config.policy or SHIPPED_POLICY

    @property
    def _rl_model(self):
        if "rl" not in self._models:
            from ..rl import load_model
            self._models["rl"] = load_model(self.rl_path)
        return self._models["rl"]

    def residual_path(self, family: str):
        """rl-residual's policy for a family: ``--residual-policy``, or the shipped one trained for
        it (on the uncertain family, where nothing is told, the one trained there)."""
        from ..rl import SHIPPED_RESIDUAL_POLICY, SHIPPED_UNCERTAIN_RESIDUAL_POLICY
        if self.config.residual_policy:
            return self.config.residual_policy
        return SHIPPED_UNCERTAIN_RESIDUAL_POLICY if family == "uncertain" else SHIPPED_RESIDUAL_POLICY

    def _residual_model(self, path):
        key = ("rl-residual", str(path))
        if key not in self._models:
            from ..rl import load_model
            self._models[key] = load_model(path)
        return self._models[key]

    @property
    def naive_T(self) -> float:
        """The naive motion's duration (``naive_duration`` on the nominal scenario, found once)."""
        return self._naive_duration()[0]

    @property
    def naive_check(self) -> dict:
        return self._naive_duration()[1]

    def _naive_duration(self) -> tuple:
        from ..toppra_baseline import LevelTrayPath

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

    def policy(self, method: str, known: Scenario, env: WaiterEnv, oracle: Scenario | None = None,
               family: str = "paper"):
        """(policy, reset options), or a WaiterError if the method has no motion for ``known``;
        ``oracle``: what the oracle is told (``oracle_scenario``; default ``known``); ``family``:
        the draw's, which picks rl-residual's policy (``residual_path``)."""
        from waiter_env.env.policies import PlannedTrajectoryPolicy

        from ..rl import RLPolicy

        if method in ("rl", "rl-reference"):
            from ..rl import load_meta, path_policy
            if method == "rl" and load_meta(self.rl_path).get("method") != "path":
                return RLPolicy(env, self._rl_model), None  # a policy on Waiter-v0's own jerk action
            policy = path_policy(env, known, self.rl_path, self._rl_model if method == "rl" else None)
            return policy, policy.reset_options()
        if method == "mpc":
            return self._mpc_policy(known, env.control_dt_s), None
        if method in ("rl-residual", "rl-residual-reference"):
            from ..rl import residual_policy
            from ..rl.residual import ReferenceAction
            traj = self._cached("toppra", known, self._toppra)
            if isinstance(traj, Exception):
                return traj, None
            path = self.residual_path(family)
            model = self._residual_model(path) if method == "rl-residual" else ReferenceAction()
            policy = residual_policy(env, known, path, model, traj)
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
        from ..mpc import MpcPolicy
        key = ("mpc", json.dumps(known.to_dict(), sort_keys=True, default=str), control_dt_s)
        if key not in self._models:
            self._models[key] = MpcPolicy(known, control_dt_s, transcriptions=self.transcriptions)
        return self._models[key]

    def _plan(self, known: Scenario) -> Trajectory:
        from ..ocp import plan
        return plan(known, known.robot_model(), self._plan_options(), transcriptions=self.transcriptions)

    def _plan_robust(self, known: Scenario) -> Trajectory:
        from ..ocp import plan
        return plan(known, known.robot_model(), self._plan_options(), transcriptions=self.transcriptions,
                    robust=True)

    def compile_planner(self, known: Scenario) -> None:
        """The planner's OCP for ``known`` built and compiled, not solved (``ocp.compile_ocp``)."""
        from ..ocp import compile_ocp
        compile_ocp(known, known.robot_model(), self._plan_options(), self.transcriptions)

    @staticmethod
    def _plan_options():
        from ..ocp import OcpOptions
        return OcpOptions(progress=False, level_check=False)

    @staticmethod
    def _toppra(known: Scenario) -> Trajectory:
        from ..toppra_baseline import level_tray_trajectory, plan_level_tray
        model = known.robot_model()
        base = plan_level_tray(known, model)
        return level_tray_trajectory(known, model, base.path, base.t_e, base.sample,
                                     {"method": "toppra", "t_e": base.t_e})

    def _naive(self, known: Scenario) -> Trajectory:
        from ..toppra_baseline import LevelTrayPath, level_tray_trajectory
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
    from ..toppra_baseline import LevelTrayPath

    held = _WORKER.get("methods")
    if held is not None and held.nominal.sha256() == nominal.sha256() and held.config.mu_spread == config.mu_spread:
        return held.naive_T, held.naive_check
    model = nominal.robot_model()
    return naive_duration(nominal, model, LevelTrayPath(model, nominal.wrist_path()), config)


