"""Replay: a plan streamed over the bus to the drives, or a recorded CAN log fed to the drives.

``replay_plan`` writes ``hil_trace.npz`` (the trace), ``hil.json`` (the run summary: the keys
of ``run.json`` plus bus load, frame counts, drive faults and events) and the CAN log (candump
``.log`` by default, ``.asc``/``.blf`` by suffix). Everything is written, whole and atomically,
also when the run ends in a fault or an exception: the log and the trace up to that point. Then
it draws ``hil_tracking.png`` and ``hil_drive_states.png`` (``hil.plots``; about half a second).

``replay_log`` reads a log with ``can.LogReader`` (paced: through ``can.MessageSync``), feeds the
frames the master sent (everything but the drives' own TPDOs, SDO responses, EMCY and
heartbeats) to freshly powered drives on a fresh plant, and steps the plant up to each frame's
time. Plant time 0 is the first SYNC; what came before it (NMT, SDO, enabling) is fed at time 0.
Frames sent back to back (a burst on the wire: SYNC, the feedback, the setpoints) count from the
start of their burst, which is when their sender queued them. It writes the same trace as
``replay_plan`` (statusword and position actual per cycle, q_ref per step: the plan's if given,
else the log's latched target positions, cup slip) and judges the outcome with the same checks.
In lock-step a log of ``replay_plan`` reproduces its trace exactly.
"""
from __future__ import annotations

import sys
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
from tqdm import tqdm

from waiter_env.atomic import write_json, write_npz
from waiter_env.checks import outcome_checks
from waiter_env.errors import WaiterError

from .busload import BusLoadWarning
from .bus import can_log_path
from .loop import cycle_jitter_stats, jitter_stats
from .runner import NODE_IDS, HilConfig, HilRig
from .safety import check_plan

DRIVE_SERVICES = (0x080, 0x180, 0x280, 0x380, 0x480, 0x580, 0x700)


class ReplayError(WaiterError, ValueError):
    """A log that cannot be read or replayed."""


@dataclass
class ReplayResult:
    """Paths written and the summary."""

    out_dir: Path
    summary: dict
    trace: dict


def from_drive(can_id: int, node_ids=NODE_IDS) -> bool:
    """The frame is one a drive sends (TPDO, SDO response, EMCY, heartbeat)."""
    node = can_id & 0x7F
    return node in node_ids and (can_id & 0x780) in DRIVE_SERVICES


def run_figures(trace: dict, tau_max_nm, t_e_s: float | None, final_slip_m, wall_s: float) -> dict:
    """The keys of ``waiter run``'s run.json (waiter_env.run.execute.RunTrace.summary), from a HIL trace."""
    tau, n = trace["tau_nm"], len(trace["q"])
    slip = trace["cup_slip_m"]
    out = {"t_e_s": t_e_s, "steps": int(n), "wall_s": wall_s,
           "max_cup_slip_m": (np.maximum(np.max(slip, axis=0), final_slip_m) if len(slip)
                              else np.asarray(final_slip_m)).tolist(),
           "final_cup_slip_m": np.asarray(final_slip_m).tolist()}
    sink = trace.get("cup_sink_m", [])
    if len(sink):
        out["max_cup_sink_m"] = np.max(np.abs(sink), axis=0).tolist()
    if n:
        sat = np.abs(tau) >= np.asarray(tau_max_nm)
        ratio = np.abs(tau).max(axis=0) / np.asarray(tau_max_nm, float)
        out.update(saturated_steps=int(np.count_nonzero(sat.any(axis=1))), max_torque_ratio=ratio.tolist(),
                   torque_within_limit=bool(np.all(ratio < 1.0)))
    if len(trace["q_ref"]):
        err = trace["q_ref"] - trace["q"][: len(trace["q_ref"])]
        moving = trace["t_s"][: len(err)] <= (t_e_s if t_e_s is not None else np.inf) + 1e-12
        out.update(max_tracking_error_rad=np.abs(err).max(axis=0).tolist(),
                   max_tracking_error_in_motion_rad=np.abs(err[moving]).max(axis=0).tolist(),
                   rms_tracking_error_rad=np.sqrt((err**2).mean(axis=0)).tolist())
    return out


