"""``waiter hil drives``: the six emulated CiA 402 drives and the plant, served to a master of the
user's own on any python-can bus, paced to wall-clock time.

The station is what ``hil replay`` builds minus the master: the PyBullet plant (arm, tray, cups)
and six ``emulator.DriveEmulator`` on one ``Link``. The drives come up commissioned for their
axes from the scenario, as a real drive ships tuned to its motor (``commission``): gains and
inertia (0x2010-0x2014), rated and maximum torque (0x6076, 0x6072), position limits (0x607D) and
the joint's velocity limit as the maximum profile velocity (0x607F),
following-error window and timeout (0x6065/0x6066), quick-stop and fault reactions (0x605A,
0x605E, 0x6084, 0x6085), the interpolation period (0x60C2, 0x1006) and the communication-loss
watchdog (0x2020/0x2021). Their axis loop holds the arm from power-up (the holding brake), so a
master needs only CiA 301/402 standard objects: NMT, SDO, the PDO communication and mapping
objects, 0x6040/0x6041, 0x6060/0x6061, 0x607A, 0x6064, 0x1006/0x60C2, heartbeat and EMCY.

The real-time loop (``DriveServer.run``) is one thread: plant step k belongs to t0 + k * 400 us
on the bus's clock and runs ``DELIVERY_SLACK_S`` (2 ms) later. While it waits it receives frames
(``bus.recv`` with the time left as timeout) and hands those that arrived (their timestamps) by
the step's time at once to the drives, which answer (SDO, TPDOs on SYNC) within that call: a
frame is applied at the step its arrival belongs to, also when the station was behind or the
bridge handed it over up to 2 ms late, so no SYNC that came is ever taken for a missing one. Then
every drive's 400 us loop computes its torque and the plant steps once. A step that starts late
is still run: behind the clock, the loop runs the steps back to back, in lock with the drives,
until it has caught up; no plant step is ever skipped. Every step's start lateness is recorded;
a step that ends after its 400 us period is a missed deadline. SYNC arrivals are counted in
plant steps: a bus cycle in which SYNC came later than the drives' interpolation period (0x60C2)
is one in which the drives extrapolated.

Outputs (``write_outputs``, all atomic): the CAN log (candump ``.log`` by default, streamed to a
temporary file while idle and renamed at the end), ``hil_trace.npz`` (the keys of
``loop.Trace``; no reference: the master's plan is not known here), ``hil.json`` (run.json's
keys, the bus, the frames, the drives, their events and faults, the timing, ``checks``) and
``hil_drive_states.png``. Memory is bounded, for sessions of any length: the trace is a ring
of the last ``trace_keep_s`` (60 s by default, about 25 MB), while the checks and figures cover
the whole run exactly (``Trace.folded``, the cups' maxima at every sample); the timing keeps
exact counts and 1 us histograms (``loop.Series``); the log is streamed to disk.
"""
from __future__ import annotations

import ctypes
import gc
import http.client
import logging
import signal
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import can
import numpy as np

from waiter_env.atomic import atomic_path, check_output_folder, write_json, write_npz
from waiter_env.checks import outcome_checks
from waiter_env.control import CascadedPDGains, ControlError, default_gains
from waiter_env.errors import WaiterError

from ..bridge import BridgeError, Cork, start_bridge
from ..bus import BusConfig, BusConfigError, Link, can_log_path
from ..loop import Pacer, Series, Trace
from ..master import DriveSettings
from ..replay import run_figures
from ..runner import NODE_IDS
from ..units import (ACCEL_UNIT_RAD_S2, POSITION_UNIT_RAD, RATED_TORQUE_FRACTION, VELOCITY_UNIT_RAD_S,
                     object_dictionaries, to_increments)
from .dictionary import SYNC_COB_ID
from .station import DriveStation

STEPS_PER_CUP_SAMPLE = 25  # the cups are sampled every 10 ms of plant time, as the runner does
LOG_BATCH = 8             # frames written to the CAN log at a time (about 40 us)
LOG_IDLE_S = 1e-4          # ... while at least this much of the step is left
LOG_BACKLOG = 512          # beyond this many frames not yet written, a batch every step whatever is left
DELIVERY_SLACK_S = 2e-3    # a step runs this long after its time: a frame handed over that late still meets it
STAMP_TRUST_S = 10.0       # a frame's timestamp further from now than this is another clock's: not used


