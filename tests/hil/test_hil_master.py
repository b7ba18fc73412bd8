"""The master reacts to every drive (issue 15, items 1-6): each fault class ends with all six
drives out of OPERATION ENABLED within one bus cycle of the first reaction, exit 1, and hil.json
naming the cause."""
import json
import math
import subprocess
import sys

import can
import pytest

from hil.faults import FaultSpecError, parse_fault_specs
from hil.replay import replay_log, replay_plan
from hil.runner import NODE_IDS, HilConfig
from support import gentle_plan


@pytest.fixture(scope="module")
def plan(scenario, model):
    return gentle_plan(scenario, model, t_e=0.3, ds=0.008, n=8)


def replay(scenario, plan, out, specs, settle_s=0.06):
    config = HilConfig(faults=parse_fault_specs(specs), settle_s=settle_s)
    return replay_plan(scenario, plan, out, config, progress=False, plots=False).summary


def left_enabled(summary) -> dict:
    """node id -> when that drive first left OPERATION ENABLED (from hil.json's drive events)."""
    out = {}
    for e in summary["drive_events"]:
        if e["what"].startswith("OPERATION ENABLED ->") and e["node_id"] not in out:
            out[e["node_id"]] = e["t_s"]
    return out


# one spec per fault class of --fault, each one a drive (or the master's controller) reacts to
FAULT_CLASSES = {
    "drop": (["drop:0x301,0x401:0.1-0.11"], 1, "EMCY 0x8250"),  # drive 1 loses its setpoints: quick stop
    "delay": (["delay:0x302,0x402:0.1-0.2:4"], 2, "EMCY 0x8250"),  # four cycles late: three missed
    "duplicate": (["duplicate:0x080:0.1-0.1"], None, "EMCY"),  # every drive sees a SYNC twice
    "corrupt": (["corrupt:0x305:0.1-0.12:31"], 5, "EMCY 0x8612"),  # target sign flipped: refused, 0x607D
    "corrupt-length": (["corrupt-length:0x306,0x406:0.1-0.11"], 6, "EMCY 0x8250"),
    "drive": (["drive:3@0.1"], 3, "EMCY"),
    "bus-off": (["bus-off@0.1"], None, "bus-off"),
}


@pytest.mark.parametrize("kind", list(FAULT_CLASSES))
def test_every_fault_class_stops_all_six_drives_within_one_cycle(scenario, plan, tmp_path, kind):
    specs, node, what = FAULT_CLASSES[kind]
    s = replay(scenario, plan, tmp_path, specs)
    cycle = s["bus"]["cycle_s"]
    left = left_enabled(s)
    assert set(left) == set(NODE_IDS), left  # every drive left OPERATION ENABLED
    first = min(left.values())
    assert 0.1 - 1e-9 <= first <= 0.1 + 4 * cycle
    assert max(left.values()) - first <= cycle + 1e-9, left
    # the run is failed, and hil.json names the cause: which drive, what, when
    on_disk = json.loads((tmp_path / "hil.json").read_text())
    assert on_disk["ok"] is False and on_disk["checks"]["error"]["ok"] is False
    stop = on_disk["stop"]
    assert what in stop["what"] and 0.1 - 1e-9 <= stop["t_s"] <= first + cycle + 1e-9
    if node is not None:
        assert stop["node_id"] == node
    assert on_disk["error"] == (f"{stop['what']} at {stop['t_s']:.4f} s: the master quick-stopped every axis "
                                f"at {stop['t_stop_s']:.4f} s")
    # the log and the trace go on after the event (to the plan's end and the settling)
    assert on_disk["t_s"] >= plan.t_e + 0.05
    log = list(can.LogReader(str(tmp_path / "hil.log")))
    assert log[-1].timestamp - on_disk["bus"]["log_t0_s"] > stop["t_s"] + 0.1


def test_a_quick_stopped_drive_stops_the_others_in_the_same_cycle(scenario, plan, tmp_path):
    """Item 1: drive 1 quick-stops on its own (RPDO timeout, EMCY 0x8250); the others follow at
    the SYNC where the master learns of it; nothing stays enabled, and the run fails."""
    s = replay(scenario, plan, tmp_path, ["drop:0x301,0x401:0.1-0.11"])
    left = left_enabled(s)
    assert left[1] == pytest.approx(0.112) and all(t == pytest.approx(0.112) for t in left.values())
    assert s["stop"]["code"] == "0x8250" and [c["node_id"] for c in s["stop"]["causes"]][:1] == [1]
    assert all(d["state"] != "OPERATION ENABLED" for d in s["drives"])


def test_fault_reaction_active_and_the_emcy_count_not_the_final_fault(scenario, plan, tmp_path):
    """Item 2: the master reacts to the EMCY and FAULT REACTION ACTIVE at the next SYNC, not when
    the fault reaction's ramp ends in FAULT (the following error: 0x605E = 2 ramps first)."""
    s = replay(scenario, plan, tmp_path, ["corrupt:0x305:0.1-0.12:20"])  # the target 1.05 rad off
    events = [e for e in s["drive_events"] if e["node_id"] == 5]
    reaction = next(e["t_s"] for e in events if e["what"].endswith("-> FAULT REACTION ACTIVE"))
    fault = next(e["t_s"] for e in events if e["what"].endswith("-> FAULT"))
    assert s["stop"]["t_stop_s"] - reaction <= s["bus"]["cycle_s"] + 1e-9 < fault - reaction
    whats = [c["what"] for c in s["stop"]["causes"]]
    assert whats[0].startswith("drive 5: EMCY 0x8611") and "drive 5: statusword 0x" in " ".join(whats)
    assert any(c.get("state") == "FAULT REACTION ACTIVE" for c in s["stop"]["causes"])