def summarize(rig: HilRig, trace: dict, wall_s: float, extra: dict) -> dict:
    """The hil.json content: run.json's keys, then the bus and the drives."""
    plant = rig.plant
    has_cups = plant.cups.count > 0
    out = {
        **run_figures(trace, plant.tau_max_nm, extra.pop("t_e_s", None),
                      plant.cup_slip_m() if has_cups else np.zeros(0), wall_s),
        **extra,
        "backend": "hil",
        "t_s": float(plant.steps * rig.dt_s),
        "rtf": float(plant.steps * rig.dt_s / wall_s) if wall_s > 0 else None,
        "cup_fell": plant.cup_fell().tolist() if has_cups else [],
        "bus": {"interface": rig.config.bus.interface, "channel": rig.link.channel,
                "cycle_s": rig.config.bus.cycle_s, "fd": rig.config.bus.timing.fd,
                "bitrate_bit_s": rig.config.bus.timing.bitrate_bit_s, "load": rig.load.as_dict(),
                "log_t0_s": rig.link.run_t0_s, "controllers": {k: c.as_dict() for k, c in rig.link.controllers.items()},
                "events": rig.link.events},
        "frames": rig.link.stats.as_dict(),
        "drives": [d.status() for d in rig.station.drives],
        "drive_faults": [e.as_dict() for e in rig.station.events() if e.code],
        "drive_events": [e.as_dict() for e in rig.station.events()],
        "faults_injected": rig.faults.record.counts() if rig.faults is not None else {},
        "fault_config": rig.config.faults.as_dict(),
        "bus_off_at_s": rig.bus_off_at_s,
        "mode": "paced" if rig.config.paced else "lockstep",
    }
    if rig.master is not None:
        out["master"] = {"states": rig.master.states() if "master" not in rig.link.bus_off else None,
                         "emcy": rig.master.emcy, "events": rig.master.events,
                         "heartbeats": rig.master.heartbeats.tolist(), "syncs": rig.master.sync_count}
        out["stop"] = rig.master.stop
    if rig.config.paced:
        out["jitter"] = {**jitter_stats(rig.jitter_s), "missed_deadlines": rig.overruns,
                         "cycle_to_cycle": cycle_jitter_stats(rig.cycle_starts_s, rig.config.bus.cycle_s)}
    return out


def write_outputs(rig: HilRig, out_dir: Path, log_path: Path, summary: dict) -> dict:
    trace = rig.trace.arrays()
    write_npz(out_dir / "hil_trace.npz", **trace)
    rig.link.write_log(log_path)
    summary["can_log"] = str(log_path)
    summary["plant_urdf"] = str(rig.plant.scenario.write_plant_urdf(out_dir))
    summary["truth"] = rig.plant.scenario.truth_report()
    write_json(out_dir / "hil.json", summary)
    return trace


def replay_plan(scenario, plan, out_dir, config: HilConfig = HilConfig(), can_log: str | None = None,
                plan_path: str | None = None, gains=None, progress: bool = True,
                extra: dict | None = None, plots: bool = True,
                compare_run: str | Path | None = None) -> ReplayResult:
    """Stream ``plan`` over the bus on the world ``scenario``; write the trace, hil.json (with
    ``extra`` and the outcome's ``checks``) and the CAN log to ``out_dir``, then (``plots``) the
    figures of ``hil.plots``: hil_tracking.png, against the run ``waiter run`` wrote to the folder
    ``compare_run`` if given, and hil_drive_states.png."""
    out_dir = Path(out_dir)
    log_path = can_log_path(can_log, out_dir)
    if compare_run is not None:
        missing = [name for name in ("run_trace.npz", "run.json") if not (Path(compare_run) / name).is_file()]
        if missing:
            raise ReplayError(f"--compare-run {compare_run}: no {' or '.join(missing)} there (a `waiter run` folder)")
    model = scenario.robot_model(friction=False)
    rig, cycles, warned = _checked_rig(plan, scenario, config, lambda: HilRig(scenario, config, plan.q[0], gains=gains))
    t0 = time.perf_counter()
    error = None
    try:
        with tqdm(total=cycles, desc="hil replay", unit="cycle", mininterval=0.5, disable=not progress) as bar:
            try:
                rig.run_plan(plan, bar)
            except WaiterError as exc:
                error = str(exc)
        error = error or rig.master.error
        extra = {"plan": plan_path, "t_e_s": plan.t_e, "error": error,
                 "bus_load_warning": warned, **(extra or {})}
        summary = summarize(rig, rig.trace.arrays(), time.perf_counter() - t0, extra)
        arrays = rig.trace.arrays()
        summary["checks"] = outcome_checks(summary["max_cup_slip_m"], summary["cup_fell"], arrays["q"],
                                           model.q_min_rad, model.q_max_rad, summary.get("saturated_steps", 0),
                                           drive_faults=len(summary["drive_faults"]), error=error, qd=arrays["qd"],
                                           qd_max_rad_s=scenario.limits.qd_max_rad_s)
        summary["ok"] = all(c["ok"] for c in summary["checks"].values())
        trace = write_outputs(rig, out_dir, log_path, summary)
    finally:
        rig.close()
    if plots:
        from .plots import plot_replay

        plot_replay(trace, out_dir, plan.t_e, summary["drive_events"], compare_run, NODE_IDS)
    return ReplayResult(out_dir, summary, trace)


