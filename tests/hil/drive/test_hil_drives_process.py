"""`waiter hil drives` across processes: the emulated drives and the arm in one process, a master
of someone else's in another, CAN between them over python-can-remote's websocket bridge (our
machines have no AF_CAN) or, where the kernel has it, over vcan0.

The master (``cia402_master.py csp --stop-sync``, a process of its own) is independent of the
project: canopen's ``BaseNode402`` and CiA 301/402 standard objects only, the drive's EDS as a
vendor's device description, never ``hil.master``. It configures the PDOs by SDO, sets CSP,
enables, moves joint 1 by 0.1 rad and back under its own SYNC, checks that every joint followed
within 5 mrad, then stops SYNC: every drive must leave OPERATION ENABLED with EMCY 0x8250.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from hil.bridge import RemoteBridge, free_port

ROOT = Path(__file__).resolve().parents[3]
MASTER = Path(__file__).resolve().parent / "cia402_master.py"
WAITER = [sys.executable, "-c", "import sys, waiter_cli; sys.exit(waiter_cli.main())"]
NODES = (1, 2, 3, 4, 5, 6)
FOLLOW_LIMIT_RAD = 5e-3
# the bus cycle the test's master writes (0x1006, 0x60C2): the drives' watchdog then allows three
# of them (60 ms) without SYNC: a margin a Python master and bridge on two busy cores keep to (2 ms
# is the benchmark's cycle)
TEST_CYCLE_MS = 20.0
# The drives' 400 us loop must come first on a busy machine, and SYNC must keep its period. Where
# the test may raise priorities (root, as in CI's container), the drives process asks for nice -10
# (`waiter hil drives --nice`, CPU weight 9548 against 1024) and the master and the bridge for -5
# (3121): a positively niced master or bridge would be starved by the machine's other work and
# stall SYNC. Elsewhere the master and the bridge yield to the drives instead (nice 5: 335).
CAN_RAISE = hasattr(os, "geteuid") and os.geteuid() == 0
NICE_OTHERS = -5 if CAN_RAISE else 5
DRIVES_PRIORITY = ["--nice", "-10"] if CAN_RAISE else []


# --- helpers ----------------------------------------------------------------------------------
@pytest.fixture
def bridge(tmp_path):
    """python-can-remote's bridge on a free loopback port: its ws:// URL."""
    pytest.importorskip("can_remote")
    with open(tmp_path / "bridge.log", "w") as log, \
            RemoteBridge(preexec_fn=lambda: os.nice(NICE_OTHERS), log=log) as remote:
        yield remote.url


# the drives' communication watchdog (0x2020) for the test: 8 cycles, 160 ms without SYNC at the
# 20 ms cycle, as a commissioning engineer would set it for a soft real-time master; a busy machine
# stalls a Python master or the bridge for 60-150 ms now and then
LOSS_CYCLES = "8"


