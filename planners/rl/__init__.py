"""Reinforcement learning on WaiterEnv with stable-baselines3: residual RL on TOPP-RA's motion, and
from scratch on the path or on the env's own jerk action.

Three methods (``TrainConfig.method``):

``"residual"`` (default, ``planners.rl.residual``): PPO learns bounded corrections to a reference
    motion, TOPP-RA's level-tray timing plus one physics rule for the tilt. Its action is the
    rate of the reference's clock and a tray tilt about E's x and y axes added to the rule's.
    Why this works where from-scratch PPO does not: the reference already reaches s = 1 at rest
    (zero action is TOPP-RA's timing with the rule's tilt), so every episode the agent tries is
    nearly a success and the reward teaches what TOPP-RA lacks: friction margin and speed. The
    level tray runs each cup at 0.88-0.89 of mu, so a robot 5-20 % off its model slides a cup on
    45 % of the bench's randomized worlds. A cup sticks while |f_t| <= mu f_n for its specific
    force f = a - g in E (eq. 18), and leaning the tray's normal toward a - g trades tangential
    for normal force: the margin the agent spends on speed where it can and saves where it must
    (the start, the final deceleration). What it knows: the nominal model (TOPP-RA at 90 %
    limits, the level-tray IK, the tray's angular Jacobian, the nominal specific forces), the
    true mu and cup positions; never the true robot.
    PPO rather than SAC: the action is smooth and low-dimensional, episodes are long (300 steps)
    and the env is slow (100-200 steps/s per core), so PPO's on-policy batches from 2 workers
    spend the cores on stepping, where SAC's gradient step per env step would make the learner
    the bottleneck. Domain randomization (the bench's randomized family) replaces a speed
    curriculum: the reference starts at TOPP-RA's speed already.
``"path"`` (``planners.rl.path``, the bench's ``rl``): PPO from scratch on ``WaiterPath-v0``,
    whose action is the rate of a rest-to-rest clock along the path and the tray's lean toward
    the level motion's specific force. No planned motion; its zero action already carries the
    cups (slowly), so PPO learns from successes where it may run faster.
``"scratch"``: PPO (or SAC) on WaiterEnv's own jerk action and reward with a failure penalty of
    100, observations divided by fixed scales from the scenario's limits (``observation_scale``).
    Kept because it shows what an interface buys: the shipped one (100k steps) moves the tray and
    slides a cup off within half a second.

Training runs the envs in ``SubprocVecEnv`` workers (start method "forkserver": PyBullet is not
fork-safe; the ids are of the ``"module:env_id"`` form, so a fresh worker imports the package that
registers them), made by SB3's ``make_vec_env`` (which wraps each in SB3's ``Monitor``) and
seeded (worker i gets seed + i). SB3's ``EvalCallback`` (success from ``info["is_success"]``) and
``CheckpointCallback`` (saving atomically) run beside a tqdm bar. ``train`` writes the policy zip
with a JSON sidecar naming the algorithm and method (``load_model`` reads it, never guesses),
``best_model.zip``, ``train.json`` (config, curve, wall time, final evaluation) and ``curve.png``.

Modules:
  config    ``TrainConfig``, the YAML (rl-zoo3's layout) it is read from, the shipped files
  envs      the training and evaluation envs (SB3's ``make_vec_env``), the scratch observation scale
  training  ``train``: the model, the callbacks, the final evaluation, ``train.json``, the curve
  policy    trained policies: ``load_model``, ``RLPolicy``, ``residual_policy``
  interface ``ControllerEnv``, the base of the envs that act through a controller
  level     the level-tray path of a known world
  residual  the residual env ``WaiterResidual-v0`` and its controller
  path      the from-scratch env ``WaiterPath-v0``, its controller and ``PathPolicy``
  cli       ``waiter train``
  zoo       rl-zoo3's scripts with the project's ids registered (``python -m planners.rl.zoo``)

The public names below load on first use (``waiter_env.lazy``): importing ``planners.rl`` imports
neither torch nor PyBullet.
"""
from waiter_env.lazy import exports_of, lazy_exports

_EXPORTS = exports_of({
    ".config": ("ALGORITHMS", "METHODS", "ENV_IDS", "ASSETS", "SHIPPED_POLICY", "SHIPPED_RESIDUAL_POLICY",
                "SHIPPED_UNCERTAIN_RESIDUAL_POLICY", "SHIPPED_HYPERPARAMS", "SHIPPED_SCRATCH_HYPERPARAMS",
                "SHIPPED_PATH_HYPERPARAMS", "SHIPPED_JERK_POLICY",
                "TrainingError", "require_rl", "TrainConfig", "TrainResult", "config_from_hyperparams"),
    ".envs": ("observation_scale", "ScaledObservation", "SuccessInfo", "scratch_wrapper", "make_env", "vector_env",
              "eval_env"),
    ".training": ("train", "evaluate", "build_model", "save_model", "plot_curve", "tensorboard_folder", "policy_meta"),
    ".policy": ("load_meta", "load_model", "residual_config", "RLPolicy", "residual_policy", "path_policy"),
    ".residual": ("ResidualConfig", "WaiterResidualEnv"),
    ".path": ("PathConfig", "WaiterPathEnv", "PathPolicy"),
})
__all__ = sorted(_EXPORTS)
__getattr__ = lazy_exports(__name__, _EXPORTS)
