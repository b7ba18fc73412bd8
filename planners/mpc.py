"""Online re-planning: the time-optimal OCP as a closed-loop policy for WaiterEnv's jerk mode.

Every ``period_s`` of simulated time the policy re-plans the rest of the path (a shrinking
horizon of ``n_intervals`` shooting intervals, ``planners.ocp.WaiterOcp`` started at a given chain
state) and plays the plan with ``PlannedTrajectoryPolicy``'s dead-beat tracker. It plans as a live
controller would: the re-plan started at t begins at the state the current plan reaches at
t + period, so the new motion joins the old one with the same position, velocity and
acceleration, and the solve has one period to finish. Solve times are measured against the period
(``replan_stats``); the policy does not act on the wall clock, so an episode repeats exactly.

What it uses is what the env observes, never the truth: the chain state (the reference the
drives follow), time, and each cup's offset on the tray from its nominal point (a tray camera).
What it believes (``FrictionBelief``):
- the cups' points: the nominal ones plus the offsets the camera sees, from the first plan on;
- mu: the scenario's ``[uncertainty]`` range to begin with. The friction a cup has been asked
  for without moving (|f_t| / f_z of eq. 18 at its point, from the nominal model along the
  reference) has shown to hold: mu is at least that. The plan asks ``probe_step`` more each
  re-plan, so the first cup to slip does so by a little, and the friction it was asked for then
  bounds mu from above. The plan then asks for what held, and steps down to the scenario's
  margin below it (a small step at a time, so that each re-plan fits its iteration budget).
It falls back safely: a re-plan that fails, or that its iteration budget cuts short before it
meets its bounds, is not played; the motion in force goes on (and an unfinished re-plan's
iterate is where the next one starts).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from waiter_env.env.policies import chain_state, deadbeat_gain
from waiter_env.env.waiter import obs_layout
from waiter_env.errors import WaiterError
from waiter_env.scenario import Scenario
from waiter_env.trajectory import joint_trajectory, propagate, sample_chain

from .ocp import OcpOptions, WaiterOcp, planning_model
from .ocp.nlp import TranscriptionCache
from .toppra_baseline import BaselineError, plan_level_tray


class MpcError(WaiterError, ValueError):
    """An MPC setting is out of range."""


@dataclass(frozen=True)
class MpcConfig:
    """Settings of ``MpcPolicy`` (module docstring).

    Attributes:
        period_s: simulated time between re-plans, s; a multiple of the env's control step.
        n_intervals: shooting intervals of each re-plan over the rest of the motion.
        probe_step: friction demand |f_t| / f_z added per re-plan until a cup slips.
        slip_threshold_m: a cup that moved this far on the tray within two periods slips, m (a
            sticking cup creeps some 0.03 mm/s in the plant, 2.4 um in two periods; a slipping
            one accelerates).
        max_iter: IPOPT iterations per re-plan, a fixed budget that keeps a re-plan within its
            period (some 8 ms each at n = 30 here, plus 12 ms) and the result independent of the
            host's speed. A re-plan cut short by it is taken when its rows break their bounds by
            at most ``accept_violation`` (real-time iterations); otherwise the motion in force
            goes on and the next re-plan carries on from the unfinished one's iterate.
        accept_violation: the largest row violation of a truncated re-plan that is still used (the
            rows are ratios to their limits, the cones in units of g).
        min_remaining_s: no re-plan once less than this is left of the motion, s.
        funnel_nodes: nodes over which a start beyond a limit must come back within it.
        cone_tightening: the cones at the nodes are this fraction of the plan's, for the dense
            grid between them (at 30 intervals a cone overshoots by a few per cent between nodes).
        credit_delay_s: a demand counts as having held only this long after it was asked for,
            when no cup has slipped meanwhile (a slip shows some tens of ms late).
        back_off_step: after a slip, the demand drops by this much per re-plan from what held
            to the margin below it (``FrictionBelief.demand``).
    """

    period_s: float = 0.05
    n_intervals: int = 30
    probe_step: float = 0.0075
    slip_threshold_m: float = 1.5e-5
    max_iter: int = 3
    accept_violation: float = 1e-3
    tol: float = 1e-4
    min_remaining_s: float = 0.15
    funnel_nodes: int = 1
    cone_tightening: float = 0.99
    credit_delay_s: float = 0.05
    back_off_step: float = 0.01

    def __post_init__(self):
        checks = (("period_s", self.period_s > 0), ("n_intervals", 2 <= self.n_intervals <= 1000),
                  ("probe_step", self.probe_step >= 0), ("slip_threshold_m", self.slip_threshold_m > 0),
                  ("max_iter", self.max_iter >= 1), ("min_remaining_s", self.min_remaining_s >= 0),
                  ("funnel_nodes", self.funnel_nodes >= 0), ("back_off_step", self.back_off_step > 0),
                  ("accept_violation", self.accept_violation >= 0),
                  ("cone_tightening", 0 < self.cone_tightening <= 1), ("credit_delay_s", self.credit_delay_s >= 0))
        for name, ok in checks:
            if not ok:
                raise MpcError(f"MpcConfig.{name} is out of range: {getattr(self, name)!r}")


@dataclass
class FrictionBelief:
    """What the policy believes of mu (module docstring).

    Attributes:
        low, high: the range mu lies in; ``high`` drops to the demand a cup slipped at.
        asked: the largest demand asked for so far with no cup slipping (the probe's base).
        held: the largest demand that no cup slipped at within ``credit_delay_s`` after it (a
            slip shows some tens of ms late): mu is at least this.
        slipped_cup: the first cup that slipped, or None.
        backed_off: the demand of the latest plan since the slip (None before one).
    """

    low: float
    high: float
    asked: float = 0.0
    held: float = 0.0
    slipped_cup: int | None = None
    backed_off: float | None = None

    def demand(self, margin: float, probe_step: float, back_off_step: float) -> float:
        """|f_t| / f_z the next plan may ask for. Before a slip: a probe step above what was asked,
        between the range's low end and its high end (with margin). Once a cup slipped, what the cups
        showed outranks the range: the first plan after asks for what held, and each next one
        ``back_off_step`` less, down to the margin below it (a small step re-plans in a few iterations)."""
        if self.slipped_cup is None:
            return float(np.clip(max(self.asked, margin * self.low) + probe_step, margin * self.low,
                                 margin * self.high))
        bound = min(self.high, self.held) if self.held > 0 else self.high
        self.backed_off = bound if self.backed_off is None else max(margin * bound, self.backed_off - back_off_step)
        return self.backed_off


@dataclass
class Motion:
    """A plan from ``t0_s`` on: node times relative to t0, chain states and jerks, and the largest
    violation of its rows' bounds."""

    t0_s: float
    t_nodes: np.ndarray
    x_nodes: np.ndarray
    u: np.ndarray
    violation: float = 0.0

    @property
    def end_s(self) -> float:
        return self.t0_s + float(self.t_nodes[-1])

    def state(self, t_s) -> np.ndarray:
        """Chain states (..., 12) at the absolute times t_s (the final state after the end)."""
        t = np.clip(np.atleast_1d(np.asarray(t_s, float)) - self.t0_s, 0.0, self.t_nodes[-1])
        return sample_chain(self.t_nodes, self.x_nodes, self.u, t)

    def jerk(self, t_s) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t_s, float)) - self.t0_s
        k = np.clip(np.searchsorted(self.t_nodes, t, side="right") - 1, 0, len(self.u) - 1)
        return np.where((t < self.t_nodes[-1])[:, None], self.u[k], 0.0)