def test_a_failed_enable_leaves_no_drive_enabled_and_polls_nothing(scenario, plan, tmp_path):
    """Item 3: drive 5's statusword TPDO never arrives: enabling stops there with one SDO read
    of 0x6041, drives 1-4 are disabled again, the run fails naming drive 5."""
    s = replay(scenario, plan, tmp_path, ["drop:0x185"])
    assert s["ok"] is False and "drive 5" in s["error"] and "TPDO 0x185" in s["error"]
    assert all(d["state"] == "SWITCH ON DISABLED" for d in s["drives"])
    log = list(can.LogReader(str(tmp_path / "hil.log")))
    reads = [m for m in log if m.arbitration_id == 0x605 and bytes(m.data[:4]) == b"\x40\x41\x60\x00"]
    assert len(reads) == 1


def test_cli_exit_codes_fault_runs_and_bad_specs(scenario, model, tmp_path):
    """Items 4 and 5: a fault run exits 1 naming the failed check; a spec naming no drive on the
    bus is one line, exit 2, no traceback and nothing written."""
    plan = gentle_plan(scenario, model, t_e=0.2, ds=0.005, n=8).bind(scenario)
    plan.save(tmp_path / "plan.npz")
    cmd = [sys.executable, "-m", "waiter_cli", "hil", "replay", str(tmp_path / "plan.npz"), "--settle-s", "0.2"]
    run = subprocess.run(cmd + ["--out", str(tmp_path / "off"), "--fault", "bus-off@0.05"],
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 1, run.stderr
    assert "check failed: error: the master's CAN controller is bus-off" in run.stderr
    bad = subprocess.run(cmd + ["--out", str(tmp_path / "bad"), "--fault", "drive:9@0.5"],
                         capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    lines = [ln for ln in bad.stderr.strip().splitlines() if not ln.startswith("pybullet build time")]
    assert len(lines) == 1 and "no drive 9" in lines[0]
    assert not (tmp_path / "bad").exists()
    # replay-log judges its outcome too: the bus-off log starves the drives of SYNC (EMCY 0x8250)
    again = subprocess.run([sys.executable, "-m", "waiter_cli", "hil", "replay-log", str(tmp_path / "off" / "hil.log"),
                            "--out", str(tmp_path / "again")], capture_output=True, text=True, timeout=300)
    assert again.returncode == 1 and "check failed: drive_faults" in again.stderr


def test_fault_specs_naming_what_is_not_there_are_refused():
    for spec, match in (("drive:9@0.5", "no drive 9"), ("drop:0x901", "11-bit"), ("drop:0x301:0.6-0.5", "empty"),
                        ("bus-off@0.5-0.4", "before its end")):
        with pytest.raises(FaultSpecError, match=match):
            parse_fault_specs([spec]).check(NODE_IDS)


def test_bus_off_error_frames_counters_and_recovery(scenario, plan, tmp_path):
    """Item 6: from 0.1 s to 0.15 s the master's frames fail: 32 error frames (TEC +8 each, error
    passive at 128, bus-off above 255; the drives' REC +1 each), silence, the restart after
    100 ms and 128 x 11 recessive bits, and the master back on the bus (0x8140 recorded)."""
    s = replay(scenario, plan, tmp_path, ["bus-off@0.1-0.15"], settle_s=0.1)
    ctl = s["bus"]["controllers"]
    assert ctl["master"]["bus_off_count"] == 1 and ctl["master"]["state"] == "ERROR ACTIVE"
    assert ctl["master"]["tec"] == 0 and ctl["drives"]["error_frames"] == 32
    steps = [e["what"] for e in s["bus"]["events"] if e["side"] == "master"]
    assert steps[:2] == ["ERROR ACTIVE -> ERROR PASSIVE (TEC 128)", "ERROR PASSIVE -> BUS OFF (TEC 256)"]
    recovered = [e for e in s["bus"]["events"] if "recovered" in e["what"]]
    assert recovered and recovered[0]["t_s"] == pytest.approx(0.1 + 0.1 + 128 * 11e-6, abs=4e-4)
    assert any(e.get("code") == "0x8140" for e in s["master"]["events"])
    log = list(can.LogReader(str(tmp_path / "hil.log")))
    errors = [m for m in log if m.is_error_frame]
    assert len(errors) == 32 == s["frames"]["error_frames"]
    t0 = s["bus"]["log_t0_s"]
    syncs_after = [m for m in log if m.arbitration_id == 0x080 and m.timestamp - t0 > recovered[0]["t_s"]]
    assert syncs_after  # SYNC is back after the recovery
    # the drives stopped on their own (SYNC lost, EMCY 0x8250), all six at once
    left = left_enabled(s)
    assert len(set(left.values())) == 1 and set(left) == set(NODE_IDS)


def test_a_bus_off_that_persists_goes_bus_off_again_after_each_restart(scenario, plan, tmp_path):
    s = replay(scenario, plan, tmp_path, ["bus-off@0.1"], settle_s=0.1)
    master = s["bus"]["controllers"]["master"]
    assert master["state"] == "BUS OFF" and master["bus_off_count"] >= 2
    assert s["frames"]["error_frames"] == 32 * master["bus_off_count"]
    assert not math.isnan(s["t_s"]) and s["ok"] is False


def test_replay_log_of_a_clean_run_passes(scenario, model, tmp_path):
    plan = gentle_plan(scenario, model, t_e=0.3, ds=0.005, n=8).bind(scenario)  # the cups stick
    s = replay(scenario, plan, tmp_path / "a", [])
    assert s["ok"] and s["stop"] is None and s["error"] is None
    again = replay_log(scenario, tmp_path / "a" / "hil.log", tmp_path / "b", plan=plan, progress=False)
    assert again.summary["ok"], again.summary["checks"]