def read_log(path: str | Path) -> list[can.Message]:
    """Every frame of a CAN log (any python-can format, by suffix); a bad file is a ReplayError."""
    path = Path(path)
    if not path.is_file():
        raise ReplayError(f"CAN log not found: {path}")
    try:
        return list(can.LogReader(str(path)))
    except Exception as exc:  # python-can raises many kinds for a malformed file
        raise ReplayError(f"{path}: not a readable CAN log ({type(exc).__name__}: {exc})") from None


def start_pose_from_log(frames, node_ids=NODE_IDS):
    """The start pose (6,) rad from the first target position (RPDO2) of each drive in a log, or
    None if one is missing. It carries the 1 urad quantisation of 0x607A: for a bit-identical
    trace pass the plan's exact start instead."""
    import struct

    from .units import POSITION_UNIT_RAD

    first = {}
    for m in frames:
        node = m.arbitration_id - 0x300
        if node in node_ids and node not in first and len(m.data) == 8:
            first[node] = struct.unpack_from("<i", bytes(m.data))[0] * POSITION_UNIT_RAD
    return np.array([first[n] for n in node_ids]) if len(first) == len(node_ids) else None


def burst_starts(frames, timing) -> list[float]:
    """For each frame, when its burst began: frames back to back on the wire (each starting
    within a quarter frame time, plus 3 us, of the previous one's end) were queued together. A
    SYNC starts a burst of its own."""
    from .bus import wire_time_s

    out, start, prev_end = [], None, None
    for m in frames:
        dur = 0.0 if m.is_error_frame else wire_time_s(m, timing)
        begin = m.timestamp - dur
        if start is None or (m.arbitration_id == 0x080 and not m.is_error_frame) or \
                begin > prev_end + 0.25 * dur + 3e-6:
            start = begin
        out.append(start)
        prev_end = m.timestamp
    return out


def _log_q_ref(sync_steps, targets, n_steps: int, n_axes: int) -> np.ndarray:
    """q_ref on the plant grid from a log: the target positions (0x607A) received before SYNC k
    (``targets[k]``) are latched there and are the demand at SYNC k + 1; linear in between, held
    before the first and after the last."""
    knots_t, knots_q = [], []
    for k, step in enumerate(sync_steps[1:], 1):
        q = targets.get(k - 1)
        if q is not None and not np.isnan(q).any():
            knots_t.append(step)
            knots_q.append(q)
    steps = np.arange(1, n_steps + 1)
    if not knots_t:
        return np.zeros((0, n_axes))
    kq = np.asarray(knots_q)
    return np.column_stack([np.interp(steps, knots_t, kq[:, j]) for j in range(n_axes)])


