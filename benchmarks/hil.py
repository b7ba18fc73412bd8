"""HIL cost: the plan streamed over CAN in lock-step against the direct plant, and paced jitter.

Prints one JSON object as its last line:
- lockstep_rtf: plant-seconds per wall-second with all CAN traffic (SYNC, 12 RPDOs, 6 TPDOs per
  4 ms cycle through canopen on the simulated wire, six drive emulators at 400 us) and the
  master's watch of every drive (statusword, EMCY, heartbeat, feedback) on;
- direct_rtf: the same plan on the direct plant (``SimBackend.track``) in the same process;
- cost_ratio: direct_rtf / lockstep_rtf;
- paced_jitter_us: a wall-clock paced run's cycle-to-cycle jitter, |period - cycle| of consecutive
  cycle starts (p50, p99, max); paced_lateness_us: how late each cycle started against the fixed
  schedule (p50, p99, max); and the missed deadlines.
Targets (issue 15): lockstep_rtf >= 2 and cost_ratio <= 1.8. Best of REPEATS for the speed figures.

``python benchmarks/hil.py --drives-paced`` prints ``drives_paced`` instead (issue 18,
``drives_paced()``): ``waiter hil drives`` and an external master, 10 s at a 2 ms cycle.
"""
from __future__ import annotations

import json
import os
import sys
import time
import warnings
from pathlib import Path

# this script is benchmarks/hil.py: its folder on sys.path would shadow the hil package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from tqdm import tqdm  # noqa: E402

from hil.busload import BusLoadWarning  # noqa: E402
from hil.bridge import RemoteBridge  # noqa: E402
from hil.busload import DEFAULT_CYCLE_S  # noqa: E402
from hil.loop import cycle_jitter_stats, jitter_stats  # noqa: E402
from hil.runner import HilConfig, HilRig  # noqa: E402
from waiter_env.plant.backend import SimBackend  # noqa: E402
from waiter_env.scenario import load_scenario  # noqa: E402
from waiter_env.trajectory import Trajectory, rest_to_rest_along_path  # noqa: E402

REPEATS = 3
PLAN_S = 1.5
PACED_S = 1.0


def smooth_plan(scenario, t_e: float, ds: float = 0.05, n: int = 24) -> Trajectory:
    """Rest to rest along the path (bang-bang jerk on s), the tray level."""
    return rest_to_rest_along_path(scenario.robot_model(), scenario.wrist_path(), t_e, ds, n, scenario.plant.dt_s)