def drives(args, **kwargs) -> subprocess.Popen:
    return subprocess.Popen(WAITER + ["hil", "drives", *DRIVES_PRIORITY, "--loss-cycles", LOSS_CYCLES, *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, **kwargs)


def run_master(interface: str, channel: str, out: Path, cycle_ms: float = TEST_CYCLE_MS, timeout_s: float = 45.0):
    """The independent master: joint 1 0.1 rad out and back in 2 s, held 0.3 s, then SYNC stopped."""
    return subprocess.run([sys.executable, str(MASTER), channel, "csp", str(out), "--interface", interface,
                           "--cycle-ms", str(cycle_ms), "--move-s", "2", "--hold-s", "0.3",
                           "--follow-rad", str(FOLLOW_LIMIT_RAD), "--stop-sync"],
                          capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                          preexec_fn=lambda: os.nice(NICE_OTHERS))


def check_cross_process(tmp_path, interface: str, channel: str, drives_args) -> None:
    out = tmp_path / "drives"
    proc = drives(drives_args + ["--seconds", "12", "--out", str(out), "--no-plots"])
    try:
        master = run_master(interface, channel, tmp_path / "master.json")
        stdout, stderr = proc.communicate(timeout=40)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    report = json.loads((tmp_path / "master.json").read_text())
    assert master.returncode == 0 and report["ok"], (report, master.stderr[-2000:], stderr[-2000:])
    assert max(report["max_error_rad"].values()) <= FOLLOW_LIMIT_RAD
    assert "Traceback" not in stderr
    summary = json.loads((out / "hil.json").read_text())
    # losing SYNC is a communication fault of every drive: EMCY 0x8250, and the run is judged failed
    assert proc.returncode == 1, (proc.returncode, stderr)
    sync_lost = {f["node_id"] for f in summary["drive_faults"] if f["code"] == "0x8250"}
    assert sync_lost == set(NODES), summary["drive_faults"]
    # SYNCs in a burst (a descheduled master or bridge) come after their setpoints: jitter, which the
    # drives ride out (no 0x8700, "sync controller", which a duplicate would raise), no other fault
    assert {f["code"] for f in summary["drive_faults"]} == {"0x8250"}, summary["drive_faults"]
    # the cups' and torques' checks are judged too; on two busy cores SYNC jitter can fail them
    assert not summary["checks"]["drive_faults"]["ok"] and summary["checks"]["joint_limits"]["ok"]
    assert len(summary["max_cup_slip_m"]) == 4
    assert summary["frames"]["received"] > 1000 and summary["frames"]["frame_errors"] == 0
    timing = summary["jitter"]
    assert timing["steps"] == 30000 and timing["sync"]["count"] > 100
    for name in ("hil.log", "hil_trace.npz", "plant.urdf"):
        assert (out / name).is_file(), name
    text = (out / "hil.log").read_text().splitlines()
    assert any(" 080#" in line for line in text[:5000]) and any(" 181#" in line for line in text)


# --- tests ------------------------------------------------------------------------------------
def _one_line_error(proc_args, timeout_s=60):
    r = subprocess.run(WAITER + ["hil", "drives", *proc_args], capture_output=True, text=True, timeout=timeout_s,
                       cwd=ROOT)
    lines = [line for line in r.stderr.splitlines() if not line.startswith("pybullet build time")]
    return r.returncode, lines


def test_bad_bus_one_line(tmp_path):
    port = free_port()  # nothing listens there
    for args in (["--interface", "remote", "--channel", f"ws://127.0.0.1:{port}/"],
                 ["--interface", "socketcan", "--channel", "nosuchcan9"],
                 ["--interface", "nosuchinterface", "--channel", "x"],
                 ["--interface", "virtual", "--channel", "x"]):
        code, lines = _one_line_error(args + ["--seconds", "1", "--out", str(tmp_path / "o")])
        assert code == 2 and len(lines) == 1 and "error" in lines[0], (args, lines)
    assert not (tmp_path / "o" / "hil.json").exists()


def test_bridge_port_in_use_one_line(tmp_path):
    pytest.importorskip("can_remote")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        code, lines = _one_line_error(["--bridge", f"127.0.0.1:{s.getsockname()[1]}", "--seconds", "1",
                                       "--out", str(tmp_path / "o")])
    assert code == 2 and len(lines) == 1 and "cannot listen" in lines[0], lines


def test_garbage_and_sigint(tmp_path, bridge):
    """A master that sends garbage gets no traceback; Ctrl-C ends the run with 130, outputs whole."""
    import can

    out = tmp_path / "drives"
    proc = drives(["--interface", "remote", "--channel", bridge, "--out", str(out), "--no-plots"])
    try:
        with can.Bus(bridge, interface="remote") as bus:
            def answered(timeout_s: float) -> bool:  # the drives answer an SDO upload of 0x1000 (node 1)
                end = time.monotonic() + timeout_s
                while time.monotonic() < end:
                    bus.send(can.Message(arbitration_id=0x601, data=bytes([0x40, 0x00, 0x10, 0, 0, 0, 0, 0]),
                                         is_extended_id=False))
                    stop = time.monotonic() + 0.5
                    while time.monotonic() < stop:
                        msg = bus.recv(0.05)
                        if msg is not None and msg.arbitration_id == 0x581 and msg.data[0] == 0x43:
                            return True
                return False

            assert answered(30), "the drives never answered"
            import random

            rng = random.Random(0)
            for _ in range(3000):
                n = rng.randrange(9)
                bus.send(can.Message(arbitration_id=rng.choice([0x000, 0x080, 0x201, 0x301, 0x401, 0x601, 0x602,
                                                                0x606, rng.randrange(0x800)]),
                                     data=bytes(rng.randrange(256) for _ in range(n)), is_extended_id=False))
            assert answered(30), "the drives stopped answering after the garbage"  # all of it was read
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and "SIGINT" in stderr
    summary = json.loads((out / "hil.json").read_text())
    assert summary["stopped_by"] == "SIGINT" and summary["frames"]["received"] >= 3000
    assert (out / "hil.log").is_file() and (out / "hil_trace.npz").is_file()
    assert not list(out.glob(".*part*"))


def test_independent_master_through_bridge(tmp_path, bridge):
    check_cross_process(tmp_path, "remote", bridge, ["--interface", "remote", "--channel", bridge])


def _has_vcan0() -> bool:
    try:
        with socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW) as s:
            s.bind(("vcan0",))
        return True
    except (AttributeError, OSError):
        return False


