"""Run one of RL Baselines3 Zoo's scripts with the project's env ids registered.

``rl_zoo3.train`` and ``rl_zoo3.enjoy`` take ``--gym-packages waiter_env planners`` and need
nothing else. ``rl_zoo3.record_video`` has no such flag (rl-baselines3-zoo issue 396), so a fresh
interpreter does not know the ids; this runs it, or any of the zoo's scripts, after importing
``waiter_env`` and ``planners``, which register every id the project ships::

    python -m planners.rl.zoo record_video --algo ppo --env WaiterResidual-v0 -f logs -n 600
"""
from __future__ import annotations

import runpy
import sys

import planners  # noqa: F401 (registers WaiterResidual-v0)
import waiter_env  # noqa: F401 (registers waiter_env/Waiter-v0 and its siblings)

SCRIPTS = ("train", "enjoy", "record_video", "record_training")


def main(argv: list[str]) -> int:
    if not argv or argv[0] not in SCRIPTS:
        print(f"usage: python -m planners.rl.zoo {{{','.join(SCRIPTS)}}} [the script's arguments]", file=sys.stderr)
        return 2
    script, *rest = argv
    sys.argv = [f"rl_zoo3.{script}", *rest]
    runpy.run_module(f"rl_zoo3.{script}", run_name="__main__", alter_sys=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
