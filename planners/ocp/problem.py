"""The time-optimal waiter OCP (paper Sect. 3.3, eqs. 20-33) by direct multiple shooting.

Decision variables: the final time t_e, the chain states x_k = (p, p_dot, p_ddot) at n + 1 nodes
with p = (s, q4, q5, q6) (eq. 21), and the jerks u_k held over each interval (eq. 20). The
integrator chain (eq. 22) is linear, so each interval is integrated exactly. q1..q3 and their
rates follow from the analytic IK of r_W(s) (eq. 13). At every node: joint velocity and motor
torque limits (eqs. 24-25), non-slip of every cup (eqs. 17-19, 26) and the acceleration limits;
the jerk limits bound u (eq. 30). Rest at both ends, the tray level at both ends (eqs. 28-33):
the start pose is fixed (the path start with a level tray, yaw in the arm's plane); at the end
s = 1 and the tray normal is vertical, its yaw left free.

The node constraints are one CasADi SX function mapped over the nodes, so IPOPT's derivatives
are generated once per node type, not per node. Each cup's cone coefficient, the cup points in E
and the last body's parameters (the tray with its payload) are parameters of that function, not
constants, so the draws of a randomized family share one compiled OCP (docs/design.md, "The
compiled OCP"). Between nodes the constraints are checked on the
dense 400 us grid afterwards; a family that overshoots there is tightened at the nodes by its
overshoot and the problem re-solved warm (``OcpOptions.refinements``).

``plan`` is the entry point; ``WaiterOcp`` keeps the solver for warm re-solves (e.g. another mu).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
from tqdm import tqdm

from waiter_env.robot.model import N_LINK_PARAMS, RobotModel
from waiter_env.robot.symbolic import Load, SymbolicPath, SymbolicRobot, joint_motion, level_joint_motion
from waiter_env.scenario import Scenario
from waiter_env.trajectory import Trajectory, dense_grid, joint_trajectory, sample_chain

from ..errors import PlanningError, PlanningTimeout
from ..toppra_baseline import LevelTrayPath, LevelTrayPlan
from .check import node_times
from .interrupt import interruptible
from .nlp import U_DIM, X_DIM, NodeModel, TranscriptionCache
from .robust import nominal_cones

G_CONE_SCALE = 9.81  # m/s^2, scales the friction-cone rows to O(1)


@dataclass(frozen=True)
class OcpOptions:
    """Settings of the OCP and IPOPT; None takes the scenario's value."""

    n_intervals: int | None = None  # shooting intervals (scenario.ocp.n_intervals, 250)
    k_jerk: float | None = None  # weight of u^T u in eq. (23) (scenario.ocp.k_jerk, 1e-5)
    tilt: bool = True  # False: the tray is held level (and its yaw as at the start) all along
    coulomb_smoothing_rad_s: float = 0.02  # sign(qd) ~ tanh(qd / this) inside the OCP only
    cone_smoothing_m_s2: float = 0.01  # |f_t| ~ sqrt(f_x^2 + f_y^2 + this^2)
    level_check: bool = True  # plan() also solves the level-tray OCP (the check against TOPP-RA)
    compile: bool = True  # per-node functions as compiled C (needs cc; else CasADi's VM)
    barrier_tol_factor: float = 100.0  # IPOPT: leave each barrier subproblem earlier (fewer iterations)
    max_iter: int = 500
    warm_max_iter: int | None = None  # a warm re-solve's own cap (None: max_iter), e.g. an online re-plan's budget
    mu_init: float = 1e-2  # IPOPT's initial barrier parameter for a cold solve
    tol: float = 1e-6
    refinements: int = 4  # warm re-solves that tighten families which overshoot between nodes
    dense_tolerance: float = 1e-3  # allowed dense-grid overshoot of a ratio above 1
    progress: bool = True
    cup_payload: bool = True  # the cups load the tray in the torque constraint and tau_ff
    tip: bool = True  # keep every cup from tipping too: |f_t| <= (r / h_com) f_z beside eq. (18)
    t_e_bounds_s: tuple[float, float] = (0.05, 60.0)
    max_wall_s: float | None = 120.0  # plan() stops (PlanningTimeout) after this long; None: no limit
    # IPOPT's inertia correction beyond this is a gradient step that makes no progress, and MUMPS then
    # delays pivots until its fill-in (and one factorization) grows a hundredfold: 30-78 s an iteration
    max_hessian_perturbation: float = 1e8


