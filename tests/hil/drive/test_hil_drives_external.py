"""Issue 29's acceptance: ``waiter hil drives`` on a python-can-remote bridge, and in processes of
their own canopen ``BaseNode402`` masters (``cia402_master.py`` beside this file: canopen and the EDS only, no
project code) at the user's regime: a 2 ms cycle and the drives' default watchdog (3 cycles).

One drives process serves every master of this module in turn: three CSP runs (one a 30 s
motion) without a fault, then the SYNC-loss reaction when the master stops SYNC on purpose;
homing with method 37; a profile position move; profile velocity. At the end its ``hil.json``
must hold no fault but the deliberate SYNC loss.

Where the test may (root: CAP_SYS_NICE), the drives run their loop as a real-time thread
(``--realtime 20``), the bridge (the bus: it stamps every frame as it reads it) at 18 and the
masters at 15, as a HIL bench runs them: on two cores shared with other work, plain priorities
leave a Python master's SYNC or the bridge late by more than the 6 ms the watchdog allows. A CSP
run whose master sent a SYNC that late by its own record proves nothing and is run again.
"""
from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from hil.bridge import CAN_REALTIME, RemoteBridge, priority

ROOT = Path(__file__).resolve().parents[3]
MASTER = Path(__file__).resolve().parent / "cia402_master.py"
WAITER = [sys.executable, "-c", "import sys, waiter_cli; sys.exit(waiter_cli.main())"]
NODES = (1, 2, 3, 4, 5, 6)
DRIVES_RT = ["--realtime", "20"] if CAN_REALTIME else []
BRIDGE_RT, MASTER_RT = 18, 15  # the bridge is the bus: it stamps each frame as it reads it
SYNC_WINDOW_MS = 6.0  # the drives' default watchdog: 3 cycles of 2 ms


class Session:
    """The bridge and the drives process; ``master(...)`` runs one master to its end."""

    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.bridge = RemoteBridge(preexec_fn=priority(BRIDGE_RT))
        self.url = self.bridge.url
        self.out = tmp / "drives"
        self.drives = subprocess.Popen(WAITER + ["hil", "drives", *DRIVES_RT, "--interface", "remote", "--channel",
                                                 self.url, "--out", str(self.out), "--no-plots"],
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        self.runs = 0
        self.reports: list[dict] = []
        self.deliberate_losses = 1

    def master(self, scenario: str, *args: str, timeout_s: float = 90.0) -> dict:
        self.runs += 1
        out = self.tmp / f"master{self.runs}-{scenario}.json"
        r = subprocess.run([sys.executable, str(MASTER), self.url, scenario, str(out), *args], capture_output=True,
                           text=True, timeout=timeout_s, cwd=ROOT, preexec_fn=priority(MASTER_RT))
        assert out.is_file(), r.stderr[-3000:]
        report = json.loads(out.read_text())
        report["returncode"], report["stderr"] = r.returncode, r.stderr[-2000:]
        self.reports.append(report)
        return report

    def stop(self) -> tuple[int, str, dict]:
        if self.drives.poll() is None:
            self.drives.send_signal(signal.SIGINT)
        try:
            _, stderr = self.drives.communicate(timeout=60)
        finally:
            if self.drives.poll() is None:
                self.drives.kill()
                self.drives.communicate()
            self.bridge.close()
        return self.drives.returncode, stderr, json.loads((self.out / "hil.json").read_text())


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    pytest.importorskip("can_remote")
    s = Session(tmp_path_factory.mktemp("external"))
    yield s
    if s.drives.poll() is None or s.bridge.proc.poll() is None:
        s.stop()


def csp_run(session, *args: str, attempts: int = 3) -> dict:
    """A CSP run with no fault. A run in which the master itself sent a SYNC more than the
    watchdog's window late (its own record, ``sync_gap_max_ms``) proves nothing about the drives
    and is run again; a fault without such a gap is a false fault and fails at once."""
    for _ in range(attempts):
        report = session.master("csp", *args)
        if "emcy_while_running" not in report:  # canopen gave up enabling (its 0.4 s timeouts): no run
            continue
        faulted = any(report["emcy_while_running"].values()) or not report["ok"]
        if not faulted:
            break
        assert report["sync_gap_max_ms"] > SYNC_WINDOW_MS, ("a fault the master did not cause",
                                                            {k: v for k, v in report.items() if k != "stderr"})
    assert report["ok"] and report["returncode"] == 0, report
    assert all(s == "OPERATION ENABLED" for s in report["states_enabled"])
    assert not any(report["emcy_while_running"].values())
    assert max(report["max_error_rad"].values()) <= 5e-3
    return report


def test_csp_three_runs_then_sync_loss(session):
    """Three CSP runs at 2 ms with the default watchdog, no fault; the third (30 s of motion) ends
    with SYNC stopped on purpose: every drive quick-stops with EMCY 0x8250 within the window."""
    for _ in range(2):
        csp_run(session, "--move-s", "2")
    # five tries: on a shared 2-core host a 30 s master in plain Python is more often late by its own record
    report = csp_run(session, "--move-s", "30", "--amplitude-rad", "0.2", "--stop-sync", attempts=5)
    assert all(s != "OPERATION ENABLED" for s in report["states_after_stop"])
    assert all(codes == ["0x8250"] for codes in report["emcy"].values()), report["emcy"]
    # 3 cycles of 2 ms, the statusword's TPDO and the bridge: well within 100 ms
    assert max(report["reaction_ms"]) < 100.0, report["reaction_ms"]
    session.deliberate_losses = 1 + sum(1 for r in session.reports if r["scenario"] == "csp" and not r["ok"])


def test_homing_method_37_sets_the_home_offset(session):
    report = session.master("hm", "--method", "37", "--offset-rad", "0.02")
    assert report["ok"] and report["homed"], report
    assert abs(report["position_after"] - 20_000) <= 50  # 0x6064 reads the offset (1 increment = 1 urad)


def test_profile_position_within_the_trapezoid_time(session):
    report = session.master("pp", "--distance-rad", "0.1", "--velocity", "0.5", "--accel", "2")
    assert report["acknowledged"] and report["reached"], report
    assert report["t_reached_s"] <= 1.25 * report["t_profile_s"], report
    assert abs(report["final_error_rad"]) <= 1e-3 and report["ok"], report


def test_profile_velocity_held_then_stopped(session):
    report = session.master("pv", "--velocity", "0.2", "--accel", "1", "--hold-s", "1")
    assert report["reached"] and report["samples"] > 100, report
    assert report["max_deviation_rad_s"] <= 0.05 * 0.2, report
    assert report["stopped"] and abs(report["velocity_after_stop_rad_s"]) <= 0.01 and report["ok"], report


def test_the_station_blames_no_master(session):
    """After every master: the drives' record holds no fault but the SYNC losses of the masters'
    own (the deliberate one, and any run repeated because its master was late): one EMCY 0x8250
    per drive for each; and the station's own timing is reported."""
    code, stderr, summary = session.stop()
    assert code in (1, 130) and "Traceback" not in stderr, stderr[-2000:]
    faults = summary["drive_faults"]
    assert {f["code"] for f in faults} == {"0x8250"}, faults
    assert sorted(f["node_id"] for f in faults) == sorted(NODES * session.deliberate_losses), faults
    timing = summary["jitter"]
    assert timing["steps"] > 0 and math.isfinite(timing["longest_stall_ms"])
    assert timing["stalls"]["sync_loss_window_ms"] == pytest.approx(6.0)