@dataclass
class ReplanLog:
    solve_s: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    failed: int = 0
    unfinished: int = 0
    played_violations: list = field(default_factory=list)  # of each re-planned motion put in force
    initial_s: float = float("nan")


class MpcPolicy:
    """The online re-planner (module docstring): ``act(obs) -> action`` for WaiterEnv's jerk mode.

    One policy serves episode after episode: an observation whose time is 0 starts a new one.

    Args:
        scenario: what the cell knows (nominal values and ``[uncertainty]``), never the truth.
        control_dt_s: the env's control step, s.
        config: ``MpcConfig``.
        model: the planner's robot model (default: the scenario's nominal one).
        transcriptions: a cache that keeps the compiled OCP between policies.
    """

    def __init__(self, scenario: Scenario, control_dt_s: float = 0.01, config: MpcConfig | None = None,
                 model=None, transcriptions: TranscriptionCache | None = None):
        self.config = config = config or MpcConfig()
        self.scenario = scenario
        self.control_dt_s = float(control_dt_s)
        steps = config.period_s / self.control_dt_s
        if abs(steps - round(steps)) > 1e-9 or round(steps) < 1:
            raise MpcError(f"MpcConfig.period_s = {config.period_s} s must be a multiple of the control step "
                           f"{self.control_dt_s} s")
        self.margin = scenario.limits.margin
        self.jerk_max = scenario.limits.chain_jerk_max
        self._gain = deadbeat_gain(self.control_dt_s, 3)
        options = OcpOptions(n_intervals=config.n_intervals, progress=False, level_check=False, refinements=0,
                             warm_max_iter=config.max_iter, max_wall_s=None, tol=config.tol)
        self.model = planning_model(scenario, model, options)
        self.ocp = WaiterOcp(scenario, self.model, options, transcriptions)
        self.ocp.funnel_nodes = config.funnel_nodes
        self.ocp.tighten["non_slip"] = np.full(self.ocp.n_cups, config.cone_tightening)
        self._path = scenario.wrist_path()
        sizes = dict(obs_layout(scenario.cups.count))
        start = sum(size for name, size in obs_layout(scenario.cups.count)[:list(sizes).index("cups")])
        self._cups = slice(start, start + sizes["cups"])  # each cup's (x, y) offset on the tray
        self._guess = None  # the first plan's initial guess (TOPP-RA's level tray), found once
        self._t_last = None

    # --- episode --------------------------------------------------------------------------
    def _start_episode(self, obs: np.ndarray) -> None:
        low, high = self.scenario.uncertainty.mu_range(self.scenario.cups.mu)
        self.belief = FrictionBelief(low, high)
        self.log = ReplanLog()
        self.offsets0 = self._offsets(obs)
        self._recent = []  # (t, per-cup demand, cup offsets) over the last two periods
        self._set_cup_points(self.offsets0)
        self.ocp.last = None
        self._draft = None  # (Motion, solve) of a re-plan its budget cut short, carried on by the next
        start = time.perf_counter()
        # the motions in force one after another, each from its t0_s on (a re-plan's from one period later)
        self.segments = [self._first_plan(chain_state(obs))]
        self.log.initial_s = time.perf_counter() - start
        self.next_replan_s = self.config.period_s

    def _offsets(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs[self._cups], float).reshape(-1, 2)

    def _set_cup_points(self, offsets: np.ndarray) -> None:
        points = np.array(self.scenario.cups.positions_m, float)
        points[:, :2] += offsets
        self.ocp.load_parameters[:points.size] = points.ravel()
        self._seen = self.model.with_cup_points(points)

    def _first_plan(self, x0: np.ndarray) -> Motion:
        """The motion from the observed rest state x0, at the first demand: a cold solve from
        TOPP-RA's level tray."""
        mu = self.belief.demand(self.margin, self.config.probe_step, self.config.back_off_step) / self.margin
        self.ocp.start_state = x0
        if self._guess is None:
            try:
                baseline = plan_level_tray(self.scenario.replace(cups__mu=self.belief.low), self.model)
            except BaselineError:
                baseline = None
            self._guess = self.ocp.initial_guess(baseline)
        report = self.ocp.solve(mu, self._guess)
        if not report.success:
            raise MpcError(f"the MPC's first plan failed: IPOPT status {report.status} (mu {mu:.3f})")
        return self._motion_from_solution(0.0)

    def _motion_from_solution(self, t0_s: float) -> Motion:
        t_nodes, x_nodes, u = self.ocp.unpack(self.ocp.last["w"])
        return Motion(t0_s, t_nodes, x_nodes, u, self.ocp.last["violation"])

    # --- the loop -------------------------------------------------------------------------
    def act(self, obs: np.ndarray) -> np.ndarray:
        """Normalized jerk (4,) for the observation of WaiterEnv in jerk mode."""
        obs = np.asarray(obs, float)
        t = float(obs[-1])
        if self._t_last is None or t <= 1e-9 or t < self._t_last:
            self._start_episode(obs)
        self._t_last = t
        slipped = self._watch_cups(obs, t)
        while len(self.segments) > 1 and self.segments[1].t0_s <= t + 1e-9:
            self.segments.pop(0)
        if t >= self.next_replan_s - 1e-9 or slipped:  # a first slip re-plans at once
            self.next_replan_s = t + self.config.period_s
            self._replan(t + self.config.period_s)
        return self._track(obs, t)

    def _target(self, t_s: float) -> np.ndarray:
        """The chain state (12,) the motions in force put at t_s."""
        motion = [m for m in self.segments if m.t0_s <= t_s + 1e-9][-1]
        return motion.state(t_s)[0]

    def _track(self, obs: np.ndarray, t: float) -> np.ndarray:
        """``PlannedTrajectoryPolicy``'s dead-beat step onto the motion three steps ahead."""
        h = 3 * self.control_dt_s
        e = (self._target(t + h) - propagate(chain_state(obs), np.zeros(4), h)).reshape(3, 4)
        return np.clip(self._gain @ e / self.jerk_max, -1.0, 1.0).astype(np.float32)

    def _watch_cups(self, obs: np.ndarray, t: float) -> bool:
        """Update the belief from the camera and the demand along the reference (module docstring);
        True when a cup has just slipped for the first time."""
        q, qd, qdd = joint_trajectory(self.model, self._path, chain_state(obs)[None])
        f = self._seen.cup_specific_forces(q[0], qd[0], qdd[0])
        demand = np.where(f[:, 2] > 0, np.hypot(f[:, 0], f[:, 1]) / np.maximum(f[:, 2], 1e-9), np.inf)
        offsets = self._offsets(obs)
        window = max(2 * self.config.period_s, self.config.credit_delay_s)
        self._recent = [r for r in self._recent if r[0] > t - window - 1e-9] + [(t, demand, offsets)]
        moved = np.linalg.norm(offsets - [r for r in self._recent if r[0] > t - 2 * self.config.period_s - 1e-9][0][2],
                               axis=1)
        slipping = moved > self.config.slip_threshold_m
        b = self.belief
        first = b.slipped_cup is None and bool(np.any(slipping))
        if first:
            cup = int(np.argmax(moved))
            b.slipped_cup = cup
            b.high = min(b.high, float(max(r[1][cup] for r in self._recent)))
            self._set_cup_points(offsets)  # it stands elsewhere now
        credited = [r[1] for r in self._recent if r[0] <= t - self.config.credit_delay_s + 1e-9]
        if b.slipped_cup is None and np.all(np.isfinite(demand)):
            b.asked = max(b.asked, float(demand.max()))
            if credited:
                b.held = max(b.held, float(credited[-1].max()))  # asked for credit_delay_s ago, and no cup slid
        return first

    def _replan(self, t_switch: float) -> None:
        """Re-plan from the state the latest motion (the one in force at t_switch) reaches there;
        keep that motion if the re-plan fails. A re-plan that its iteration budget cut short
        before it was good enough is carried on by the next one (from its iterate)."""
        if self.segments[-1].end_s - t_switch < self.config.min_remaining_s:
            return
        x0 = self.segments[-1].state(t_switch)[0]
        mu = self.belief.demand(self.margin, self.config.probe_step, self.config.back_off_step) / self.margin
        self.ocp.start_state = x0
        source = self._draft or (self.segments[-1], self.ocp.last)
        w0, lam = self._shifted_guess(t_switch, *source)
        kept, self._draft = self.ocp.last, None
        start = time.perf_counter()
        try:
            report = self.ocp.solve(mu, w0, lam, desc="MPC")
        except WaiterError:
            report = None
        self.log.solve_s.append(time.perf_counter() - start)
        self.log.iterations.append(report.iterations if report is not None else 0)
        truncated = report is not None and report.status == "Maximum_Iterations_Exceeded"
        if report is not None and (report.success or (
                truncated and self.ocp.last["violation"] <= self.config.accept_violation)):
            self.segments.append(self._motion_from_solution(t_switch))
            self.log.played_violations.append(self.segments[-1].violation)
            return
        if truncated:
            self.log.unfinished += 1
            self._draft = (self._motion_from_solution(t_switch), self.ocp.last)
        else:
            self.log.failed += 1
        self.ocp.last = kept

    def _shifted_guess(self, t_switch: float, m: Motion, last: dict | None):
        """The warm start: motion m from t_switch to its end on the new node grid, and the
        multipliers of the solve ``last`` it came from moved to the same times (each node's and
        interval's, scaled by the intervals' length: a node stands for its share of the motion)."""
        n, nlp = self.ocp.n, self.ocp.nlp
        T = max(m.end_s - t_switch, self.config.min_remaining_s)
        tau = np.linspace(0.0, T, n + 1)
        X = m.state(t_switch + tau)
        U = m.jerk(t_switch + 0.5 * (tau[:-1] + tau[1:]))
        w0 = nlp.pack(T, X.T, U.T)
        if last is None:
            return w0, None
        dt_old = m.t_nodes[-1] / n
        at_nodes = (t_switch + tau - m.t0_s) / dt_old  # the old nodes' index at the new nodes' times
        at_intervals = (t_switch + 0.5 * (tau[:-1] + tau[1:]) - m.t0_s) / dt_old - 0.5
        scale = (T / n) / dt_old
        lam_x, lam_g = last["lam_x"], last["lam_g"]
        nx, nu, nd, rows = nlp.nx, nlp.nu, nlp.n_defects, nlp.n_rows
        x_part = _resample(lam_x[1:1 + nx * (n + 1)].reshape(n + 1, nx), at_nodes)
        u_part = _resample(lam_x[1 + nx * (n + 1):].reshape(n, nu), at_intervals)
        defects = _resample(lam_g[:nd].reshape(n, nx), at_intervals) * scale
        nodes = _resample(lam_g[nd:nd + rows * (n + 1)].reshape(n + 1, rows), at_nodes) * scale
        lam_x = np.concatenate([[0.0], x_part.ravel(), u_part.ravel()])
        lam_g = np.concatenate([defects.ravel(), nodes.ravel(), lam_g[nd + rows * (n + 1):]])
        return w0, (lam_x, lam_g)

    # --- records --------------------------------------------------------------------------
    def replan_stats(self) -> dict:
        """Re-plan timing and outcome of the episode so far, against the period."""
        solve = np.asarray(self.log.solve_s, float)
        period = self.config.period_s
        pct = (lambda q: float(np.percentile(solve, q))) if solve.size else (lambda q: float("nan"))
        return {"period_s": period, "n_intervals": self.config.n_intervals, "replans": int(solve.size),
                "solve_p50_s": pct(50), "solve_p99_s": pct(99), "solve_max_s": float(solve.max(initial=0.0)),
                "late": int(np.sum(solve > period)), "failed": self.log.failed,
                "unfinished": self.log.unfinished,
                "iterations_mean": float(np.mean(self.log.iterations)) if self.log.iterations else float("nan"),
                "initial_plan_s": self.log.initial_s,
                "belief": {"mu_low": self.belief.low, "mu_high": self.belief.high, "asked": self.belief.asked,
                           "held": self.belief.held,
                           "slipped_cup": self.belief.slipped_cup}}


def _resample(rows: np.ndarray, at: np.ndarray) -> np.ndarray:
    """Rows (k, m) linearly interpolated at the fractional row indices ``at`` (clipped to the ends)."""
    at = np.clip(at, 0.0, len(rows) - 1)
    i = np.minimum(np.floor(at).astype(int), max(len(rows) - 2, 0))
    f = (at - i)[:, None]
    return rows[i] * (1 - f) + rows[np.minimum(i + 1, len(rows) - 1)] * f