@dataclass
class SolveReport:
    status: str
    success: bool
    iterations: int
    wall_s: float
    t_e: float


class _Progress(ca.Callback):
    """IPOPT iteration callback that advances a tqdm bar. The bar has no total: IPOPT's
    iteration count is not known beforehand (``max_iter`` is only a cap), so it counts."""

    def __init__(self, n_w: int, n_g: int, n_p: int):
        ca.Callback.__init__(self)
        self.sizes = (n_w, n_g, n_p)
        self.bar = None
        self.iterations = 0
        self.construct("ipopt_progress", {})

    def get_n_in(self):
        return ca.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return ca.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        name = ca.nlpsol_out(i)
        n_w, n_g, n_p = self.sizes
        size = {"f": 1, "x": n_w, "lam_x": n_w, "g": n_g, "lam_g": n_g, "p": n_p, "lam_p": n_p}[name]
        return ca.Sparsity.dense(size, 1)

    def eval(self, arg):
        self.iterations += 1
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix(t_e=f"{float(arg[0][0]):.4f}", refresh=False)
        return [0]


class WaiterOcp:
    """The waiter OCP, built once; ``solve`` runs IPOPT, ``resolve`` warm-starts from the last solution.

    Args:
        scenario: path, cups, limits and OCP settings.
        model: the robot model (nominal or identified); ``scenario.robot_model()`` if None.
        options: ``OcpOptions``.
        transcriptions: where to find (and keep) the transcription with its compiled C; the cup
            points, the payload and mu are parameters, so one serves every draw of a randomized
            family. None: built for this OCP alone.
        cones: where the friction cones sit (``planners.ocp.robust.ConeSet``; default one per cup at
            its nominal point). The model's cup frames must be these points (``with_cup_points``),
            for the dense check.
        ff_model: the model of the plan's ``tau_ff`` (default ``model``): the robust plan plans its
            torques with the heaviest cups and feeds forward the nominal ones.
    """

    def __init__(self, scenario: Scenario, model: RobotModel | None = None, options: OcpOptions | None = None,
                 transcriptions: TranscriptionCache | None = None, cones=None, ff_model: RobotModel | None = None):

        t0 = time.perf_counter()
        with interruptible():  # CasADi's vertcat & co. swallow a KeyboardInterrupt (a bare except)
            self._build(scenario, model, options, transcriptions, cones, ff_model)
        self.build_s = time.perf_counter() - t0

    def _build(self, scenario, model, options, transcriptions, cones, ff_model) -> None:
        self.scenario = scenario
        self.model = model or scenario.robot_model()
        self.options = options or OcpOptions()
        self.n = self.options.n_intervals or scenario.ocp.n_intervals
        self.k_jerk = scenario.ocp.k_jerk if self.options.k_jerk is None else self.options.k_jerk
        self.path = scenario.wrist_path()
        try:
            self.robot = SymbolicRobot(self.model)
        except ValueError as exc:
            raise PlanningError(f"the robot model's dynamics cannot be used: {exc}") from None
        self.spath = SymbolicPath(self.path)
        q123_0 = self.model.ik_wrist(self.path.position(0.0))
        self.wrist_start = self.model.level_tray_wrist(q123_0)
        self.cones = nominal_cones(scenario) if cones is None else cones
        self.n_cups = len(self.cones)  # non-slip rows: one per cone
        self.ff_model = ff_model or self.model
        self.margin = scenario.limits.margin
        # the level-tray OCP moves s only: its decision states are (s, s_dot, s_ddot)
        x_free = np.arange(X_DIM) if self.options.tilt else np.array([0, 4, 8])
        u_free = np.arange(U_DIM) if self.options.tilt else np.array([0])
        load = self.robot.load()  # the cups and the payload enter as parameters: one compiled OCP for all
        self.load_parameters = np.concatenate([np.asarray(self.cones.points_m, float).ravel(), load.last_body])
        self.n_params = self.n_cups + len(self.load_parameters)
        cache = transcriptions if transcriptions is not None else TranscriptionCache(size=1)
        self.nlp = cache.get(self._node_model(), self.n, self.k_jerk, x_free, u_free, self.n_params,
                             compile_nodes=self.options.compile)
        self._solvers = {}
        self.deadline = None  # time.perf_counter() by which every solve must end (plan() sets it)
        self.start_state = None  # (12,) the chain state at node 0 (None: at rest, tray level, s = 0)
        self.funnel_nodes = 0  # with a start_state: its rows' excess over their limits fades out over these nodes
        self.tighten = self._no_tightening()
        self.last = None

    # --- symbolic pieces --------------------------------------------------------------------
    def _node_motion(self, x):
        if self.options.tilt:
            return joint_motion(self.model, self.spath, x)
        return level_joint_motion(self.model, self.robot, self.spath, x[0], x[4], x[8], self.wrist_start)

    def _node_model(self) -> NodeModel:
        """Node constraints (eqs. 24-26 and the acceleration limits) as one SX function of x (12,)."""
        x = ca.SX.sym("x", X_DIM)
        mu = ca.SX.sym("mu", self.n_cups)  # the planning friction coefficient of each cup
        load = Load(ca.SX.sym("cup_points", 3, self.n_cups), ca.SX.sym("last_body", N_LINK_PARAMS))
        q, qd, qdd = self._node_motion(x)
        tau, cups, R_IE = self.robot.dynamics_and_cups(q, qd, qdd, self.options.coulomb_smoothing_rad_s, load)
        eps = self.options.cone_smoothing_m_s2
        cone = [(ca.sqrt(cups[0, i] ** 2 + cups[1, i] ** 2 + eps**2) - mu[i] * cups[2, i]) / G_CONE_SCALE
                for i in range(self.n_cups)]  # eq. (18) with f_z > eps / mu implied
        lim = self.scenario.limits
        # rows: qd (6) / limit, wrist qdd (3) / limit, tau (6) / limit, cones (n_cups)
        g = ca.vertcat(qd / ca.DM(self.margin * lim.qd_max_rad_s),
                       qdd[3:] / (self.margin * lim.wrist_qdd_max_rad_s2),
                       tau / ca.DM(self.margin * lim.tau_max_nm), *cone)
        self.node_rows = {"joint_velocity": slice(0, 6), "wrist_acceleration": slice(6, 9),
                          "torque": slice(9, 15), "non_slip": slice(15, 15 + self.n_cups)}
        self.motion_function = ca.Function("motion", [x], [q, qd, qdd], {"cse": True})
        p = ca.vertcat(mu, ca.vec(load.cup_points_m), load.last_body)
        self.node_constraints = ca.Function("node", [x, p], [g], {"cse": True})
        return NodeModel(self.node_constraints,
                         ca.Function("tray_normal_xy", [x], [R_IE[0:2, 2]], {"cse": True}))

    def parameter_sensitivity(self) -> np.ndarray:
        """dL/dp (n_params,) at the last solution: how the optimal cost (t_e plus the small jerk
        term) moves with the NLP's parameters, to first order (the multipliers of the node rows
        times their derivative in p; nothing else depends on p)."""
        nd, rows, n = self.nlp.n_defects, self.nlp.n_rows, self.n
        _, X, _ = self.nlp.unpack(self.last["w"])
        lam = self.last["lam_g"][nd:nd + rows * (n + 1)].reshape(n + 1, rows).T
        jac = self.node_constraints.factory("dg_dp", ["i0", "i1"], ["jac:o0:i1"]).map(n + 1)
        lbw, ubw, lbg, ubg, p = self.bounds(self.last["mu"])
        J = np.array(jac(X.T, np.repeat(p[:, None], n + 1, axis=1))).reshape(rows, n + 1, len(p))
        return np.einsum("rk,rkp->p", lam, J)

    def _solver(self, warm: bool, wall_s: float | None = None):
        key = "warm" if warm else "cold"
        if self._solvers.get(key, (None, None, wall_s))[2] != wall_s:
            del self._solvers[key]  # IPOPT takes its wall-time limit when the solver is built (~10 ms)
        if key not in self._solvers:
            progress = _Progress(self.nlp.n_w, self.nlp.n_g, self.n_params)
            cap = self.options.warm_max_iter if warm and self.options.warm_max_iter else self.options.max_iter
            ipopt = {"print_level": 0, "max_iter": cap, "tol": self.options.tol,
                     "mu_init": self.options.mu_init, "barrier_tol_factor": self.options.barrier_tol_factor,
                     "max_hessian_perturbation": self.options.max_hessian_perturbation,
                     "mumps_pivot_order": 0, "sb": "yes"}  # AMD ordering: the fastest here
            if wall_s is not None:
                ipopt["max_wall_time"] = wall_s
            if warm:
                ipopt.update({"warm_start_init_point": "yes", "mu_init": 1e-5,
                              "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6,
                              "warm_start_slack_bound_push": 1e-6})
            opts = {"ipopt": ipopt, "print_time": False, "calc_lam_p": False, "show_eval_warnings": False,
                    **self.nlp.derivatives}
            if self.options.progress:  # a call into Python per iteration, ~0.2 ms: only for the bar
                opts["iteration_callback"] = progress
            self._solvers[key] = (ca.nlpsol(f"waiter_{key}", "ipopt", self.nlp.nlp, opts), progress, wall_s)
        return self._solvers[key][:2]

    def _wall_budget_s(self) -> float | None:
        """Seconds the next solve may take: to ``deadline``, else ``max_wall_s``; raises when none is left."""
        if self.deadline is None:
            return self.options.max_wall_s
        left = self.deadline - time.perf_counter()
        if left <= 0:
            raise PlanningTimeout(f"planning stopped: its wall-time limit max_wall_s = {self.options.max_wall_s:g} s "
                                  f"is used up before the {self._mode} OCP's next solve")
        return left

    # --- bounds -----------------------------------------------------------------------------
    def _no_tightening(self) -> dict:
        return {"joint_velocity": np.ones(6), "wrist_acceleration": np.ones(3), "torque": np.ones(6),
                "non_slip": np.ones(self.n_cups)}

    def bounds(self, mu: float):
        """lbw, ubw, lbg, ubg and the parameter vector for friction coefficient mu."""
        n, lim, m = self.n, self.scenario.limits, self.margin
        inf = np.inf
        lbx = np.full((X_DIM, n + 1), -inf)
        ubx = np.full((X_DIM, n + 1), inf)
        lbx[0], ubx[0] = 0.0, 1.0
        lbx[4] = 0.0  # the path is followed forward
        lbx[8], ubx[8] = -m * lim.s_dd_max_1_s2, m * lim.s_dd_max_1_s2
        if self.options.tilt:
            lbx[1:4] = self.model.q_min_rad[3:, None]
            ubx[1:4] = self.model.q_max_rad[3:, None]
        else:  # the wrist follows s; its chain states are unused and pinned to 0
            lbx[1:4] = ubx[1:4] = lbx[5:8] = ubx[5:8] = lbx[9:12] = ubx[9:12] = 0.0
        start = np.concatenate([[0.0], self.wrist_start if self.options.tilt else np.zeros(3), np.zeros(8)])
        lbx[:, 0] = ubx[:, 0] = start if self.start_state is None else self.start_state
        lbx[0, -1] = ubx[0, -1] = 1.0
        lbx[4:, -1] = ubx[4:, -1] = 0.0
        u_max = m * np.array([lim.s_ddd_max_1_s3] + [lim.wrist_jerk_max_rad_s3 * self.options.tilt] * 3)
        lbu = np.repeat(-u_max[:, None], n, axis=1)
        ubu = np.repeat(u_max[:, None], n, axis=1)
        lbw = self.nlp.pack(self.options.t_e_bounds_s[0], lbx, lbu)
        ubw = self.nlp.pack(self.options.t_e_bounds_s[1], ubx, ubu)
        t = self.tighten
        row_hi = np.concatenate([t["joint_velocity"], t["wrist_acceleration"], t["torque"], np.zeros(self.n_cups)])
        row_lo = np.concatenate([-t["joint_velocity"], -t["wrist_acceleration"], -t["torque"],
                                 np.full(self.n_cups, -inf)])
        lbg = np.concatenate([np.zeros(self.nlp.n_defects), np.tile(row_lo, n + 1), np.zeros(2)])
        ubg = np.concatenate([np.zeros(self.nlp.n_defects), np.tile(row_hi, n + 1), np.zeros(2)])
        if not self.options.tilt:
            lbg[-2:], ubg[-2:] = -inf, inf  # level by construction
        p = self.parameters(m * self.contact_coefficients(mu) * t["non_slip"])
        if self.start_state is not None:
            self._funnel(lbg, ubg, p)
        return lbw, ubw, lbg, ubg, p

    def _funnel(self, lbg: np.ndarray, ubg: np.ndarray, p: np.ndarray) -> None:
        """Widen the first ``funnel_nodes`` nodes' row bounds to the given start state's own values,
        fading linearly to the limits: a start that already breaks a limit (a re-plan right after
        a cup slipped, at a lower mu) must get back within it as fast as the jerk allows, not at
        node 0, where nothing can change (the online re-planner, ``planners.mpc``)."""
        rows, nd = self.nlp.n_rows, self.nlp.n_defects
        g0 = np.array(self.nlp.g_node(self.start_state[self.nlp.x_free] / self.nlp.x_scale, p)).ravel()
        for k in range(min(max(self.funnel_nodes, 1), self.n + 1)):
            w = 1.0 - k / max(self.funnel_nodes, 1)
            block = slice(nd + k * rows, nd + (k + 1) * rows)
            lbg[block] = np.minimum(lbg[block], w * g0 - 1e-9 * (k == 0))
            ubg[block] = np.maximum(ubg[block], w * g0 + 1e-9 * (k == 0))

    def parameters(self, cone: np.ndarray) -> np.ndarray:
        """The NLP's parameter vector: each cup's cone coefficient (n_cups,), then this OCP's load."""
        return np.concatenate([cone, self.load_parameters])

    def contact_coefficients(self, mu: float) -> np.ndarray:
        """(n_cups,) each cup's cone coefficient: min(mu, r / h_com), so that one cone of eq. (18)
        keeps the cup from sliding and from tipping (``CupSpec.tip_ratio``); mu alone with
        ``OcpOptions.tip=False``; each cone's own (``ConeSet.coefficients``)."""
        return self.cones.coefficients(mu, tip=self.options.tip)

    # --- initial guess ----------------------------------------------------------------------
    def initial_guess(self, baseline: LevelTrayPlan | None, stretch: float = 1.1) -> np.ndarray:
        """Decision vector from the TOPP-RA level-tray s(t), slowed by ``stretch`` to leave slack.

        Without a baseline (TOPP-RA failed), a slow smooth rest-to-rest s(t) over 10 s.
        """
        n = self.n
        if baseline is not None:
            T = baseline.t_e * stretch
            t = np.linspace(0.0, T, n + 1)
            s, sd, sdd = baseline.sample(t / stretch)
            sd, sdd = sd / stretch, sdd / stretch**2
            sdd = np.convolve(np.pad(sdd, 2, mode="edge"), np.ones(5) / 5, mode="valid")
            level_path = baseline.path
        else:
            T = 10.0
            tau = np.linspace(0.0, 1.0, n + 1)
            s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
            sd = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / T
            sdd = (60 * tau - 180 * tau**2 + 120 * tau**3) / T**2
            level_path = LevelTrayPath(self.model, self.path, self.robot)
        sdd[0] = sdd[-1] = 0.0
        X = np.zeros((X_DIM, n + 1))
        X[0], X[4], X[8] = s, sd, sdd
        if self.options.tilt:
            q, qd, qdd = level_path.joint_motion(s, sd, sdd)
            X[1:4], X[5:8], X[9:12] = q[:, 3:].T, qd[:, 3:].T, qdd[:, 3:].T
            X[1:4, 0] = self.wrist_start
        X[4:, 0] = X[4:, -1] = 0.0
        X[0, -1] = 1.0
        U = np.diff(X[8:12], axis=1) / (T / n)
        lim = self.margin * self.scenario.limits.chain_jerk_max
        U = np.clip(U, -lim[:, None], lim[:, None])
        return self.nlp.pack(T, X, U)

    def check_start(self, mu: float | None = None) -> None:
        """Raise PlanningError if the fixed start state (rest, tray level) already breaks a limit."""
        mu = self.scenario.cups.mu if mu is None else mu
        x = np.zeros(X_DIM)
        if self.options.tilt:
            x[1:4] = self.wrist_start
        xs = x[self.nlp.x_free] / self.nlp.x_scale
        g = np.array(self.nlp.g_node(xs, self.parameters(self.margin * self.contact_coefficients(mu)))).ravel()
        for family, rows in self.node_rows.items():
            values = g[rows]
            bad = np.flatnonzero(values > 0 if family == "non_slip" else np.abs(values) > 1.0)
            if bad.size:
                i = int(bad[0])
                joint = i + 4 if family == "wrist_acceleration" else i + 1
                what = f"{self.cones.label(i)} slides or tips" if family == "non_slip" else \
                    f"the {family.replace('_', ' ')} of joint {joint} is {abs(values[i]):.3f} x its 90 % limit"
                raise PlanningError(f"infeasible limits: at the start pose (at rest, tray level) {what}")

    def multipliers_from(self, other: "WaiterOcp") -> tuple[np.ndarray, np.ndarray]:
        """(lam_x, lam_g) for this OCP from ``other``'s last solution, whose cones are one per cup:
        each cup's cone multiplier spread evenly over this OCP's cones of that cup (the robust
        plan's warm start from the nominal optimum: about half the iterations of a cold start)."""
        n, nd, rows = self.n, self.nlp.n_defects, other.nlp.n_rows
        lam = other.last["lam_g"]
        nodes = lam[nd:nd + rows * (n + 1)].reshape(n + 1, rows)
        first = self.node_rows["non_slip"].start
        counts = np.bincount(self.cones.cups)
        spread = np.concatenate([nodes[:, :first], nodes[:, first + self.cones.cups] / counts[self.cones.cups]], axis=1)
        return other.last["lam_x"], np.concatenate([lam[:nd], spread.ravel(), lam[nd + rows * (n + 1):]])

    def unpack(self, w: np.ndarray):
        """t_nodes (n+1,), x_nodes (n+1, 12), u (n, 4) from a decision vector."""
        T, X, U = self.nlp.unpack(w)
        return node_times(T, self.n), X, U

    # --- solving ----------------------------------------------------------------------------
    def solve(self, mu: float | None = None, w0=None, lam=None, desc: str = "IPOPT") -> SolveReport:
        """Run IPOPT (cold unless lam = (lam_x, lam_g) is given); keeps the solution in ``last``."""
        mu = self.scenario.cups.mu if mu is None else mu
        warm = lam is not None
        with interruptible():  # building the solver calls CasADi, too
            solver, progress = self._solver(warm, self._wall_budget_s())
        lbw, ubw, lbg, ubg, p = self.bounds(mu)
        args = {"x0": np.clip(w0, lbw, ubw), "lbx": lbw, "ubx": ubw, "lbg": lbg, "ubg": ubg, "p": p}
        if warm:
            args["lam_x0"], args["lam_g0"] = lam
        t0 = time.perf_counter()
        progress.iterations = 0
        with tqdm(total=None, desc=desc, unit="it", disable=not self.options.progress,
                  leave=False, mininterval=0.25) as bar:
            progress.bar = bar
            try:
                with interruptible():
                    sol = solver(**args)
            except RuntimeError as exc:  # an evaluation error inside CasADi: one line, not its traceback
                lines = [ln for ln in str(exc).splitlines() if ln.strip()]
                raise PlanningError(f"IPOPT stopped with an error: {lines[-1] if lines else exc}") from None
            finally:
                progress.bar = None
        wall = time.perf_counter() - t0
        stats = solver.stats()
        status = stats.get("return_status", "unknown")
        if status == "Maximum_WallTime_Exceeded":
            iterations = stats.get("iter_count", progress.iterations)
            raise PlanningTimeout(f"planning stopped at its wall-time limit max_wall_s = {self.options.max_wall_s:g} "
                                  f"s: {iterations} IPOPT iterations on the {self._mode} OCP had not converged "
                                  f"(nearly infeasible limits slow IPOPT down)")
        w = np.array(sol["x"]).ravel()
        g = np.array(sol["g"]).ravel()
        violation = float(np.max(np.concatenate([lbg - g, g - ubg, [0.0]])))  # of the rows, scaled as they are
        self.last = {"w": w, "lam_x": np.array(sol["lam_x"]).ravel(), "lam_g": np.array(sol["lam_g"]).ravel(),
                     "mu": mu, "status": status, "success": bool(stats.get("success", False)),
                     "violation": violation}
        return SolveReport(status, self.last["success"], int(stats.get("iter_count", progress.iterations)), wall,
                           float(w[0]))

    @property
    def _mode(self) -> str:
        return "tilting" if self.options.tilt else "level-tray"

    def resolve(self, mu: float | None = None, desc: str = "IPOPT warm") -> SolveReport:
        """Warm re-solve from the last solution (primal and dual), e.g. for another mu."""
        if self.last is None:
            raise PlanningError("resolve needs a previous solution; call solve first")
        return self.solve(mu, self.last["w"], (self.last["lam_x"], self.last["lam_g"]), desc)

    def trajectory(self, meta: dict | None = None) -> Trajectory:
        """The last solution as a Trajectory on the plant's dense grid (tilt mode only)."""
        t_nodes, x_nodes, u = self.unpack(self.last["w"])
        if not self.options.tilt:
            raise PlanningError("the level-tray OCP's wrist is a function of s; use dense_motion instead")
        return Trajectory.from_nodes(self.ff_model, self.path, t_nodes, x_nodes, u, self.scenario.plant.dt_s, meta)

    def dense_motion(self):
        """t, q, qd, qdd, x on the dense grid for the last solution (either mode)."""
        t_nodes, x_nodes, u = self.unpack(self.last["w"])
        dt = self.scenario.plant.dt_s
        t = dense_grid(t_nodes[-1], dt)
        x = sample_chain(t_nodes, x_nodes, u, t)
        if self.options.tilt:
            q, qd, qdd = joint_trajectory(self.model, self.path, x)
        else:
            q, qd, qdd = (np.array(v).T for v in self.motion_function.map(len(t))(x.T))
        return t, q, qd, qdd, x, (t_nodes, x_nodes, u)

