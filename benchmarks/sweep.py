"""A randomized benchmark sweep, serial against Ray (issue 16).

Runs `waiter bench --methods planner --families randomized --episodes N` twice in subprocesses,
once serially and once with `--ray` (a local Ray with every CPU of the machine), and prints one
JSON object as its last line:
- serial_s, ray_s: wall time of each command, Python start-up and imports included in both, Ray's
  start-up and shutdown included in ray_s; each run starts with an empty compiled-OCP cache
  (its own WAITER_CACHE_DIR), so both compile the planner's C code;
- speedup = serial_s / ray_s (target >= 1.6 on the project's 2-core machine);
- rows_identical: the two bench.csv files are equal;
- worker_rss_mb: the largest peak resident memory (VmHWM) of a Ray worker, MB;
- plans_per_worker: the motions each worker planned (one per distinct scenario);
- ocps_compiled_per_worker: the OCPs each worker built and compiled (1: the draws differ only in
  the OCP's parameters, mu, the cup points and the payload);
- load_before, load_after: the 1-minute load average around the measurement, cpus: os.cpu_count();
- parallel_capacity: how many times one CPU-bound process's work two processes get done at once
  right before the runs (2.0 on an idle 2-core machine; below, other work shares the cores and no
  speedup can reach 2).

Usage: python benchmarks/sweep.py [EPISODES [OUT]]   (default 16; OUT keeps both runs' folders)
"""
from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _spin(n: int = 20_000_000) -> None:
    x = 0
    for i in range(n):
        x += i


def parallel_capacity() -> float:
    """2 x (one process's time) / (two processes' time) for the same CPU-bound loop."""
    def run(k: int) -> float:
        procs = [multiprocessing.Process(target=_spin) for _ in range(k)]
        start = time.perf_counter()
        for p in procs:
            p.start()
        for p in procs:
            p.join()
        return time.perf_counter() - start
    return 2 * run(1) / run(2)


def timed_bench(out: Path, episodes: int, *extra: str) -> float:
    cmd = [sys.executable, "-m", "waiter_cli", "bench", "--methods", "planner", "--families", "randomized",
           "--episodes", str(episodes), "--seed", "0", "--out", str(out), *extra]
    env = {**os.environ, "WAITER_CACHE_DIR": str(out) + "_jit"}  # each run compiles its OCP afresh
    start = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    wall = time.perf_counter() - start
    if res.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({res.returncode}): {res.stderr.strip().splitlines()[-1:]}")
    return wall


def main() -> None:
    episodes = int(sys.argv[1]) if len(sys.argv) > 1 else 16
    load_before = os.getloadavg()[0]
    capacity = parallel_capacity()
    with tempfile.TemporaryDirectory(prefix="waiter_sweep_") as tmp:
        tmp = sys.argv[2] if len(sys.argv) > 2 else tmp
        serial_s = timed_bench(Path(tmp) / "serial", episodes)
        ray_s = timed_bench(Path(tmp) / "ray", episodes, "--ray")
        same = (Path(tmp) / "serial" / "bench.csv").read_text() == (Path(tmp) / "ray" / "bench.csv").read_text()
        executor = json.loads((Path(tmp) / "ray" / "bench.json").read_text())["executor"]
    result = {"episodes": episodes, "serial_s": round(serial_s, 1), "ray_s": round(ray_s, 1),
              "speedup": round(serial_s / ray_s, 2), "rows_identical": same,
              "worker_rss_mb": round(executor["worker_peak_rss_mb"], 1),
              "plans_per_worker": [w["motions_built"].get("planner", 0) for w in executor["workers"].values()],
              "ocps_compiled_per_worker": [w["ocps_built"] for w in executor["workers"].values()],
              "episodes_per_worker": [w["episodes"] for w in executor["workers"].values()],
              "retries": executor["retries"], "cpus": os.cpu_count(),
              "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2),
              "parallel_capacity": round(capacity, 2)}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
