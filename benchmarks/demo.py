"""Demo speed: the full ``waiter demo`` against one ``waiter plan``, in one process.

Prints one JSON object as its last line:
- demo_s: the whole ``waiter demo`` (identify, two plans, run --compare, HIL replay, GIF, report)
  into a temporary folder, through ``waiter_cli.main`` as a user runs it;
- plan_s: one ``waiter plan`` on the paper's scenario (nominal model, with the demo's figures and
  level-tray check), measured before the demo;
- demo_over_plan: demo_s / plan_s, which load from other processes moves less than demo_s;
- stage_s: each stage of the demo by its output folder (identification, plan, plan_light_k, run,
  hil), the GIF, and the rest (report, folder handling), from timers around ``waiter_demo``'s
  stage calls;
- demo_code: the demo's exit code (1: a stage's check failed, its outputs kept);
- load_average_1min, cpu_count.
Target (issue 12): demo_s <= 120 on the 2-core machine.
"""
from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

# this script is in benchmarks/, whose hil.py would shadow the hil package that waiter_cli loads
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

import waiter_cli  # noqa: E402
import waiter_demo  # noqa: E402


def timed(fn, label, stages: dict):
    """fn, wrapped to add its wall time to stages[label(args)]."""
    def wrapper(*args, **kwargs):
        t = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            key = label(*args)
            stages[key] = stages.get(key, 0.0) + time.perf_counter() - t
    return wrapper


def stage_name(argv: list[str]) -> str:
    return Path(argv[argv.index("--out") + 1]).name if "--out" in argv else argv[0]


def main() -> None:
    stages: dict[str, float] = {}
    gif = waiter_demo.make_gif
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        if waiter_cli.main(["plan", "--out", str(Path(tmp) / "plan_alone")]):
            raise SystemExit("waiter plan failed")
        plan_s = time.perf_counter() - t
        waiter_demo.make_gif = timed(gif, lambda *_: "gif", stages)
        try:
            t = time.perf_counter()
            _, code = waiter_demo.run_demo(Path(tmp) / "logs", cli=timed(waiter_cli.main, stage_name, stages))
            demo_s = time.perf_counter() - t
        finally:
            waiter_demo.make_gif = gif
    stages["rest"] = demo_s - sum(stages.values())
    print(f"waiter demo {demo_s:.1f} s, {demo_s / plan_s:.1f} x one waiter plan ({plan_s:.1f} s); "
          + ", ".join(f"{k} {v:.1f} s" for k, v in stages.items()))
    print(json.dumps({"demo_s": round(demo_s, 1), "plan_s": round(plan_s, 1),
                      "demo_over_plan": round(demo_s / plan_s, 2),
                      "stage_s": {k: round(v, 1) for k, v in stages.items()}, "demo_code": code,
                      "load_average_1min": round(os.getloadavg()[0], 2), "cpu_count": os.cpu_count()}))


if __name__ == "__main__":
    main()