@pytest.mark.skipif(not _has_vcan0(), reason="no SocketCAN vcan0 here (ip link add dev vcan0 type vcan)")
def test_independent_master_on_vcan0(tmp_path):
    check_cross_process(tmp_path, "socketcan", "vcan0", ["--interface", "socketcan", "--channel", "vcan0"])


# --- bounded memory ------------------------------------------------------------------------------
def test_trace_ring_keeps_whole_run_figures_exact():
    """The drives server's trace keeps only its last chunks, but what it folds away still counts:
    steps, saturated steps, torque ratio, joint extremes and cup maxima equal those of the whole
    run; the timing series' percentiles match numpy's to the 1 us bin."""
    from hil import loop

    rng = np.random.default_rng(0)
    n, chunk = 6, loop.CHUNK_STEPS
    tau_max = np.full(n, 10.0)
    tr = loop.Trace(n, 4, dt_s=4e-4, keep_s=chunk * 4e-4, tau_max_nm=tau_max)  # keeps two chunks at most
    total = int(3.5 * chunk)
    q = rng.normal(size=(total, n)).cumsum(axis=0) * 1e-3
    tau = rng.normal(scale=4.0, size=(total, n))
    for k in range(total):
        tr.step(k * 4e-4, q[k], q[k], tau[k])
        if k % 25 == 1:
            tr.cup(k * 4e-4, rng.random(4) * k * 1e-9, -rng.random(4) * 1e-6)
    kept = tr.arrays()
    assert tr.steps.dropped + len(kept["t_s"]) == total and len(kept["t_s"]) <= 2 * chunk
    assert np.array_equal(kept["q"], q[-len(kept["t_s"]):])
    f = tr.folded
    all_sat = int(np.count_nonzero((np.abs(tau) >= tau_max).any(axis=1)))
    kept_sat = int(np.count_nonzero((np.abs(kept["tau_nm"]) >= tau_max).any(axis=1)))
    assert f["saturated_steps"] + kept_sat == all_sat
    assert np.allclose(np.minimum(f["q_min"], kept["q"].min(axis=0)), q.min(axis=0))
    assert np.allclose(np.maximum(f["torque_ratio"], np.abs(kept["tau_nm"]).max(axis=0) / 10.0),
                       np.abs(tau).max(axis=0) / 10.0)
    assert tr.max_slip_m.max() > kept["cup_slip_m"][:1].max()
    series = loop.Series(1000)
    values = rng.exponential(scale=300e-6, size=5500)
    for v in values:
        series.append(v)
    st = series.stats()
    assert st["n"] == 5500 and abs(st["max_us"] - values.max() * 1e6) < 1e-6
    for q_, key in ((50, "p50_us"), (99, "p99_us")):
        assert abs(st[key] - np.percentile(values * 1e6, q_)) <= 1.5
    assert series.count_above(400e-6) == np.count_nonzero(np.floor(values * 1e6) > 400)


# --- the README's example master, verbatim ------------------------------------------------------
README_PORT = 54701  # the port the README's bridge and example use