class DrivesServerError(WaiterError, ValueError):
    """A drives server that cannot start: a bus or a port that cannot be opened, bad options."""


@dataclass(frozen=True)
class ServeConfig:
    """One run of the drives server.

    Attributes:
        interface, channel: the python-can bus (``socketcan``/``vcan0``, ``remote``/``ws://...``, ...).
        cycle_s: the bus cycle the drives are commissioned for (0x60C2, 0x1006); a master may
            write another one by SDO.
        seconds: run this long (plant time), or None: until SIGINT/SIGTERM.
        bridge: (host, port): serve the drives through an in-process python-can-remote bridge
            on a virtual channel (masters connect to ws://host:port/); interface and channel are
            then unused.
        settings: the fault reactions and watchdog commissioned (``DriveSettings``; its mode and
            heartbeat are left to the master: CSP, no heartbeat until 0x1017 is written).
        drive_faults: ((node id, plant time s), ...): a hardware fault injected into that drive
            then (EMCY 0x5000, its fault reaction), as ``hil replay --fault drive:NODE@T``.
        trace_keep_s: hil_trace.npz keeps the last this much of plant time (at least); hil.json's
            figures and checks cover the whole run all the same (memory stays bounded).
    """

    interface: str = "socketcan"
    channel: str | None = "vcan0"
    cycle_s: float = 0.002
    seconds: float | None = None
    bridge: tuple[str, int] | None = None
    settings: DriveSettings = field(default_factory=DriveSettings)
    drive_faults: tuple = ()
    trace_keep_s: float = 60.0


def commission(station: DriveStation, scenario, gains: CascadedPDGains, cycle_s: float,
               settings: DriveSettings = DriveSettings()) -> None:
    """Write every drive's axis parameters into its own dictionary (the SDO server's path, so the
    drive validates them as it would a master's) and start its axis loop: the holding brake then
    holds the arm from power-up instead of letting it fall until a master enables the drive."""
    model = scenario.robot_model(friction=False)
    rated = np.asarray(scenario.limits.tau_max_nm, float) * RATED_TORQUE_FRACTION
    for j, drive in enumerate(station.drives):
        limit = gains.integral_limit_nm[j]
        inertia = gains.inertia_kg_m2[j] if gains.inertia_kg_m2 is not None else 0.0
        writes = [
            (0x1006, None, int(round(cycle_s * 1e6))),
            (0x60C2, 1, int(round(cycle_s * 1e4))), (0x60C2, 2, -4),
            (0x6076, None, int(round(rated[j] * 1e3))),
            (0x6072, None, int(round(1000.0 / RATED_TORQUE_FRACTION))),
            (0x607D, 1, to_increments(model.q_min_rad[j], POSITION_UNIT_RAD)),
            (0x607D, 2, to_increments(model.q_max_rad[j], POSITION_UNIT_RAD)),
            (0x607F, None, to_increments(scenario.limits.qd_max_rad_s[j], VELOCITY_UNIT_RAD_S, 1, 20_000_000)),
            (0x6065, None, to_increments(settings.following_error_window_rad, POSITION_UNIT_RAD, 0)),
            (0x6066, None, int(settings.following_error_timeout_ms)),
            (0x605A, None, settings.quick_stop_option),
            (0x605E, None, settings.fault_reaction),
            (0x6085, None, to_increments(settings.quick_stop_decel_rad_s2, ACCEL_UNIT_RAD_S2, 0, 2**32 - 1)),
            (0x6084, None, to_increments(settings.profile_decel_rad_s2, ACCEL_UNIT_RAD_S2, 0, 2**32 - 1)),
            (0x2020, None, settings.loss_limit_cycles),
            (0x2021, None, settings.loss_reaction),
            (0x2010, None, float(gains.kp_pos_1_s[j])),
            (0x2011, None, float(gains.kv_nm_s_rad[j])),
            (0x2012, None, float(gains.ki_vel_nm_rad[j])),
            (0x2013, None, float(limit) if np.isfinite(limit) else 0.0),
            (0x2014, None, float(inertia)),
            (0x6060, None, settings.mode),
        ]
        sdo = drive.node.sdo
        for index, sub, value in writes:
            try:
                var = sdo[index] if sub is None else sdo[index][sub]
                var.raw = value
            except Exception as exc:  # noqa: BLE001 - an abort (canopen.SdoAbortedError) or a codec error
                raise DrivesServerError(f"drive {drive.id}: commissioning 0x{index:04X}"
                                        f"{'' if sub is None else f':{sub}'} = {value} refused: {exc}") from None
        try:
            drive.engage_holding_brake()  # the loop the drive builds at enable, active from power-up
        except ControlError as exc:
            raise DrivesServerError(f"drive {drive.id}: commissioned gains refused: {exc}") from None


