"""Soak of ``waiter hil drives``: minutes of CSP at a 2 ms cycle from an external canopen master
process (``tests/hil/drive/cia402_master.py``: BaseNode402, the EDS, no project code) over a
python-can-remote bridge, the drives' default watchdog (3 cycles).

Prints, and as one JSON object on its last line:
- false_faults: drive faults that neither the master's own record (a SYNC it sent more than the
  watchdog's window late, within 50 ms of the fault) nor the bus's explains (SYNCs that arrived
  more than the window apart, by the arrival times the station judges by: a bridge that forwarded
  late). The station's own faults. Target 0.
- master_late_faults, bus_late_faults: the faults the master caused (it re-enables the drives and
  goes on) and those the bus (the bridge) caused;
- rss_growth_mb: the drives process's resident memory at the end minus 90 s in (after the trace
  ring of 60 s has filled). Target < 5 MB.
- lateness_p99_ms, lateness_max_ms: how late the station's 400 us steps started (hil.json);
  stalls_beyond_window: its own stalls longer than the SYNC-loss window.
Exit 1 when a target is missed.

Where permitted (root), the drives loop runs real-time (``--realtime 20``), the bridge (the bus:
it stamps each frame as it reads it) at 18 and the master at 15, as on a HIL bench; elsewhere at
plain priorities (say so when you quote it).

    python benchmarks/drives_soak.py [--minutes 10] [--out logs/drives_soak]
"""
from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

# benchmarks/hil.py beside this script would shadow the hil package
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]

from hil.bridge import CAN_REALTIME, BridgeError, RemoteBridge, priority  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MASTER = ROOT / "tests" / "hil" / "drive" / "cia402_master.py"
WAITER = [sys.executable, "-c", "import sys, waiter_cli; sys.exit(waiter_cli.main())"]
RSS_TARGET_MB = 5.0
RSS_FROM_S = 90.0
SYNC_WINDOW_S = 0.006  # 3 cycles of 2 ms
MATCH_S = 0.05


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def explained(fault_epoch_s: float, gaps) -> bool:
    """A fault the master caused: one of its SYNC intervals beyond the window ends near it."""
    return any(start - MATCH_S <= fault_epoch_s <= start + gap_ms * 1e-3 + MATCH_S for start, gap_ms in gaps)


def soak(minutes: float, out: Path) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    try:
        bridge = RemoteBridge(preexec_fn=priority(18))
    except BridgeError as exc:
        raise SystemExit(f"drives_soak: error: {exc}") from None
    url = bridge.url
    drives = None
    try:
        realtime = ["--realtime", "20"] if CAN_REALTIME else []
        drives = subprocess.Popen(WAITER + ["hil", "drives", *realtime, "--interface", "remote", "--channel", url,
                                            "--out", str(out / "drives"), "--no-plots"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        move_s = minutes * 60.0
        master = subprocess.Popen([sys.executable, str(MASTER), url, "csp", str(out / "master.json"), "--move-s",
                                   str(move_s), "--periods", str(max(1, int(move_s / 4))), "--amplitude-rad", "0.05",
                                   "--recover"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                  cwd=ROOT, preexec_fn=priority(15))
        start = time.monotonic()
        rss_early = None
        while master.poll() is None:
            time.sleep(1.0)
            if rss_early is None and time.monotonic() - start >= RSS_FROM_S:
                rss_early = rss_mb(drives.pid)
        rss_end = rss_mb(drives.pid)
        _, master_err = master.communicate()
        drives.send_signal(signal.SIGINT)
        _, drives_err = drives.communicate(timeout=120)
    finally:
        if drives is not None and drives.poll() is None:
            drives.terminate()
            drives.wait(30)
        bridge.close()
    report = json.loads((out / "master.json").read_text())
    summary = json.loads((out / "drives" / "hil.json").read_text())
    t0 = summary["jitter"]["t0_epoch_s"]
    gaps = report.get("sync_gaps", [])
    faults = {}
    for f in summary["drive_faults"]:  # one event per drive: a fault episode is its time
        faults.setdefault(round(f["t_s"], 3), []).append(f["code"])
    bus_gaps = [(g["t_epoch_s"], g["gap_ms"]) for g in summary["jitter"]["sync"].get("gaps_beyond_window", [])]
    by_master = [t for t in faults if explained(t0 + t, gaps)]
    by_bus = [t for t in faults if t not in by_master and explained(t0 + t, bus_gaps)]
    false = [t for t in faults if t not in by_master and t not in by_bus]
    lateness = summary["jitter"]["lateness"]
    return {
        "minutes": minutes, "cycle_ms": 2.0, "realtime": CAN_REALTIME,
        "false_faults": len(false), "false_fault_times_s": false[:10],
        "master_late_faults": len(by_master), "bus_late_faults": len(by_bus),
        "master_recoveries": len(report.get("recoveries", [])),
        "master_sync_gaps_beyond_window": len(gaps), "master_sync_gap_max_ms": report.get("sync_gap_max_ms"),
        "rss_early_mb": rss_early, "rss_end_mb": rss_end,
        "rss_growth_mb": None if rss_early is None else rss_end - rss_early,
        "lateness_p99_ms": lateness.get("p99_us", float("nan")) / 1e3,
        "lateness_max_ms": lateness.get("max_us", float("nan")) / 1e3,
        "stalls_beyond_window": summary["jitter"]["stalls"]["beyond_window"],
        "missed_deadlines": summary["jitter"]["missed_deadlines"], "steps": summary["jitter"]["steps"],
        "syncs_received": summary["jitter"]["sync"]["count"],
        "master_error": master_err.strip().splitlines()[-1] if master.returncode not in (0, 1) and master_err else None,
        "drives_stderr_tail": drives_err.strip().splitlines()[-3:],
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--out", type=Path, default=None, help="keep the outputs here (default: a temporary folder)")
    args = parser.parse_args()
    if args.minutes * 60.0 < RSS_FROM_S + 30.0:
        raise SystemExit(f"drives_soak: error: --minutes must be at least {(RSS_FROM_S + 30) / 60:g}, "
                         f"got {args.minutes:g}")
    with tempfile.TemporaryDirectory() as tmp:
        result = soak(args.minutes, args.out or Path(tmp))
    print(f"false faults {result['false_faults']} (target 0); faults the master caused "
          f"{result['master_late_faults']} ({result['master_sync_gaps_beyond_window']} SYNC intervals of its own "
          f"beyond 6 ms, max {result['master_sync_gap_max_ms']:.1f} ms), the bridge {result['bus_late_faults']}",
          file=sys.stderr)
    growth = result["rss_growth_mb"]
    print(f"RSS growth {growth:.2f} MB (target < {RSS_TARGET_MB:g}); station lateness p99 "
          f"{result['lateness_p99_ms']:.3f} ms, max {result['lateness_max_ms']:.1f} ms", file=sys.stderr)
    result["targets_met"] = result["false_faults"] == 0 and growth is not None and growth < RSS_TARGET_MB
    print(json.dumps(result))
    return 0 if result["targets_met"] else 1


if __name__ == "__main__":
    sys.exit(main())