def readme_example() -> str:
    """The python block of the README's "Testing your own master against the emulated arm"."""
    text = (ROOT / "README.md").read_text()
    section = text[text.index("## Testing your own master against the emulated arm"):]
    start = section.index("```python\n") + len("```python\n")
    return section[start:section.index("```", start)]


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def test_readme_example_runs_as_printed(tmp_path):
    """The README's canopen master, as printed, against ``waiter hil drives`` on the README's bridge
    (on its port when that is free; else the same code with another port): joint 1 moves 20 mrad,
    the drive is still enabled when it prints, and the drives process ends with exit 0."""
    pytest.importorskip("can_remote")
    code = readme_example()
    port = README_PORT if _port_free(README_PORT) else free_port()
    code = code.replace(f"ws://127.0.0.1:{README_PORT}/", f"ws://127.0.0.1:{port}/")
    bridge = RemoteBridge("waiter", port, preexec_fn=lambda: os.nice(NICE_OTHERS))
    try:
        url = bridge.url
        proc = drives(["--interface", "remote", "--channel", url, "--seconds", "14", "--out", str(tmp_path / "d"),
                       "--no-plots"])
        try:
            # the example assumes the drives are up: wait for node 1's SDO answer first
            import can

            with can.Bus(url, interface="remote") as bus:
                end = time.monotonic() + 30
                up = False
                while not up and time.monotonic() < end:
                    bus.send(can.Message(arbitration_id=0x601, data=bytes([0x40, 0, 0x10, 0, 0, 0, 0, 0]),
                                         is_extended_id=False))
                    stop = time.monotonic() + 0.5
                    while not up and time.monotonic() < stop:
                        msg = bus.recv(0.05)
                        up = msg is not None and msg.arbitration_id == 0x581
            assert up, "the drives never answered"
            r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=40, cwd=ROOT,
                               preexec_fn=lambda: os.nice(NICE_OTHERS))
        finally:
            stdout, stderr = _finish(proc)
    finally:
        bridge.close()
    assert r.returncode == 0, r.stderr[-2000:]
    words = r.stdout.split()
    assert words[0] == "moved" and words[2:] == ["rad;", "state", "OPERATION", "ENABLED"], r.stdout
    assert abs(float(words[1]) - 0.02) < 5e-4, r.stdout
    assert proc.returncode == 0, stderr[-2000:]
    summary = json.loads((tmp_path / "d" / "hil.json").read_text())
    assert summary["drive_faults"] == [] and summary["drives"][0]["state"] == "SWITCH ON DISABLED"


# --- our own master alone (waiter hil replay --no-emulators) against the drives process -------
@pytest.fixture(scope="module")
def gentle_plan_file(tmp_path_factory):
    """A slow rest-to-rest plan along the path (2 s), with its scenario: the cups stay put."""
    from waiter_env.scenario import load_scenario
    from waiter_env.trajectory import rest_to_rest_along_path

    scenario = load_scenario()
    plan = rest_to_rest_along_path(scenario.robot_model(), scenario.wrist_path(), 2.0, 0.05, 24, scenario.plant.dt_s)
    path = tmp_path_factory.mktemp("plan") / "gentle.npz"
    plan.bind(scenario).save(path)
    return path


def replay_no_emulators(plan: Path, url: str, out: Path, *extra) -> subprocess.CompletedProcess:
    """Our master at the test's cycle; heartbeats every 500 ms (a 1.25 s consumer timeout): on two
    busy cores the drives process can be a few hundred ms behind for a moment."""
    return subprocess.run(WAITER + ["hil", "replay", str(plan), "--no-emulators", "--interface", "remote",
                                    "--channel", url, "--cycle-ms", str(TEST_CYCLE_MS), "--heartbeat-ms", "500",
                                    "--loss-cycles", LOSS_CYCLES,
                                    "--out", str(out), *extra],
                          capture_output=True, text=True, timeout=60, cwd=ROOT, preexec_fn=lambda: os.nice(NICE_OTHERS))


def drives_at(tmp_path, url: str, plan: Path, seconds: float):
    """``waiter hil drives`` at the plan's start on the bridge at ``url``."""
    return drives(["--interface", "remote", "--channel", url, "--plan", str(plan), "--cycle-ms", str(TEST_CYCLE_MS),
                   "--seconds", str(seconds), "--out", str(tmp_path / "drives"), "--no-plots"])