class _LogStream:
    """The CAN log written while the loop idles, into a temporary file renamed at the end."""

    def __init__(self, path: Path):
        self.path = path
        self._ctx = atomic_path(path)
        self._tmp = self._ctx.__enter__()
        self._writer = can.Logger(str(self._tmp))
        self.frames = 0

    def write(self, record: list, n: int) -> None:
        """Write the first ``n`` frames of ``record`` and remove them from it."""
        w = self._writer
        for msg in record[:n]:
            w.on_message_received(msg)
        del record[:n]
        self.frames += n

    def finish(self, ok: bool) -> None:
        self._writer.stop()
        if ok:
            self._ctx.__exit__(None, None, None)
        else:
            self._ctx.__exit__(RuntimeError, RuntimeError("aborted"), None)


def _set_timer_slack_ns(ns: int) -> None:
    """Linux: wake from select() within ns instead of the default 50 us slack (best effort)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(29, ctypes.c_ulong(ns), 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


@dataclass
class StationStalls:
    """The station's own lateness against the wall clock, in episodes: an episode starts when a
    step starts more than ``window_s`` (the drives' SYNC-loss window, 0x2020 x 0x60C2) late and
    ends once the loop has caught up; each is the station's stall, never the master's. ``on_stall``
    is told (lateness s, plant time s) at the end of each episode."""

    window_s: float = np.inf
    episodes: int = 0
    longest_s: float = 0.0
    longest_at_s: float | None = None
    first: list = field(default_factory=list)  # (plant time s, lateness s) of the first 20 episodes
    on_stall: object = None
    _worst_s: float = 0.0
    _at_s: float = 0.0

    def step(self, late_s: float, plant_t_s: float, dt_s: float) -> None:
        if late_s > self.window_s:
            if late_s > self._worst_s:
                self._worst_s, self._at_s = late_s, plant_t_s
        elif self._worst_s and late_s < dt_s:  # caught up: the episode ends
            self._end()

    def _end(self) -> None:
        self.episodes += 1
        if self._worst_s > self.longest_s:
            self.longest_s, self.longest_at_s = self._worst_s, self._at_s
        if len(self.first) < 20:
            self.first.append((self._at_s, self._worst_s))
        if self.on_stall is not None:
            self.on_stall(self._worst_s, self._at_s)
        self._worst_s = 0.0

    def finish(self) -> None:
        if self._worst_s:
            self._end()

    def as_dict(self) -> dict:
        return {"sync_loss_window_ms": self.window_s * 1e3 if np.isfinite(self.window_s) else None,
                "beyond_window": self.episodes,
                "longest_beyond_window_ms": self.longest_s * 1e3, "longest_at_s": self.longest_at_s,
                "first": [{"t_s": t, "late_ms": late * 1e3} for t, late in self.first]}


def warn_stall(late_s: float, plant_t_s: float, stream=sys.stderr) -> None:
    print(f"waiter hil drives: warning: the station itself fell {late_s * 1e3:.1f} ms behind the wall clock at "
          f"t = {plant_t_s:.3f} s, beyond the drives' SYNC-loss window; frames were applied at their arrival "
          "times, so this is no fault of the master's", file=stream, flush=True)


class _LibraryLog(logging.Handler):
    """canopen's and python-can's log records while serving, kept as one-line messages for hil.json
    (canopen's SDO server logs a traceback for a request it cannot parse, after aborting it)."""

    def __init__(self):
        super().__init__(logging.WARNING)
        self.count = 0
        self.last: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1
        if len(self.last) < 20:
            self.last.append(f"{record.name}: {record.getMessage()}")

    def __enter__(self):
        self._saved = []
        for name in ("canopen", "can"):
            log = logging.getLogger(name)
            self._saved.append((log, log.propagate))
            log.addHandler(self)
            log.propagate = False
        return self

    def __exit__(self, *exc):
        for log, propagate in self._saved:
            log.removeHandler(self)
            log.propagate = propagate


class DriveServer:
    """The plant and six commissioned drives on a bus (``close()`` when done).

    Args:
        scenario: the world (plant, limits, truth).
        config: bus, cycle, duration.
        q0: (6,) start joints, rad (default: the path start with the tray level).
        on_stall: called (lateness s, plant time s) after each stall of the station's own beyond
            the drives' SYNC-loss window (``StationStalls``).
    """

    def __init__(self, scenario, config: ServeConfig, q0=None, on_stall=None):
        from waiter_env.plant.simulation import Plant, PlantConfig, default_start

        self.scenario, self.config = scenario, config
        self.bridge, self.plant, self._log = None, None, None
        if config.bridge is not None:
            try:
                self.bridge = start_bridge(config.bridge[0], config.bridge[1], f"waiter-hil-drives-{id(self):x}")
            except BridgeError as exc:
                raise DrivesServerError(str(exc)) from None
            bus = BusConfig("remote", f"ws://{config.bridge[0]}:{self.bridge.server_port}/", cycle_s=config.cycle_s)
        else:
            if config.interface == "virtual":
                raise DrivesServerError("--interface virtual lives in one process only: use socketcan, remote "
                                        "(a python-can-remote bridge), an adapter, or --bridge PORT")
            bus = BusConfig(config.interface, config.channel, cycle_s=config.cycle_s)
        self.bus_config = bus
        # frames are stamped with the wall clock; heartbeats and events run on plant time
        self.link = Link(bus, self.plant_time_s, wall_clock=True, caller_receives=True)
        q0 = default_start(scenario) if q0 is None else np.asarray(q0, float)
        try:
            self.ods = object_dictionaries(NODE_IDS)
            self.station = DriveStation(self.link, NODE_IDS, scenario.plant.dt_s, q0, self.plant_time_s, self.ods)
        except (AssertionError, http.client.HTTPException) as exc:  # python-can-remote: not a bridge there
            self.close()
            raise BusConfigError(f"cannot open CAN interface {bus.interface!r} channel {bus.channel!r}: "
                                 f"no python-can-remote bridge answers there ({type(exc).__name__}: {exc})") from None
        except BaseException:
            self.close()
            raise
        # every received frame, also those the link reads after a drive's transmission, comes here
        self.link.handlers["drives"] = self._arrive
        self._pending: deque = deque()
        self._arrival_s = 0.0
        self._empty_s = time.time()  # when the receive queue was last seen empty (epoch s)
        self._last_ts = 0.0
        self.library_log = _LibraryLog()
        self._epoch_offset_s = time.time() - time.perf_counter()
        self.bus = self.link.buses["drives"]
        self._cork = Cork(self.bus, bus.interface)
        self.plant = Plant(scenario, PlantConfig(), q0)
        self.dt_s = self.plant.dt_s
        model = scenario.robot_model(friction=False)
        self.q_min_rad, self.q_max_rad = model.q_min_rad, model.q_max_rad
        self.gains = default_gains(model, self.plant.q0, self.dt_s)
        commission(self.station, scenario, self.gains, config.cycle_s, config.settings)
        self.trace = Trace(len(NODE_IDS), self.plant.cups.count, dt_s=self.dt_s, keep_s=config.trace_keep_s,
                           tau_max_nm=self.plant.tau_max_nm)
        self.lateness = Series()
        self.jitter = Series()
        self.max_lateness_s = 0.0
        self.missed_deadlines = 0
        self.stalls = StationStalls(on_stall=on_stall)
        self.sync_count, self.sync_late, self.sync_early = 0, 0, 0
        self.sync_interval_jitter = Series(1000)
        self.sync_gaps: list[tuple[float, float]] = []  # (wall clock s, s) of SYNC intervals beyond the window
        self._last_sync_step, self._last_sync_wall_s = 0, 0.0
        self._expected_steps = self.expected_sync_steps()
        self.received = 0
        self.error_frames = 0
        self.frame_errors = 0
        self.last_frame_error: str | None = None
        self.error: str | None = None
        self.stopped_by: str | None = None
        self.wall_s = 0.0
        self.t0_epoch_s: float | None = None
        self._stop: str | None = None

    def plant_time_s(self) -> float:
        return self.plant.steps * self.dt_s if self.plant is not None else 0.0

    # --- frames ------------------------------------------------------------------------------
    def _dispatch(self, msg: can.Message) -> None:
        """One received frame: into the log, to the drives; nothing it carries raises out."""
        self.received += 1
        msg.channel = self.link.log_channel
        self.link.record.append(msg)
        if msg.is_error_frame:
            self.error_frames += 1
            return
        try:
            self.station.on_frame(msg)
        except (BusConfigError, OSError) as exc:  # a drive's answer could not be sent: the bus is gone
            self._bus_lost(exc)
        except Exception as exc:  # noqa: BLE001 - as canopen's MessageListener: log the frame, keep serving
            self.frame_errors += 1
            self.last_frame_error = f"0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}: {type(exc).__name__}: {exc}"
        if msg.arbitration_id == SYNC_COB_ID:
            self._on_sync()

    def _on_sync(self) -> None:
        plant = self.plant
        steps, arrival = plant.steps, self._arrival_s
        if self.sync_count:  # the interval since the last SYNC, in plant steps and wall time
            expected = self._expected_steps
            interval = steps - self._last_sync_step
            self.sync_late += interval > expected
            self.sync_early += interval < expected
            gap = arrival - self._last_sync_wall_s
            self.sync_interval_jitter.append(gap - expected * self.dt_s)
            if gap > self.stalls.window_s and len(self.sync_gaps) < 100:  # the bus's own, by arrival time
                self.sync_gaps.append((self._last_sync_wall_s + self._epoch_offset_s, gap))
        self.sync_count += 1
        self._last_sync_step, self._last_sync_wall_s = steps, arrival
        self.trace.cycle(steps * self.dt_s, [d.sm.statusword for d in self.station.drives], plant.q)

    def _arrive(self, msg: can.Message) -> None:
        """A frame from the bus: queued with its arrival time until the plant step at that time,
        so that frames that piled up while the loop was behind still reach the drives at their own
        times, between the steps they came between. The arrival time is the interface's timestamp
        when it is this host's clock (SocketCAN's, python-can-remote's); without one, the moment
        the receive queue was last seen empty: a frame that waited in the queue while the loop
        was busy is never taken for one that came late."""
        now = time.time()
        ts = msg.timestamp
        if not now - STAMP_TRUST_S <= ts <= now + 1e-3:
            ts = self._empty_s
        ts = self._last_ts = max(ts, self._last_ts)  # in order
        self._pending.append((ts - self._epoch_offset_s, msg))

    def _release(self, until: float) -> None:
        """Dispatch the queued frames that arrived up to ``until`` (perf_counter s)."""
        pending = self._pending
        while pending and pending[0][0] <= until:
            self._arrival_s, msg = pending.popleft()
            self._dispatch(msg)

    def _receive(self, timeout: float) -> bool:
        """Receive one frame (waiting up to ``timeout`` s) into the queue; False if none came."""
        try:
            msg = self.bus.recv(timeout)
        except Exception as exc:  # noqa: BLE001 - the bus itself failed (adapter unplugged, bridge gone)
            self._bus_lost(exc)
            return False
        if msg is None:
            self._empty_s = time.time()
            return False
        self._arrive(msg)
        return True

    def _bus_lost(self, exc: BaseException) -> None:
        if self.error is None:
            self.error = f"CAN bus lost: {type(exc).__name__}: {exc}"
        self._stop = "bus lost"

    def _wait_until(self, deadline: float, horizon: float) -> None:
        """Serve frames until ``deadline`` (perf_counter s); write the log while nothing is due,
        and a batch every step once it lags: the frames not yet written stay few, whatever the
        traffic (a backlog that grew with every 2 ms cycle made each collection longer: 17 ms
        after 12 s, 37 ms after 25 s). Frames that arrived up to ``horizon`` reach the drives."""
        record, log = self.link.record, self._log
        if log is not None and len(record) > LOG_BACKLOG:
            log.write(record, LOG_BATCH)
        while self._stop is None:
            remaining = deadline - time.perf_counter()
            if remaining <= 0.0:
                return
            if log is not None and record and remaining > LOG_IDLE_S:
                log.write(record, min(len(record), LOG_BATCH))
                continue
            if self._receive(remaining):
                self._cork.hold()  # the drives' answers leave together
                self._release(min(time.perf_counter(), horizon))
                self._cork.flush()

    # --- the loop ----------------------------------------------------------------------------
    def boot(self) -> None:
        """Power-up: every drive's boot-up message, then PRE-OPERATIONAL."""
        self.station.boot()

    def run(self, log_path: Path) -> None:
        """Serve until ``seconds`` of plant time passed, SIGINT/SIGTERM, or the bus was lost."""
        self._log = _LogStream(log_path)
        n_steps = None if self.config.seconds is None else int(round(self.config.seconds / self.dt_s))
        plant, station, trace, link, dt = self.plant, self.station, self.trace, self.link, self.dt_s
        faults = sorted(self.config.drive_faults, key=lambda f: f[1])
        _set_timer_slack_ns(1000)
        switch = sys.getswitchinterval()
        if self.bridge is not None:  # the bridge's threads must hand the GIL back within a loop period
            sys.setswitchinterval(2e-4)
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        self.library_log.__enter__()
        self.stalls.window_s = self.sync_loss_window_s()
        # the set-up's objects (EDS, plant, scenario) are never scanned again: a full collection
        # of them held the loop up for 40-55 ms a few seconds into every session
        gc.collect()
        gc.freeze()
        t0 = time.perf_counter()
        self._epoch_offset_s = time.time() - t0
        # the wall clock at plant time 0 (steps are due at it + their plant time)
        self.t0_epoch_s = t0 + self._epoch_offset_s - plant.steps * dt
        self.boot()
        # step k's time on the bus's clock is t0 + k dt; it runs (is due) DELIVERY_SLACK_S later
        pace = Pacer(dt, t0 + DELIVERY_SLACK_S, lateness=self.lateness, jitter=self.jitter)
        k = 0
        q, qd = plant.q, plant.qd  # copies: read once a step, for the drives and the trace
        try:
            while self._stop is None and (n_steps is None or k < n_steps):
                due = pace.due_s(k)
                self._flush_sends()
                self._wait_until(due, due - DELIVERY_SLACK_S)
                self._cork.hold()
                while self._receive(0.0):  # whatever came in meanwhile (also when behind) ...
                    pass
                self._release(due - DELIVERY_SLACK_S)  # ... reaches the drives if it came before this step's time
                late = pace.start(k)
                self.stalls.step(late, plant.steps * dt, dt)
                if faults and plant.steps * dt >= faults[0][1] - 1e-9:
                    station.by_id[faults.pop(0)[0]].inject_fault()
                plant.step(station.step(q, qd))
                q, qd = plant.q, plant.qd
                trace.step(plant.steps * dt, q, qd, plant.tau_applied_nm)
                try:
                    link.tick()  # heartbeats
                except (BusConfigError, OSError) as exc:
                    self._bus_lost(exc)
                if plant.cups.count and plant.steps % STEPS_PER_CUP_SAMPLE == 1:
                    trace.cup(plant.steps * dt, plant.cup_slip_m(), plant.cup_sink_m())
                    if plant.steps % 250 == 1:  # every 0.1 s: the master may have written another cycle
                        self._expected_steps = self.expected_sync_steps()
                        self.stalls.window_s = self.sync_loss_window_s()
                pace.done(k)
                k += 1
        finally:
            self.max_lateness_s, self.missed_deadlines = pace.max_late_s, pace.overruns
            self._flush_sends()
            self.wall_s = time.perf_counter() - t0
            self.stalls.finish()
            gc.unfreeze()
            sys.setswitchinterval(switch)
            self.library_log.__exit__(None, None, None)
            for s, h in old.items():
                signal.signal(s, h)
        self.stopped_by = self._stop or "seconds"

    def _flush_sends(self) -> None:
        try:
            self._cork.flush()
        except OSError as exc:
            self._bus_lost(exc)

    def _on_signal(self, signum, frame) -> None:
        self._stop = signal.Signals(signum).name

    # --- results -----------------------------------------------------------------------------
    def expected_sync_steps(self) -> int:
        """The drives' interpolation period (0x60C2 of drive 1, as the master left it) in plant steps."""
        p = self.station.drives[0].node.sdo[0x60C2]
        return max(1, int(round(p[1].raw * 10.0 ** p[2].raw / self.dt_s)))

    def sync_loss_window_s(self) -> float:
        """The shortest SYNC-loss window of the drives: 0x2020 bus cycles of 0x60C2, s."""
        return min(d.p.loss_limit * d.p.cycle_s for d in self.station.drives)

    def timing(self) -> dict:
        """Lateness, cycle-to-cycle jitter, missed deadlines and SYNC arrivals, us (exact counts;
        percentiles to 1 us, ``loop.Series``)."""
        late = self.lateness
        out = {"steps": len(late), "period_us": self.dt_s * 1e6,
               "missed_deadlines": int(self.missed_deadlines), "lateness": late.stats(),
               "cycle_to_cycle_jitter": self.jitter.stats(), "late_steps": late.count_above(self.dt_s),
               "max_behind_steps": int(np.floor(self.max_lateness_s / self.dt_s)),
               "longest_stall_ms": self.max_lateness_s * 1e3, "stalls": self.stalls.as_dict(),
               "t0_epoch_s": self.t0_epoch_s}
        intervals = max(self.sync_count - 1, 0)
        out["sync"] = {"count": self.sync_count, "expected_interval_steps": self.expected_sync_steps(),
                       "late_cycles": int(self.sync_late), "early_cycles": int(self.sync_early),
                       "late_share": float(self.sync_late / intervals) if intervals else None,
                       "interval_jitter": self.sync_interval_jitter.stats(),
                       "gaps_beyond_window": [{"t_epoch_s": t, "gap_ms": g * 1e3} for t, g in self.sync_gaps]}
        return out

    def summary(self, extra: dict | None = None) -> dict:
        """The hil.json content: run.json's keys, then the bus, the drives, the timing, the checks."""
        plant, station = self.plant, self.station
        tr = self.trace
        trace = tr.arrays()
        has_cups = plant.cups.count > 0
        events = station.events()
        figures = run_figures(trace, plant.tau_max_nm, None, plant.cup_slip_m() if has_cups else np.zeros(0),
                              self.wall_s)
        # the whole run's figures: the ring's steps with what left it folded in
        f = tr.folded
        q_extremes = np.vstack([trace["q"], f["q_min"], f["q_max"]]) if f["steps"] else trace["q"]
        if has_cups:
            figures["max_cup_slip_m"] = np.maximum(np.maximum(tr.max_slip_m, plant.cup_slip_m()),
                                                   figures["max_cup_slip_m"]).tolist()
            figures["max_cup_sink_m"] = np.maximum(tr.max_sink_m, figures.get("max_cup_sink_m", 0.0)).tolist()
        if f["steps"]:
            figures["steps"] += f["steps"]
            figures["saturated_steps"] = figures.get("saturated_steps", 0) + f["saturated_steps"]
            ratio = np.maximum(f["torque_ratio"], figures.get("max_torque_ratio", 0.0))
            figures.update(max_torque_ratio=ratio.tolist(), torque_within_limit=bool(np.all(ratio < 1.0)))
        out = {
            **figures,
            "trace_kept_s": float(len(trace["t_s"]) * self.dt_s), "trace_dropped_steps": int(tr.steps.dropped),
            **(extra or {}),
            "backend": "hil",
            "mode": "drives",
            "t_s": float(plant.steps * self.dt_s),
            "rtf": float(plant.steps * self.dt_s / self.wall_s) if self.wall_s > 0 else None,
            "cup_fell": plant.cup_fell().tolist() if has_cups else [],
            "bus": {"interface": self.bus_config.interface, "channel": self.bus_config.channel,
                    "bridge": None if self.config.bridge is None else self.bus_config.channel,
                    "commissioned_cycle_s": self.config.cycle_s},
            "frames": {**self.link.stats.as_dict(), "received": self.received, "error_frames": self.error_frames,
                       "frame_errors": self.frame_errors, "last_frame_error": self.last_frame_error,
                       "library_log_records": self.library_log.count, "library_log_first": self.library_log.last,
                       "logged": self._log.frames + len(self.link.record) if self._log else len(self.link.record)},
            "drives": [d.status() for d in station.drives],
            "drive_faults": [e.as_dict() for e in events if e.code],
            "drive_events": [e.as_dict() for e in events],
            "jitter": self.timing(),
            "stopped_by": self.stopped_by,
            "error": self.error,
        }
        out["checks"] = outcome_checks(out["max_cup_slip_m"], out["cup_fell"], q_extremes, self.q_min_rad,
                                       self.q_max_rad, out.get("saturated_steps", 0),
                                       drive_faults=len(out["drive_faults"]), error=self.error)
        out["ok"] = all(c["ok"] for c in out["checks"].values())
        return out

    def write_outputs(self, out_dir: Path, summary: dict, plots: bool = True) -> None:
        """The trace, the rest of the CAN log, plant.urdf and hil.json, each atomically; the figure."""
        trace = self.trace.arrays()
        write_npz(out_dir / "hil_trace.npz", **trace)
        log = self._log
        log.write(self.link.record, len(self.link.record))
        log.finish(ok=True)
        self._log = None
        summary["can_log"] = str(log.path)
        summary["frames"]["logged"] = log.frames
        summary["plant_urdf"] = str(self.scenario.write_plant_urdf(out_dir))
        summary["truth"] = self.scenario.truth_report()
        write_json(out_dir / "hil.json", summary)
        if plots:
            from ..plots import plot_replay

            plot_replay(trace, out_dir, None, summary["drive_events"], None, NODE_IDS)

    def close(self) -> None:
        cork = getattr(self, "_cork", None)
        if cork is not None:
            cork.close()
        if self._log is not None:
            self._log.finish(ok=False)
            self._log = None
        self.link.close()
        if self.plant is not None:
            self.plant.close()
        if self.bridge is not None:
            self.bridge.shutdown()
            self.bridge.server_close()
            self.bridge = None


def serve_drives(scenario, config: ServeConfig, out_dir, can_log: str | None = None, q0=None,
                 extra: dict | None = None, ready=None, plots: bool = True, on_stall=None) -> dict:
    """Build the station, serve it (``DriveServer.run``), write the outputs; return hil.json's content.

    ``ready(server)`` is called once the drives are up and before the loop starts (the CLI prints
    where to connect); ``on_stall`` as ``DriveServer``'s (the CLI warns on stderr)."""
    out_dir = Path(out_dir)
    check_output_folder(out_dir)
    path = can_log_path(can_log, out_dir)
    server = DriveServer(scenario, config, q0, on_stall)
    try:
        if ready is not None:
            ready(server)
        server.run(path)
        summary = server.summary(extra)
        server.write_outputs(out_dir, summary, plots=plots)
    finally:
        server.close()
    return summary


def print_ready(server: DriveServer, stream=sys.stderr) -> None:
    where = (f"ws://{server.config.bridge[0]}:{server.bridge.server_port}/ (python-can-remote; browser view at "
             f"http://{server.config.bridge[0]}:{server.bridge.server_port}/)" if server.bridge is not None
             else f"{server.bus_config.interface} {server.bus_config.channel}")
    until = f"for {server.config.seconds:g} s" if server.config.seconds is not None else "until Ctrl-C"
    print(f"waiter hil drives: nodes {NODE_IDS[0]}-{NODE_IDS[-1]} on {where}, commissioned for a "
          f"{server.config.cycle_s * 1e3:g} ms cycle; serving {until}", file=stream, flush=True)
