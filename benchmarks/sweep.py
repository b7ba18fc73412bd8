"""A randomized benchmark sweep, serial against Ray (issue 16).

Runs `waiter bench --methods planner --families randomized --episodes N` twice in subprocesses,
once serially and once with `--ray` (a local Ray with every CPU of the machine), in interleaved
pairs (--repeats, default 5): this machine's speed drifts by more than the difference sought, so
each pair's speedup compares runs a minute apart. Prints one JSON object as its last line:
- serial_s, ray_s: the median wall time of each command, Python start-up and imports included in
  both, Ray's start-up and shutdown in ray_s. Each run starts with an empty compiled-OCP cache (its
  own WAITER_CACHE_DIR), so both compile the planner's C code once: the serial run before its
  first plan, the Ray run in its driver while Ray starts (its workers load it);
- speedup: the median of the pairs' serial_s / ray_s (target >= 1.6 on the project's 2-core
  machine), speedups: each pair's;
- rows_identical: the two bench.csv files are equal in every pair (if not, it exits 1 after
  printing);
- worker_rss_mb: the largest peak resident memory (VmHWM) of a Ray worker, MB;
- plans_per_worker: the motions each worker planned (one per distinct scenario);
- ocps_compiled_per_worker: the OCPs each worker built, its C compiled or loaded (1: the draws
  differ only in the OCP's parameters, mu, the cup points and the payload);
- load_before, load_after: the 1-minute load average around the measurement, cpus: os.cpu_count();
- parallel_capacity: how many times one CPU-bound process's work two processes get done at once
  right before the runs (2.0 on an idle 2-core machine; below, other work shares the cores and no
  speedup can reach 2).

Usage: python benchmarks/sweep.py [EPISODES [OUT]] [--repeats N]   (default 16 episodes, 5 pairs; OUT
keeps every run's folder)
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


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


def timed_pair(folder: Path, episodes: int) -> dict:
    """One serial run and one Ray run, a minute apart: their times, and whether the tables agree."""
    serial_s = timed_bench(folder / "serial", episodes)
    ray_s = timed_bench(folder / "ray", episodes, "--ray")
    same = (folder / "serial" / "bench.csv").read_text() == (folder / "ray" / "bench.csv").read_text()
    executor = json.loads((folder / "ray" / "bench.json").read_text())["executor"]
    return {"serial_s": serial_s, "ray_s": ray_s, "same": same, "executor": executor}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("episodes", nargs="?", type=int, default=16, help="randomized episodes (default 16)")
    parser.add_argument("out", nargs="?", default=None, help="folder that keeps every run's output")
    parser.add_argument("--repeats", type=int, default=5, help="(serial, Ray) pairs, interleaved (default 5)")
    args = parser.parse_args()
    load_before = os.getloadavg()[0]
    capacity = parallel_capacity()
    with tempfile.TemporaryDirectory(prefix="waiter_sweep_") as tmp:
        root = Path(args.out or tmp)
        pairs = [timed_pair(root / f"pair_{k}", args.episodes) for k in range(max(args.repeats, 1))]
    speedups = [p["serial_s"] / p["ray_s"] for p in pairs]
    executor = pairs[-1]["executor"]
    workers = executor["workers"].values()
    result = {"episodes": args.episodes, "repeats": len(pairs),
              "serial_s": round(float(np.median([p["serial_s"] for p in pairs])), 1),
              "ray_s": round(float(np.median([p["ray_s"] for p in pairs])), 1),
              "speedup": round(float(np.median(speedups)), 2), "speedups": [round(x, 2) for x in speedups],
              "rows_identical": all(p["same"] for p in pairs),
              "worker_rss_mb": round(max(p["executor"]["worker_peak_rss_mb"] for p in pairs), 1),
              "plans_per_worker": [w["motions_built"].get("planner", 0) for w in workers],
              "ocps_compiled_per_worker": [w["ocps_built"] for w in workers],
              "episodes_per_worker": [w["episodes"] for w in workers],
              "retries": sum(p["executor"]["retries"] for p in pairs), "cpus": os.cpu_count(),
              "load_before": round(load_before, 2), "load_after": round(os.getloadavg()[0], 2),
              "parallel_capacity": round(capacity, 2)}
    print(json.dumps(result))
    if not result["rows_identical"]:
        sys.exit("sweep: the Ray run's bench.csv differs from the serial run's (rows_identical false)")


if __name__ == "__main__":
    main()