def _finish(proc, timeout_s=40):
    try:
        return proc.communicate(timeout=timeout_s)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_replay_no_emulators_gentle_plan(tmp_path, gentle_plan_file, bridge):
    """Our master alone streams the plan to the drives process: both exit 0, the drives judge the cups."""
    proc = drives_at(tmp_path, bridge, gentle_plan_file, 16)
    try:
        master = replay_no_emulators(gentle_plan_file, bridge, tmp_path / "master")
    finally:
        stdout, stderr = _finish(proc)
    assert master.returncode == 0, (master.stdout[-1500:], master.stderr[-1500:])
    assert proc.returncode == 0, stderr[-2000:]
    assert "Traceback" not in master.stderr + stderr
    m = json.loads((tmp_path / "master" / "hil.json").read_text())
    assert m["mode"] == "no-emulators" and m["ok"] and m["stop"] is None and m["drive_faults"] == []
    assert m["cycles"] >= 2.0 / (TEST_CYCLE_MS * 1e-3) and m["master"]["states"] == ["SWITCH ON DISABLED"] * 6
    assert m["frames"]["received"] > 6 * m["cycles"]  # every drive's feedback came back
    d = json.loads((tmp_path / "drives" / "hil.json").read_text())
    assert len(d["max_cup_slip_m"]) == 4 and d["checks"]["cup_slip"]["ok"] and d["drive_faults"] == []
    # the drives followed the plan: where the arm ended is where the plan ends
    from waiter_env.trajectory import Trajectory

    q_end = np.load(tmp_path / "drives" / "hil_trace.npz")["q"][-1]
    assert np.abs(q_end - Trajectory.load(gentle_plan_file).q[-1]).max() < 2e-3
    log = (tmp_path / "master" / "hil.log").read_text().splitlines()
    assert any(" 080#" in line for line in log) and any(" 281#" in line for line in log)


def test_replay_no_emulators_drive_fault(tmp_path, gentle_plan_file, bridge):
    """Drive 3 loses its setpoints (RPDO2 dropped by the master's fault injector): it reacts (EMCY
    0x8250, quick stop), the master quick-stops every axis; exit 1 on both sides."""
    proc = drives_at(tmp_path, bridge, gentle_plan_file, 16)
    try:
        master = replay_no_emulators(gentle_plan_file, bridge, tmp_path / "master", "--fault", "drop:0x303:0.5-0.9")
    finally:
        stdout, stderr = _finish(proc)
    assert master.returncode == 1 and proc.returncode == 1, (master.stderr[-1500:], stderr[-1500:])
    assert "Traceback" not in master.stderr + stderr
    m = json.loads((tmp_path / "master" / "hil.json").read_text())
    assert m["stop"] is not None and m["stop"]["node_id"] == 3, m["stop"]
    assert "0x8250" in {e["code"] for e in m["drive_faults"]} and "quick-stopped every axis" in m["error"]
    d = json.loads((tmp_path / "drives" / "hil.json").read_text())
    assert {f["node_id"] for f in d["drive_faults"]} == {3} and not d["checks"]["drive_faults"]["ok"]
    # every axis left OPERATION ENABLED: each drive logged its quick stop
    stopped = {e["node_id"] for e in d["drive_events"] if "QUICK STOP ACTIVE" in e.get("what", "")
               or "quick stop" in e.get("what", "")}
    assert stopped == set(NODES), d["drive_events"]


def test_replay_no_emulators_bad_bus_one_line(tmp_path, gentle_plan_file):
    port = free_port()
    for args in (["--interface", "remote", "--channel", f"ws://127.0.0.1:{port}/"],
                 ["--interface", "socketcan", "--channel", "nosuchcan9"],
                 ["--interface", "nosuchinterface", "--channel", "x"],
                 ["--interface", "virtual", "--channel", "x"],
                 ["--interface", "remote", "--channel", f"ws://127.0.0.1:{port}/", "--fault", "drive:2@0.5"]):
        r = subprocess.run(WAITER + ["hil", "replay", str(gentle_plan_file), "--no-emulators", *args,
                                     "--out", str(tmp_path / "o")], capture_output=True, text=True, timeout=60,
                           cwd=ROOT)
        lines = [line for line in r.stderr.splitlines() if not line.startswith("pybullet build time")]
        assert r.returncode == 2 and len(lines) == 1 and "error" in lines[0], (args, r.stderr)
    assert not (tmp_path / "o" / "hil.json").exists()

