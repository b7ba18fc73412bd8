"""Logs, load and replay (issue 15, items 13-17): can-utils read our candump log, heartbeats are
staggered and counted, replay-log writes the replay's trace, --bitrate reaches can.Bus, and the
bus layer uses python-can's public API only."""
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import can
import numpy as np
import pytest

from hil.bus import BusConfig, bus_kwargs, open_bus
from hil.busload import DEFAULT_CYCLE_S, BusTiming, bus_load, check_bus_load
from hil.master import cyclic_frame_bytes
from hil.replay import replay_log, replay_plan
from hil.runner import HilConfig
from support import gentle_plan

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def run(scenario, model, tmp_path_factory):
    """One clean replay with the cups (the plan's tau_ff carries them) and its folder."""
    out = tmp_path_factory.mktemp("hil")
    plan = gentle_plan(scenario, model, t_e=0.3, ds=0.005, n=8).bind(scenario)
    result = replay_plan(scenario, plan, out, HilConfig(settle_s=0.06), progress=False, plots=False)
    return plan, result, out


def test_candump_log_has_absolute_bus_times_and_the_masters_direction(run):
    """Item 13: absolute epoch seconds advancing with the bus, distinct within a cycle, at least a
    frame's wire time apart; Tx for the master's frames, Rx for the drives'."""
    _, result, out = run
    lines = (out / "hil.log").read_text().splitlines()
    stamps = [float(re.match(r"\((\d+\.\d+)\)", ln).group(1)) for ln in lines]
    assert stamps[0] > 1.6e9  # absolute
    gaps = np.diff(stamps)
    assert gaps.min() >= 47e-6 - 1.5e-6  # strictly increasing: SYNC, 47 bits at 1 Mbit/s, is the shortest
    t0 = result.summary["bus"]["log_t0_s"]
    syncs = [s - t0 for s, ln in zip(stamps, lines) if " 080#" in ln]
    assert syncs[0] == pytest.approx(47e-6, abs=1.5e-6)  # run time 0 + the SYNC's own wire time
    # one SYNC per cycle; one may wait for a heartbeat that took the wire at the cycle's start (55 us)
    assert np.all(np.abs(np.diff(syncs) - DEFAULT_CYCLE_S) < 56e-6)
    assert np.mean(np.diff(syncs)) == pytest.approx(DEFAULT_CYCLE_S, abs=1e-6)
    for ln in lines:
        cob = int(ln.split()[2].split("#")[0], 16)
        from_master = cob in (0x000, 0x080) or 0x200 <= cob < 0x580 and cob & 0x780 in (0x200, 0x300, 0x400, 0x500) \
            or 0x600 <= cob < 0x680
        assert ln.endswith(" T" if from_master else " R"), ln


@pytest.mark.skipif(shutil.which("log2asc") is None or shutil.which("asc2log") is None,
                    reason="can-utils (log2asc, asc2log) not installed")
def test_can_utils_log2asc_and_asc2log_round_trip_hil_log(run, tmp_path):
    """can-utils read hil.log: log2asc's header date is the first frame's (absolute time), its
    times are monotonic from 0 with one header, directions kept; asc2log gives the same frames
    back with the same spacing."""
    _, _, out = run
    log = out / "hil.log"
    asc, back = tmp_path / "hil.asc", tmp_path / "back.log"
    subprocess.run(["log2asc", "-I", str(log), "-O", str(asc), "can0"], check=True, timeout=60)
    text = asc.read_text().splitlines()
    assert text[0].startswith("date ") and sum(ln.startswith("date ") for ln in text) == 1
    original = list(can.LogReader(str(log)))
    import datetime
    first = datetime.datetime.fromtimestamp(original[0].timestamp, datetime.timezone.utc)
    assert str(first.year) in text[0] and first.strftime("%b") in text[0]
    rows = [ln.split() for ln in text if re.match(r"\s*\d+\.\d+ 1 ", ln)]
    times = np.array([float(r[0]) for r in rows])
    assert len(rows) == len(original) and times[0] == 0.0 and np.all(np.diff(times) > 0)
    assert [r[3] for r in rows] == ["Rx" if m.is_rx else "Tx" for m in original]
    subprocess.run(["asc2log", "-I", str(asc), "-O", str(back)], check=True, timeout=60, capture_output=True)
    again = list(can.LogReader(str(back)))
    assert [(m.arbitration_id, bytes(m.data), m.is_rx) for m in again] == \
        [(m.arbitration_id, bytes(m.data), m.is_rx) for m in original]
    t_a = np.array([m.timestamp for m in again])
    t_o = np.array([m.timestamp for m in original])
    assert np.all(np.diff(t_a) > 0) and t_a[0] > 1e9
    assert np.allclose(t_a - t_a[0], t_o - t_o[0], atol=2e-6)


