"""The planner-vs-RL benchmark (``waiter bench``): the methods on the same scenarios and seeds.

Methods, all played in WaiterEnv's "jerk" mode on the same plant:
  planner  the time-optimal plan (planners.ocp.plan) for the scenario the methods know (below),
           replayed open loop by ``PlannedTrajectoryPolicy``;
  planner-robust  the robust plan (``plan(..., robust=True)``, planners.ocp.robust): its constraints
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
  rl-residual  residual RL on TOPP-RA's motion at the known mu (``planners.rl.residual``): the
           trained policy (default ``planners.rl.SHIPPED_RESIDUAL_POLICY``, on the uncertain
           family ``SHIPPED_UNCERTAIN_RESIDUAL_POLICY``, trained there) tilts the tray and scales
           the timing of that reference;
  rl-residual-reference  the same controller with the action held at zero: what the trained
           residual starts from (TOPP-RA's timing, 10 % faster after the start, with the tilt rule),
           its config from the rl-residual policy's sidecar; it needs no torch;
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

Modules: ``config`` (``BenchConfig``, the draws), ``methods`` (each method's policy), ``naive`` (the
slow level-tray motion), ``episode`` (one episode, ``run_episode_spec``), ``run`` (``run_bench``),
``report`` (the tables and files), ``cli`` (``waiter bench``). The names below load on first use.
"""
from waiter_env.lazy import exports_of, lazy_exports

_EXPORTS = exports_of({
    ".config": ("METHODS", "FAMILIES", "DEFAULT_FAMILIES", "BenchError", "BenchConfig", "Variant", "draw_variants",
                "variant_scenarios", "oracle_scenario", "lowest_mu"),
    ".episode": ("Episode", "EnergyMeter", "run_episode", "run_episode_spec", "episode_seed", "one_math_thread",
                 "make_bench_env"),
    ".methods": ("Methods", "worker_methods"),
    ".naive": ("naive_duration", "smooth_cruise"),
    ".run": ("BenchReport", "run_bench", "compile_for_workers"),
    ".report": ("aggregate", "markdown", "plot_bench"),
})
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)

