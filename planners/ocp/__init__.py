"""The time-optimal waiter OCP (paper Sect. 3.3) by direct multiple shooting in CasADi/IPOPT.

Modules:
  problem        ``WaiterOcp``: decision variables, constraints, IPOPT, warm re-solves; ``OcpOptions``
  nlp            the node functions mapped over the nodes, compiled once and cached (``TranscriptionCache``)
  planning       ``plan``: solve, refine on the dense grid, check, and the plan.json content
  robust         the robust plan's cones over the ``[uncertainty]`` box and its cost per range
  check          the dense 400 us grid check: constraint ratios, tilt, the cups' motion
  feasibility    can the arm be held along the path at all (before IPOPT runs)
  interrupt      Ctrl-C during a solve ends it cleanly
  plots          the plan's PNGs; alongside: the level-tray check and the plots in forked processes
  cli            ``waiter plan``

The names below load on first use (``waiter_env.lazy``): ``waiter --help`` imports no CasADi.
"""
from waiter_env.lazy import exports_of, lazy_exports

_EXPORTS = exports_of({
    ".problem": ("G_CONE_SCALE", "OcpOptions", "SolveReport", "WaiterOcp"),
    ".planning": ("plan", "planning_model", "compile_ocp", "plan_robust", "solve_with_refinement", "check_dense",
                  "level_tray_ocp"),
    ".nlp": ("TranscriptionCache",),
    "..errors": ("PlanningError", "PlanningTimeout"),
})
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