def test_asc_header_date_is_the_measurement_start(scenario, model, tmp_path):
    plan = gentle_plan(scenario, model, t_e=0.1, ds=0.002, n=8)
    replay_plan(scenario, plan, tmp_path, HilConfig(settle_s=0.0), can_log=str(tmp_path / "bus.asc"),
                progress=False, plots=False)
    lines = (tmp_path / "bus.asc").read_text().splitlines()
    block = next(ln for ln in lines if ln.startswith("Begin Triggerblock "))
    assert lines[0] == "date " + block[len("Begin Triggerblock "):]
    assert block.split()[-1] == str(__import__("datetime").date.today().year)


def test_heartbeats_are_staggered_and_counted_and_the_default_cycle_does_not_warn(run):
    """Item 14: six heartbeats every 100 ms, one bus cycle apart (never two in a cycle); the fit
    check counts the worst cycle's heartbeat (1885 + 65 us at 1 Mbit/s); the default 4 ms cycle
    is 49 % and does not warn; the CLI's acyclic_load is hil.json's."""
    _, result, out = run
    t0 = result.summary["bus"]["log_t0_s"]
    beats = [(m.timestamp - t0, m.arbitration_id) for m in can.LogReader(str(out / "hil.log"))
             if 0x701 <= m.arbitration_id <= 0x706 and m.timestamp > t0]
    cycles = [int(t // DEFAULT_CYCLE_S) for t, _ in beats]
    assert len(beats) >= 6 and len(set(cycles)) == len(cycles)
    load = result.summary["bus"]["load"]
    assert load["acyclic_frames_per_cycle"] == 1 and load["busy_worst_s"] == pytest.approx(1950e-6)
    assert load["load_worst"] == pytest.approx(0.4875) and load["acyclic_load"] == pytest.approx(6 * 65e-6 / 0.1)
    assert not result.summary["bus_load_warning"]
    cli = subprocess.run([sys.executable, "-m", "waiter_cli", "hil", "busload"], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert cli.returncode == 0 and "warning" not in cli.stderr
    printed = json.loads(cli.stdout.strip().splitlines()[-1])
    assert printed["acyclic_load"] == pytest.approx(load["acyclic_load"])
    assert printed["load_worst"] == pytest.approx(load["load_worst"])
    # 2.8 ms is the shortest cycle that does not warn; 2 ms with the heartbeat is 97.5 %
    assert check_bus_load(bus_load(cyclic_frame_bytes(6), 2.8e-3, heartbeats=6)).load_worst < 0.70
    with pytest.warns(UserWarning, match="bus load 98%"):
        check_bus_load(bus_load(cyclic_frame_bytes(6), 2e-3, BusTiming(), heartbeats=6))


def test_replay_log_writes_the_replays_trace_and_the_maximum_slip(scenario, run, tmp_path):
    """Item 15: statusword, position actual, q_ref and cup slip as replay writes them, equal;
    max_cup_slip_m is the maximum over the run (not the final slip)."""
    plan, result, out = run
    again = replay_log(scenario, out / "hil.log", tmp_path, plan=plan, progress=False)
    for key in ("q", "qd", "tau_nm", "statusword", "position_actual", "q_ref", "cup_slip_m", "cup_t_s", "cycle_t_s"):
        assert again.trace[key].shape == result.trace[key].shape and len(again.trace[key]), key
        assert np.array_equal(again.trace[key], result.trace[key]), key
    slip = again.trace["cup_slip_m"]
    final = np.array(again.summary["final_cup_slip_m"])
    assert again.summary["max_cup_slip_m"] == pytest.approx(np.maximum(slip.max(axis=0), final).tolist())
    assert np.all(np.array(again.summary["max_cup_slip_m"]) >= final)
    assert again.summary["max_tracking_error_rad"] == result.summary["max_tracking_error_rad"]
    # without the plan, q_ref is the log's latched target positions (1 urad steps), one cycle on
    bare = replay_log(scenario, out / "hil.log", tmp_path / "bare", progress=False)
    assert bare.trace["q_ref"].shape == result.trace["q_ref"].shape
    assert np.abs(bare.trace["q_ref"][200:] - result.trace["q_ref"][200:]).max() < 1e-5


def test_bitrate_reaches_can_bus_and_python_can_config_is_honoured(monkeypatch):
    """Item 16: the bit rate is a can.Bus argument (python-can's own virtual interface accepts and
    opens with it); with no interface, CAN_INTERFACE/CAN_CHANNEL/CAN_BITRATE are used."""
    config = BusConfig(interface="virtual", channel="waiter-test-bitrate", timing=BusTiming(500_000))
    assert bus_kwargs(config, config.channel) == {"interface": "virtual", "channel": "waiter-test-bitrate",
                                                  "bitrate": 500_000}
    fd = BusConfig(interface="virtual", channel="x", timing=BusTiming(1e6, True, 4e6))
    assert bus_kwargs(fd, "x")["data_bitrate"] == 4_000_000 and bus_kwargs(fd, "x")["fd"] is True
    bus = open_bus(config, config.channel)
    bus.shutdown()
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(can, "rc", {})
    monkeypatch.setattr(can.util, "CONFIG_FILES", [])
    assert BusConfig.from_python_can().simulated  # nothing configured: the simulated wire
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "can7")
    monkeypatch.setenv("CAN_BITRATE", "250000")
    got = BusConfig.from_python_can()
    assert (got.interface, got.channel, got.timing.bitrate_bit_s) == ("socketcan", "can7", 250_000)
    assert BusConfig.from_python_can(bitrate_bit_s=125_000).timing.bitrate_bit_s == 125_000  # --bitrate wins
    assert BusConfig.from_python_can("virtual").simulated  # an explicit interface wins


def test_bus_layer_uses_public_python_can_only_and_runs_on_python_cans_virtual_bus(scenario, model):
    """Item 17: no private python-can internals; the same run through python-can's own virtual
    interface (can.Bus, send/recv) gives the trace of the simulated wire; python-can is a range."""
    source = (ROOT / "hil" / "bus.py").read_text()
    for private in ("channels_lock", "can.interfaces.virtual", "VirtualBus", ".queue", "_check_if_open"):
        assert private not in source, private
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert re.search(r'"python-can>=4\.\d+(\.\d+)?,<5"', pyproject)
    from rigs import make_rig
    plan = gentle_plan(scenario, model, t_e=0.1, ds=0.002, n=8)
    traces = []
    for bus in (BusConfig(), BusConfig(interface="virtual", channel="waiter-test-public-api")):
        rig = make_rig(scenario, plan.q[0], HilConfig(bus=bus, settle_s=0.02))
        rig.run_plan(plan)
        assert rig.master.error is None and rig.link.stats.on_wire > 500
        traces.append(rig.trace.arrays()["q"])
        rig.close()
    assert np.array_equal(*traces)


def test_the_interpolation_period_0x60c2_is_the_bus_cycle_exactly():
    """0x60C2 as mantissa x 10^exponent: 2.8 ms is 28 x 10^-4, not 3 x 10^-3 (which made the drives
    interpolate over the wrong period)."""
    from hil.master import interpolation_period
    assert interpolation_period(4e-3) == (4, -3) and interpolation_period(2.8e-3) == (28, -4)
    assert interpolation_period(0.4e-3) == (4, -4)