def replay_log(scenario, log_file, out_dir, config: HilConfig = HilConfig(), q0=None, gains=None,
               progress: bool = True, can_log: str | None = None, plan=None) -> ReplayResult:
    """Feed the master's frames of a CAN log to fresh drives on a fresh plant (module docstring).

    The plant starts at ``q0`` (or ``plan``'s first sample); by default at the log's first
    target positions (1 urad steps), else at the path start. ``plan`` also gives q_ref."""
    import struct

    from waiter_env.plant.simulation import default_start

    from .units import POSITION_UNIT_RAD

    out_dir = Path(out_dir)
    every = [m for m in read_log(log_file) if m.timestamp is not None]
    starts = burst_starts(every, config.bus.timing)
    pairs = [(t, m) for t, m in zip(starts, every) if not from_drive(m.arbitration_id) and not m.is_error_frame]
    if not pairs:
        raise ReplayError(f"{log_file}: no frames from a master to replay")
    frames = [m for _, m in pairs]
    if q0 is None and plan is not None:
        q0 = plan.q[0]
    if q0 is None:
        q0 = start_pose_from_log(frames)
    q0 = default_start(scenario) if q0 is None else q0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        rig = HilRig(scenario, config, q0, gains=gains, with_master=False)
    first_sync = next((t for t, m in pairs if m.arbitration_id == 0x080), pairs[0][0])
    # the drives' position feedback as the master would have decoded it (TPDO2: 0x6064, int32)
    feedback = np.full(len(NODE_IDS), np.nan)
    tpdo2 = {0x280 + n: j for j, n in enumerate(NODE_IDS)}

    def watch(msg):
        j = tpdo2.get(msg.arbitration_id)
        if j is not None and len(msg.data) == 4:
            feedback[j] = struct.unpack("<i", bytes(msg.data))[0] * POSITION_UNIT_RAD

    rig.link.attach("monitor", watch)
    source = can.MessageSync(frames, timestamps=True) if config.paced else frames
    rig.power_up()
    t0 = time.perf_counter()
    lateness, sync_steps, targets, latest = [], [], {}, np.full(len(NODE_IDS), np.nan)
    tr, n = rig.trace, rig.steps_per_cycle
    error = None

    open_cycle = [False]

    def close_cycle():
        rig.end_cycle(feedback)
        open_cycle[0] = False

    def step_to(target):
        if open_cycle[0] and target >= sync_steps[-1] + n:
            rig.inner_steps(sync_steps[-1] + n - rig.plant.steps)
            close_cycle()
        if rig.plant.steps < target:
            rig.inner_steps(target - rig.plant.steps)

    try:
        with tqdm(total=len(frames), desc="hil replay-log", unit="frame", mininterval=0.5,
                  disable=not progress) as bar:
            for (start, _), msg in zip(pairs, source):
                step_to(max(0, int(np.floor((start - first_sync) / rig.dt_s + 0.02))))
                if config.paced:
                    lateness.append(time.perf_counter() - t0 - (msg.timestamp - frames[0].timestamp))
                cid = msg.arbitration_id
                if cid == 0x080:
                    if open_cycle[0]:
                        close_cycle()
                    if not sync_steps:
                        rig.link.start_run()
                    targets[len(sync_steps)] = latest.copy()
                    sync_steps.append(rig.plant.steps)
                    rig.mark_cycle()
                    open_cycle[0] = True
                elif 0x301 <= cid <= 0x300 + max(NODE_IDS) and len(msg.data) == 8:
                    latest[cid - 0x301] = struct.unpack_from("<i", bytes(msg.data))[0] * POSITION_UNIT_RAD
                rig.link.inject(can.Message(arbitration_id=cid, data=bytes(msg.data),
                                            is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame))
                bar.update(1)
            if open_cycle[0]:
                step_to(sync_steps[-1] + n)
            # on to the log's end (its last frame, a drive's included): what the drives did then
            end = int(np.floor((starts[-1] - first_sync) / rig.dt_s + 0.02))
            while end > rig.plant.steps:
                if open_cycle[0]:
                    step_to(sync_steps[-1] + n)
                else:
                    rig.mark_cycle()  # cycles without a SYNC
                    sync_steps.append(rig.plant.steps)
                    open_cycle[0] = True
        if plan is not None:
            idx = np.minimum(np.arange(1, rig.plant.steps + 1), len(plan.q) - 1)
            tr.q_ref = plan.q[idx]
        else:
            tr.q_ref = _log_q_ref(sync_steps, targets, rig.plant.steps, len(NODE_IDS))
    except WaiterError as exc:
        error = str(exc)
    try:
        rig.jitter_s = lateness
        arrays = rig.trace.arrays()
        summary = summarize(rig, arrays, time.perf_counter() - t0,
                            {"replayed_log": str(log_file), "replayed_frames": len(frames), "error": error,
                             "t_e_s": plan.t_e if plan is not None else None})
        model = scenario.robot_model(friction=False)
        summary["checks"] = outcome_checks(summary["max_cup_slip_m"], summary["cup_fell"], arrays["q"],
                                           model.q_min_rad, model.q_max_rad, summary.get("saturated_steps", 0),
                                           drive_faults=len(summary["drive_faults"]), error=error)
        summary["ok"] = all(c["ok"] for c in summary["checks"].values())
        trace = write_outputs(rig, out_dir, can_log_path(can_log, out_dir), summary)
    finally:
        rig.close()
    return ReplayResult(out_dir, summary, trace)