def lockstep_rtf(scenario, plan, paced: bool = False) -> tuple[float, float, HilRig]:
    """(RTF of the whole run incl. NMT/SDO set-up and enabling, RTF of the cyclic phase, rig)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        rig = HilRig(scenario, HilConfig(paced=paced, settle_s=0.0), plan.q[0])
    start = time.perf_counter()
    rig.run_plan(plan)
    wall = time.perf_counter() - start
    rig.close()
    sim = rig.plant.steps * rig.dt_s
    return sim / wall, sim / (wall - rig.setup_wall_s), rig


def direct_rtf(scenario, plan) -> float:
    with SimBackend(scenario, q0=plan.q[0]) as sim:
        start = time.perf_counter()
        sim.track(plan.q[:-1], plan.qd[:-1], plan.tau_ff[:-1])
        return sim.plant.steps * sim.dt_s / (time.perf_counter() - start)


def main() -> None:
    scenario = load_scenario()
    plan = smooth_plan(scenario, PLAN_S)
    lock, cyclic, direct = [], [], []
    for _ in tqdm(range(REPEATS), desc="hil benchmark"):
        whole, cyc, _ = lockstep_rtf(scenario, plan)
        lock.append(whole)
        cyclic.append(cyc)
        direct.append(direct_rtf(scenario, plan))
    _, _, paced_rig = lockstep_rtf(scenario, smooth_plan(scenario, PACED_S), paced=True)
    late = jitter_stats(paced_rig.jitter_s)
    jitter = cycle_jitter_stats(paced_rig.cycle_starts_s, DEFAULT_CYCLE_S)
    best_lock, best_direct = max(lock), max(direct)
    print(f"lock-step HIL {best_lock:.2f} x real time, direct plant {best_direct:.2f} x; paced cycle-to-cycle "
          f"jitter p99 {jitter['p99_us']:.0f} us, lateness p99 {late['p99_us']:.0f} us, {paced_rig.overruns} of "
          f"{late['cycles']} cycles missed their deadline")
    ok = best_lock >= 2.0 and best_direct / best_lock <= 1.8
    print(json.dumps({"lockstep_rtf": round(best_lock, 3), "direct_rtf": round(best_direct, 3),
                      "cost_ratio": round(best_direct / best_lock, 3),
                      "lockstep_cyclic_rtf": round(max(cyclic), 3),
                      "cyclic_cost_ratio": round(best_direct / max(cyclic), 3),
                      "paced_jitter_us": {k: round(jitter[k], 1) for k in ("p50_us", "p99_us", "max_us")},
                      "paced_lateness_us": {"p50_us": round(late["median_us"], 1), "p99_us": round(late["p99_us"], 1),
                                            "max_us": round(late["max_us"], 1)},
                      "paced_missed_deadlines": paced_rig.overruns, "paced_cycles": late["cycles"],
                      "plan_s": PLAN_S, "bus_cycle_s": DEFAULT_CYCLE_S, "targets_met": ok}))


def drives_paced(seconds: float = 10.0, cycle_ms: float = 2.0) -> dict:
    """``waiter hil drives`` with an external master (issue 18), each a process, CAN through
    python-can-remote's bridge on loopback: the independent canopen master
    tests/hil/drive/cia402_master.py (BaseNode402, standard objects; ``csp --stop-sync``) moves
    joint 1 out and back in 2 s and holds, about ``seconds`` s of SYNC at ``cycle_ms``. Returns
    the drives' own timing from hil.json: missed 400 us deadlines, cycle-to-cycle jitter of the
    loop (p50, p99), the share of bus cycles whose SYNC came later than the interpolation
    period, and the master's follow error."""
    import subprocess
    import tempfile

    root = Path(__file__).resolve().parents[1]
    load_start = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        # the priorities of tests/hil/drive/test_hil_drives_process.py: drives first, then master and bridge
        root_user = hasattr(os, "geteuid") and os.geteuid() == 0
        others = (lambda: os.nice(-5)) if root_user else (lambda: os.nice(5))
        priority = ["--nice", "-10"] if root_user else []
        bridge = RemoteBridge(preexec_fn=others)
        url = bridge.url
        try:
            drives = subprocess.Popen([sys.executable, "-c", "import sys, waiter_cli; sys.exit(waiter_cli.main())",
                                       "hil", "drives", *priority, "--interface", "remote", "--channel", url,
                                       "--seconds",
                                       str(seconds + 8.0), "--out", f"{tmp}/drives", "--no-plots"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=root)
            master = subprocess.run([sys.executable, str(root / "tests" / "hil" / "drive" / "cia402_master.py"), url,
                                     "csp", f"{tmp}/master.json", "--cycle-ms", str(cycle_ms), "--move-s", "2",
                                     "--hold-s", str(seconds - 2.0), "--stop-sync"],
                                    capture_output=True, text=True, cwd=root, timeout=seconds + 60,
                                    preexec_fn=others)
            load_end = os.getloadavg()
            drives.wait(seconds + 60)
        finally:
            bridge.close()
        summary = json.loads(Path(f"{tmp}/drives/hil.json").read_text())
        report = json.loads(Path(f"{tmp}/master.json").read_text())
    timing = summary["jitter"]
    jit = timing["cycle_to_cycle_jitter"]
    return {"drives_paced": {"plant_s": summary["t_s"], "bus_cycle_ms": cycle_ms, "priorities": bool(priority),
                             "syncs": timing["sync"]["count"],
                             "missed_deadlines": timing["missed_deadlines"], "steps": timing["steps"],
                             "cycle_to_cycle_jitter_us": {"p50_us": round(jit["p50_us"], 1),
                                                          "p99_us": round(jit["p99_us"], 1)},
                             "lateness_p99_us": round(timing["lateness"]["p99_us"], 1),
                             "late_sync_share": timing["sync"]["late_share"],
                             "late_steps": timing["late_steps"], "max_behind_steps": timing["max_behind_steps"],
                             "sync_interval_jitter_us": {k: round(timing["sync"]["interval_jitter"].get(k, 0.0), 1)
                                                         for k in ("p50_us", "p99_us")},
                             "load_avg_1min": {"start": round(load_start[0], 2), "end": round(load_end[0], 2)},
                             "master_ok": report.get("ok"), "master_rc": master.returncode,
                             "max_follow_error_rad": max(report.get("max_error_rad", {}).values(),
                                                         default=float("nan"))}}


if __name__ == "__main__":
    if "--drives-paced" in sys.argv:  # issue 18: the drives served to an external master, 10 s
        cycle = float(sys.argv[sys.argv.index("--cycle-ms") + 1]) if "--cycle-ms" in sys.argv else 2.0
        print(json.dumps(drives_paced(cycle_ms=cycle)))
    else:
        main()