def replay_plan_master_only(scenario, plan, out_dir, config: HilConfig, can_log: str | None = None,
                            plan_path: str | None = None, progress: bool = True, extra: dict | None = None,
                            wait_s: float = 15.0) -> ReplayResult:
    """``waiter hil replay --no-emulators``: our master alone streams ``plan`` to the drives on a
    real bus (``runner.MasterRig``), with the same checks as in lock-step: the plan refused before
    anything moves if it breaks a limit, every drive watched each cycle and every axis quick-stopped
    on any drive's reaction. Writes ``hil_trace.npz`` (per cycle, as the master saw it),
    ``hil.json`` (the bus, frames, the master's view: states, EMCY, heartbeats, the stop, the
    cycle timing; ``checks``: joint limits on the drives' positions, no error EMCY, no error) and
    the CAN log (both directions, the interface's timestamps). The cups are not seen from here:
    the drives' side judges them (``waiter hil drives`` writes their slip)."""
    from .runner import MasterRig
    from .units import EMCY_NO_ERROR

    out_dir = Path(out_dir)
    log_path = can_log_path(can_log, out_dir)
    model = scenario.robot_model(friction=False)
    rig, cycles, warned = _checked_rig(plan, scenario, config,
                                       lambda: MasterRig(scenario, config, plan.q[0], wait_s=wait_s))
    t0 = time.perf_counter()
    error = None
    try:
        with tqdm(total=cycles, desc="hil replay (no emulators)", unit="cycle", mininterval=0.5,
                  disable=not progress) as bar:
            try:
                rig.run_plan(plan, bar)
            except WaiterError as exc:
                error = str(exc)
        rig.close()  # the receive thread stops: the record is complete
        master = rig.master
        error = error or master.error or (rig.link.receive_error if master.armed or master.stopping else None)
        trace = rig.trace_arrays()
        wall = time.perf_counter() - t0
        faults = [e for e in master.emcy if e["code"] != f"0x{EMCY_NO_ERROR:04X}"]
        pa, sq = trace["position_actual"], trace["setpoint_q"]
        err = np.abs(pa[1:] - sq[:-1]) if len(pa) > 1 else np.zeros((0, len(NODE_IDS)))
        err = err[~np.isnan(err).any(axis=1)]
        summary = {
            "plan": plan_path, "t_e_s": plan.t_e, "error": error, **(extra or {}),
            "backend": "hil", "mode": "no-emulators", "t_s": float(trace["cycle_t_s"][-1]) if len(pa) else 0.0,
            "wall_s": wall, "cycles": int(len(pa)), "setup_wall_s": rig.setup_wall_s,
            "max_feedback_error_rad": err.max(axis=0).tolist() if len(err) else None,
            "start_q_rad": rig.start_q_rad,
            "bus": {"interface": config.bus.interface, "channel": rig.link.channel, "cycle_s": config.bus.cycle_s,
                    "fd": config.bus.timing.fd, "bitrate_bit_s": config.bus.timing.bitrate_bit_s,
                    "load": rig.load.as_dict(), "receive_error": rig.link.receive_error,
                    "controllers": {k: c.as_dict() for k, c in rig.link.controllers.items()},
                    "events": rig.link.events},
            "frames": rig.link.stats.as_dict(),
            "master": {"states": master.states(), "emcy": master.emcy, "events": master.events,
                       "heartbeats": master.heartbeats.tolist(), "syncs": master.sync_count},
            "stop": master.stop,
            "drive_faults": faults,
            "faults_injected": rig.faults.record.counts() if rig.faults is not None else {},
            "fault_config": config.faults.as_dict(),
            "jitter": {**jitter_stats(rig.lateness_s), "missed_deadlines": rig.overruns, "rebased": rig.rebased,
                       "cycle_to_cycle": cycle_jitter_stats(rig.cycle_starts_s, config.bus.cycle_s)},
            "bus_load_warning": warned,
        }
        checks = outcome_checks([], [], pa[~np.isnan(pa).any(axis=1)], model.q_min_rad, model.q_max_rad, 0,
                                drive_faults=len(faults), error=error)
        for unseen in ("cup_slip", "cup_fell", "torque_saturation"):  # the drives' side judges them
            checks.pop(unseen)
        summary["checks"] = checks
        summary["ok"] = all(c["ok"] for c in checks.values())
        write_npz(out_dir / "hil_trace.npz", **trace)
        rig.link.write_log(log_path)
        summary["can_log"] = str(log_path)
        write_json(out_dir / "hil.json", summary)
    finally:
        rig.close()
    return ReplayResult(out_dir, summary, trace)


def _checked_rig(plan, scenario, config, make_rig):
    """Refuse a plan beyond its limits and build the rig; returns the rig, the bus cycles that play
    the plan and its settling, and the bus-load warnings (also printed on stderr)."""
    check_plan(plan, scenario.robot_model(friction=False), scenario.limits.tau_max_nm, scenario.limits.qd_max_rad_s)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", BusLoadWarning)
        rig = make_rig()
    for w in caught:
        print(f"waiter hil: warning: {w.message}", file=sys.stderr)
    cycles = int(np.ceil((len(plan.t) - 1) / rig.steps_per_cycle)) + int(np.ceil(config.settle_s / config.bus.cycle_s))
    return rig, cycles, [str(w.message) for w in caught]
