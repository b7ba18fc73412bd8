"""The bus layer: the wire between the master and the drive station, and python-can at its edges.

Two sides share one CAN bus: the master (controller) and the drive station (the six drive
emulators). ``Link`` is the wire. Every frame a side sends goes through the fault injector, gets
its time on the wire and is recorded for the CAN log; then it is handed to every other side, in
order, in the calling thread. A master's SDO request is therefore answered before
``send_message`` returns, and a run repeats exactly.

- **The default bus** (interface ``"virtual"`` with no channel) is simulated here, in-process:
  frames are handed to the other sides directly, no python-can bus is opened. python-can's own
  virtual interface has no arbitration, bandwidth, error frames or bus-off, which is what this
  wire models.
- **Any other python-can interface**, and ``"virtual"`` with a named channel (python-can's own
  virtual bus, which other code in the process can join), (``socketcan`` on can0/vcan0, ``pcan``,
  ``kvaser``, ``remote``, ...) opens one ``can.Bus`` per side with the configured bit rate, through its
  public API only (``send``, ``recv``, ``shutdown``); with no interface given, python-can's own
  configuration (``can.rc``, ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``, ``~/.canrc``) is
  honoured (``BusConfig.from_python_can``).
- **Time on the wire.** Frames queue on the wire one after another: a frame starts when the wire
  is free and the clock has reached its send time, and lasts its nominal bit count (47 + 8 n,
  no stuff bits) at the bit rate; its timestamp is the end of the frame, when the receivers
  have it (as candump stamps it). Timestamps are absolute (s since the epoch): ``t0_s`` (the
  wall clock at the link's start, or ``BusConfig.epoch_s``) plus the bus time. The master's
  set-up (NMT, SDO, enabling) takes its wire time before the first SYNC; ``start_run`` then
  puts run time 0 (plant time 0, the first SYNC) at the next whole cycle, ``run_t0_s``.
- **Error handling as CAN does it** (ISO 11898-1): each side's controller has a transmit and a
  receive error counter. A frame destroyed on the wire (``tx_fault``: the side's transmissions
  fail with bit errors, e.g. a damaged transceiver) is an error frame in the log; its sender's
  TEC rises by 8 and every receiver's REC by 1; the controller retransmits automatically. A
  successful transmission lowers TEC by 1, a successful reception REC by 1. TEC or REC above
  127 is error passive, TEC above 255 bus-off: the side neither sends nor receives. After
  ``restart_ms`` (SocketCAN's ``restart-ms``) and 128 x 11 recessive bits the controller is
  error active again with both counters at 0; if its transmissions still fail it goes bus-off
  again within 32 frames.
- **A side alone on a real bus** (``receive_thread=True``: the master of ``hil replay
  --no-emulators``, or anything whose peers are other processes or hardware) receives as canopen
  does on its own, through a python-can ``Notifier`` thread: every frame that arrives is recorded
  (Rx, the interface's timestamp) and handed to the side's handler at once, under ``lock``, so a
  blocking SDO request is answered whenever its response comes, while sending never waits for a
  receive timeout. The caller holds ``lock`` around its own cyclic work (SYNC, the watch, the
  setpoints) so that handlers never run in the middle of it. ``receive_error`` is set when the
  interface fails (an adapter unplugged, a bridge gone).
- ``receive(side, msg)`` is the public entry for a frame from a bus the caller reads itself
  (``hil.drive.server``): recorded, then handed to ``side``'s handler.
"""
from __future__ import annotations

import http.client
import math
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import can
import canopen

from waiter_env.atomic import atomic_path
from waiter_env.errors import WaiterError

from .busload import DEFAULT_CYCLE_S, BusTiming, classic_frame_bits, fd_frame_time_s

LOG_SUFFIXES = (".log", ".asc", ".blf")
LOG_CHANNEL = "can0"
ERROR_ACTIVE, ERROR_PASSIVE, BUS_OFF = "ERROR ACTIVE", "ERROR PASSIVE", "BUS OFF"
ERROR_FRAME_BITS = 17  # active error flag 6 (superposed up to 12), delimiter 8, intermission 3
RECOVERY_BITS = 128 * 11


class BusConfigError(WaiterError, ValueError):
    """A bus configuration that cannot be opened or used."""


def can_log_path(can_log: str | Path | None, out_dir: str | Path | None = None) -> Path:
    """The CAN log's path: ``can_log``, or ``out_dir``/hil.log; its suffix picks the format
    (LOG_SUFFIXES: candump .log, .asc, .blf), another one is a BusConfigError."""
    path = Path(can_log) if can_log else Path(out_dir) / "hil.log"
    if path.suffix not in LOG_SUFFIXES:
        raise BusConfigError(f"CAN log {path}: unsupported suffix {path.suffix!r} (use {', '.join(LOG_SUFFIXES)})")
    return path


@dataclass(frozen=True)
class BusConfig:
    """Which bus, how fast, which cycle.

    Attributes:
        interface: python-can interface name ("virtual": the simulated in-process wire).
        channel: its channel; None gives the virtual wire a name unique to the run.
        timing: bit rates (classic CAN or CAN FD): the wire model, and the bit rate a real
            interface is opened with.
        cycle_s: the bus (SYNC) cycle, s; a multiple of the drives' 400 us loop.
        recv_timeout_s: how long a dispatch waits for a frame on a real bus (0 on virtual).
        restart_ms: a bus-off controller restarts after this long (0: never), as SocketCAN's
            ``restart-ms``.
        epoch_s: the absolute time of the link's start in the log (None: the wall clock).
        options: further keyword arguments for ``can.Bus`` (from python-can's configuration).
    """

    interface: str = "virtual"
    channel: str | None = None
    timing: BusTiming = field(default_factory=BusTiming)
    cycle_s: float = DEFAULT_CYCLE_S
    recv_timeout_s: float = 0.0
    restart_ms: float = 100.0
    epoch_s: float | None = None
    options: tuple = ()

    @property
    def is_virtual(self) -> bool:
        """No hardware: the simulated wire or python-can's in-process virtual interface."""
        return self.interface == "virtual"

    @property
    def simulated(self) -> bool:
        """The in-process wire of ``Link`` itself, no python-can bus (virtual, no channel named)."""
        return self.interface == "virtual" and self.channel is None

    @classmethod
    def from_python_can(cls, interface: str | None = None, channel: str | None = None,
                        bitrate_bit_s: float | None = None, **kwargs) -> "BusConfig":
        """A configuration for ``interface`` (None: python-can's configuration if it names an
        interface, else the simulated virtual wire). An explicit bit rate wins over the
        configured one; the configuration's other keys (``fd``, ``data_bitrate``, ...) are passed
        to ``can.Bus``."""
        timing = kwargs.pop("timing", BusTiming())
        if interface is None:
            configured = python_can_config()
            if configured:
                interface = configured.pop("interface")
                channel = channel if channel is not None else configured.pop("channel", None)
                configured.pop("channel", None)
                rate = configured.pop("bitrate", None)
                if bitrate_bit_s is None and rate:
                    bitrate_bit_s = float(rate)
                fd = bool(configured.pop("fd", timing.fd))
                data_rate = configured.pop("data_bitrate", None)
                timing = BusTiming(timing.bitrate_bit_s, fd,
                                   float(data_rate) if data_rate else timing.data_bitrate_bit_s)
                kwargs["options"] = tuple(sorted((k, v) for k, v in configured.items()
                                                 if v is not None and k not in ("auto_reset", "timing")))
            else:
                interface = "virtual"
        if bitrate_bit_s is not None:
            timing = replace(timing, bitrate_bit_s=float(bitrate_bit_s))
        return cls(interface=interface, channel=channel, timing=timing, **kwargs)


def python_can_config() -> dict | None:
    """python-can's configuration (``can.util.load_config``) if ``can.rc``, the ``CAN_*``
    environment variables or a config file name an interface, else None."""
    sources = [dict(can.rc), can.util.load_environment_config(), can.util.load_file_config()]
    if not any(s.get("interface") or s.get("bustype") for s in sources):
        return None
    try:
        return dict(can.util.load_config())
    except (can.CanInterfaceNotImplementedError, ValueError) as exc:
        raise BusConfigError(f"python-can configuration: {exc}") from None


def bus_kwargs(config: BusConfig, channel: str) -> dict:
    """The keyword arguments ``can.Bus`` gets: interface, channel, the bit rate (and the FD data
    bit rate), and what python-can's configuration added."""
    kwargs = dict(config.options)
    kwargs.update(interface=config.interface, channel=channel, bitrate=int(config.timing.bitrate_bit_s))
    if config.timing.fd:
        kwargs.update(fd=True, data_bitrate=int(config.timing.data_bitrate_bit_s))
    return kwargs


def open_bus(config: BusConfig, channel: str) -> can.BusABC:
    """One python-can bus on ``channel`` at the configured bit rate; a failure is one line."""
    kwargs = bus_kwargs(config, channel)
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        raise BusConfigError(f"cannot open CAN interface {config.interface!r} channel {channel!r}: {exc}") from None
    except (AssertionError, http.client.HTTPException) as exc:  # python-can-remote: no bridge answers there
        raise BusConfigError(f"cannot open CAN interface {config.interface!r} channel {channel!r}: no "
                             f"python-can-remote bridge answers there ({type(exc).__name__}: {exc})") from None


def wire_time_s(msg: can.Message, timing: BusTiming) -> float:
    """Wire time of a frame at the bit rate: its nominal bit count (no stuff bits; an extended
    identifier adds 20 bits), s."""
    if msg.is_fd:
        return fd_frame_time_s(len(msg.data), timing, worst_case_stuffing=False)
    bits = classic_frame_bits(min(len(msg.data), 8), False) + (20 if msg.is_extended_id else 0)
    return bits / timing.bitrate_bit_s


class SyncNetwork(canopen.Network):
    """A canopen Network whose frames go through a ``Link`` (canopen's documented extension point:
    ``send_message`` overridden, received frames fed with ``notify``). It never starts a Notifier."""

    def __init__(self, link: "Link", side: str):
        super().__init__(None)
        self.link, self.side = link, side

    def connect(self, *args, **kwargs):  # pragma: no cover - guard against misuse
        raise RuntimeError("a SyncNetwork is dispatched by its Link; it has no notifier to connect")

    def send_message(self, can_id: int, data, remote: bool = False) -> None:
        self.link.transmit(self.side, can.Message(arbitration_id=can_id, data=bytes(data),
                                                  is_extended_id=can_id > 0x7FF, is_remote_frame=remote))

    def send_periodic(self, can_id: int, data, period: float, remote: bool = False) -> "PeriodicTask":
        task = PeriodicTask(self.link, self.side, can_id, data, period, remote)
        self.link.periodic.append(task)
        self.link._reschedule()
        return task

    def disconnect(self) -> None:
        self.bus = None


@dataclass
class Controller:
    """One side's CAN controller: its error counters and state (ISO 11898-1 fault confinement)."""

    tec: int = 0
    rec: int = 0
    state: str = ERROR_ACTIVE
    bus_off_count: int = 0
    error_frames: int = 0
    restart_at_s: float = math.inf

    def update_state(self) -> None:
        if self.tec > 255:
            self.state = BUS_OFF
        elif self.tec > 127 or self.rec > 127:
            self.state = ERROR_PASSIVE
        else:
            self.state = ERROR_ACTIVE

    def as_dict(self) -> dict:
        return {"state": self.state, "tec": self.tec, "rec": self.rec, "bus_off_count": self.bus_off_count,
                "error_frames": self.error_frames}


@dataclass
class LinkStats:
    """Frame counts of a run: sent per side, on the wire, error frames, lost at bus-off."""

    sent: dict = field(default_factory=lambda: {"master": 0, "drives": 0, "log": 0})
    on_wire: int = 0
    error_frames: int = 0
    lost_bus_off: int = 0
    rejected: dict = field(default_factory=dict)
    last_rejection: str | None = None
    received: int = 0

    def as_dict(self) -> dict:
        return {"sent": dict(self.sent), "on_wire": self.on_wire, "received": self.received,
                "error_frames": self.error_frames,
                "lost_bus_off": self.lost_bus_off, "rejected_by_master": dict(self.rejected),
                "last_rejection": self.last_rejection}


class Link:
    """The wire between the sides: fault injection, wire time, error counters, recording, dispatch.

    Args:
        config: the bus configuration.
        clock: the run's time, s (plant time): fault windows, heartbeats, bus-off restarts.
        faults: an object with ``on_wire(side, msg) -> list[can.Message]`` and
            ``release() -> list[(side, msg)]`` (``hil.faults.FrameFaults``), or None.
        wall_clock: stamp frames with the wall clock (paced runs) instead of ``t0_s`` + bus time.
        receive_thread: on a python-can bus, receive in a ``can.Notifier`` thread per side
            (module docstring) instead of polling after each transmission.
        caller_receives: the caller reads its python-can bus itself and hands frames to
            ``receive`` (``hil.drive.server``): no polling after each transmission either.
    """

    def __init__(self, config: BusConfig, clock: Callable[[], float], faults=None, wall_clock: bool = False,
                 receive_thread: bool = False, caller_receives: bool = False):
        self.config = config
        self.clock = clock
        self.faults = faults
        self.channel = config.channel or f"waiter-hil-{os.getpid()}-{id(self):x}"
        self.log_channel = LOG_CHANNEL if config.simulated else str(self.channel)
        self.buses: dict[str, can.BusABC] = {}
        self.handlers: dict[str, Callable[[can.Message], None]] = {}
        self.controllers: dict[str, Controller] = {}
        self.record: list[can.Message] = []
        self.stats = LinkStats()
        self.periodic: list[PeriodicTask] = []
        self.events: list[dict] = []
        self.t0_s = float(config.epoch_s) if config.epoch_s is not None else round(time.time(), 6)
        self.run_t0_s = self.t0_s
        self._wall_clock = wall_clock
        self._wire_free_s = self.t0_s
        self._frame_s: dict[tuple, float] = {}
        self._tx_fault_until: dict[str, float] = {}
        self._phase: dict[int, float] = {}
        self._next_periodic_s = math.inf
        self._next_restart_s = math.inf
        self._queue: deque = deque()
        self._pumping = False
        self.receive_thread = receive_thread and not config.simulated
        self.caller_receives = caller_receives
        self.lock = threading.RLock()
        self.receive_error: str | None = None
        self._notifiers: dict[str, can.Notifier] = {}

    # --- sides --------------------------------------------------------------------------------
    def attach(self, side: str, handler: Callable[[can.Message], None]) -> can.BusABC | None:
        """Connect ``side``; frames from the other sides are handed to ``handler``. On a real
        interface the side gets its own python-can bus (returned); on the virtual wire, None."""
        if side in self.handlers:
            raise BusConfigError(f"side {side!r} is already attached")
        self.handlers[side] = handler
        self.controllers[side] = Controller()
        if self.config.simulated:
            return None
        self.buses[side] = open_bus(self.config, self.channel)
        if self.receive_thread:
            self._notifiers[side] = can.Notifier(self.buses[side], [_Receiver(self, side)], timeout=0.05)
        return self.buses[side]

    def receive(self, side: str, msg: can.Message) -> None:
        """A frame ``side`` received from its bus: into the log (Rx from the master's point of
        view unless ``side`` is the master), then to ``side``'s handler (unless it is bus-off)."""
        msg.channel = self.log_channel
        msg.is_rx = True if side == "master" else msg.is_rx
        self.record.append(msg)
        self.stats.received += 1
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return
        if self.controllers[side].state != BUS_OFF:
            self.handlers[side](msg)

    def network(self, side: str) -> SyncNetwork:
        """A canopen network for ``side`` whose received frames are notified synchronously."""
        net = SyncNetwork(self, side)

        def deliver(msg: can.Message) -> None:
            # as canopen's own MessageListener: a frame its callbacks cannot digest is logged and
            # skipped, never allowed to stop the reception
            if msg.is_remote_frame or msg.is_error_frame:
                return
            try:
                net.notify(msg.arbitration_id, msg.data, msg.timestamp)
            except Exception as exc:  # noqa: BLE001 - any callback error, as MessageListener
                self.stats.rejected[side] = self.stats.rejected.get(side, 0) + 1
                self.stats.last_rejection = f"0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}: {exc}"

        net.bus = self.attach(side, deliver)
        return net

    @property
    def bus_off(self) -> set[str]:
        """The sides whose controller is bus-off now."""
        return {s for s, c in self.controllers.items() if c.state == BUS_OFF}

    def state(self, side: str) -> str:
        return self.controllers[side].state

    # --- time on the wire ---------------------------------------------------------------------
    def now_s(self) -> float:
        """The absolute time on the bus now (s since the epoch)."""
        if self._wall_clock:
            return time.time()
        return self.run_t0_s + self.clock()

    def start_run(self) -> float:
        """Run time 0 (the first SYNC) starts at the next whole bus cycle after the set-up traffic."""
        if not self._wall_clock:
            cycle = self.config.cycle_s
            self.run_t0_s = self.t0_s + math.ceil((self._wire_free_s - self.t0_s) / cycle - 1e-9) * cycle - self.clock()
        return self.run_t0_s

    def frame_time_s(self, msg: can.Message) -> float:
        """Wire time of a frame at the bit rate (``wire_time_s``), cached by its shape."""
        key = (len(msg.data), msg.is_extended_id, msg.is_fd)
        t = self._frame_s.get(key)
        if t is None:
            t = self._frame_s[key] = wire_time_s(msg, self.config.timing)
        return t

    def _occupy(self, duration_s: float) -> float:
        """Put ``duration_s`` of traffic on the wire as soon as it is free; the end time."""
        start = self.now_s()
        if start < self._wire_free_s:
            start = self._wire_free_s
        end = self._wire_free_s = start + duration_s
        return end

    # --- sending ------------------------------------------------------------------------------
    def transmit(self, side: str, msg: can.Message) -> None:
        """Put a frame from ``side`` on the wire (unless that side is bus-off), then dispatch."""
        sent = self.stats.sent
        sent[side] = sent.get(side, 0) + 1
        ctl = self.controllers.get(side)
        if ctl is not None and ctl.state == BUS_OFF:
            self.stats.lost_bus_off += 1
            return
        if self.faults is None:
            self._send(side, msg)
        else:
            for frame in self.faults.on_wire(side, msg):
                self._send(side, frame)
        if not self._pumping:
            self.pump()

    def inject(self, msg: can.Message) -> None:
        """A frame from a third node on the bus (e.g. a recorded log): seen by every side."""
        self.stats.sent["log"] += 1
        self._put("log", msg)
        self.pump()

    def tx_fault(self, side: str, until_s: float = math.inf) -> None:
        """From now until run time ``until_s``, every frame ``side`` transmits fails with a bit error."""
        self._tx_fault_until[side] = until_s

    def set_bus_off(self, side: str) -> None:
        """``side`` fails every transmission from now on: it goes bus-off at its next frame."""
        self.tx_fault(side)

    def _send(self, side: str, msg: can.Message) -> None:
        """Transmit with automatic retransmission while the side's transmissions fail."""
        ctl = self.controllers.get(side)
        until = self._tx_fault_until.get(side)
        while until is not None and ctl is not None and self.clock() <= until + 1e-9:
            self._error_frame(side, msg)
            if ctl.state == BUS_OFF:
                self.stats.lost_bus_off += 1
                return
        self._put(side, msg)

    def _error_frame(self, side: str, msg: can.Message) -> None:
        """One failed attempt: the frame up to the error, then an error frame, on the wire."""
        ctl = self.controllers[side]
        bit_s = 1.0 / self.config.timing.bitrate_bit_s
        end = self._occupy(self.frame_time_s(msg) + ERROR_FRAME_BITS * bit_s)
        err = can.Message(timestamp=end, is_error_frame=True, arbitration_id=0, dlc=0, is_rx=side != "master",
                          channel=self.log_channel)
        self.record.append(err)
        self.stats.error_frames += 1
        ctl.error_frames += 1
        before = ctl.state
        ctl.tec += 8
        ctl.update_state()
        for other, c in self.controllers.items():
            if other != side and c.state != BUS_OFF:
                c.rec = min(c.rec + 1, 255)
                c.error_frames += 1
                c.update_state()
        if ctl.state != before:
            self._event(side, f"{before} -> {ctl.state} (TEC {ctl.tec})")
        if ctl.state == BUS_OFF:
            ctl.bus_off_count += 1
            restart = self.config.restart_ms * 1e-3
            ctl.restart_at_s = self.clock() + restart + RECOVERY_BITS * bit_s if restart > 0 else math.inf
            self._next_restart_s = min(self._next_restart_s, ctl.restart_at_s)

    def _put(self, side: str, msg: can.Message) -> None:
        msg.timestamp = self._occupy(self.frame_time_s(msg))
        msg.is_rx = side != "master"  # the log's direction: the master's point of view
        msg.channel = self.log_channel
        self.record.append(msg)
        self.stats.on_wire += 1
        local = self.config.simulated or side == "log"  # handed over here, not through python-can
        ctl = self.controllers.get(side)
        if ctl is not None and ctl.tec:
            ctl.tec -= 1
            ctl.update_state()
        for other, c in self.controllers.items():
            if other != side and c.state != BUS_OFF:
                if c.rec:
                    c.rec -= 1
                    c.update_state()
                if local:
                    self._queue.append((other, msg))
        if not local:
            try:
                self.buses[side].send(msg)
            except can.CanError as exc:
                raise BusConfigError(f"CAN interface {self.config.interface!r}: send failed: {exc}") from None

    def pump(self) -> None:
        """Dispatch every pending frame to its receivers, in order, until none is left."""
        if self._pumping:
            return
        self._pumping = True
        try:
            queue, handlers, controllers = self._queue, self.handlers, self.controllers
            while True:
                while queue:
                    side, msg = queue.popleft()
                    if controllers[side].state != BUS_OFF:
                        handlers[side](msg)
                if self.config.simulated or not self._pump_polling():
                    break
        finally:
            self._pumping = False

    def _pump_polling(self) -> bool:
        """Receive what the python-can buses have; whether anything came."""
        if self.receive_thread or self.caller_receives:
            return False  # the Notifier threads or the caller deliver
        timeout = self.config.recv_timeout_s
        got = False
        busy = True
        while busy:
            busy = False
            for side, bus in self.buses.items():
                msg = bus.recv(timeout)
                while msg is not None:
                    busy = got = True
                    if self.controllers[side].state != BUS_OFF and not msg.is_error_frame:
                        self.handlers[side](msg)
                    msg = bus.recv(timeout)
        return got

    # --- periodic frames and restarts ---------------------------------------------------------
    def tick(self) -> None:
        """Due bus-off restarts, then the periodic frames (heartbeats) due at the clock's time."""
        now = self.clock()
        if now >= self._next_restart_s - 1e-9:
            self._restart_due(now)
        if now < self._next_periodic_s - 1e-9:
            return
        for task in [t for t in self.periodic if t.due(now)]:
            task.fire()
        self._reschedule()

    def _restart_due(self, now: float) -> None:
        for side, ctl in self.controllers.items():
            if ctl.state == BUS_OFF and now >= ctl.restart_at_s - 1e-9:
                ctl.tec = ctl.rec = 0
                ctl.restart_at_s = math.inf
                ctl.update_state()
                self._event(side, f"{BUS_OFF} -> {ERROR_ACTIVE}: recovered (restart after "
                                  f"{self.config.restart_ms:g} ms and 128 x 11 recessive bits)")
        self._next_restart_s = min((c.restart_at_s for c in self.controllers.values()), default=math.inf)

    def _event(self, side: str, what: str) -> None:
        self.events.append({"t_s": self.clock(), "side": side, "what": what})

    def _reschedule(self) -> None:
        self._next_periodic_s = min((t.next_s for t in self.periodic if t.active), default=math.inf)

    def phase_s(self, can_id: int) -> float:
        """The stagger of a periodic producer: one bus cycle per producer, in order of first use."""
        if can_id not in self._phase:
            self._phase[can_id] = len(self._phase) * self.config.cycle_s
        return self._phase[can_id]

    def release_delayed(self) -> None:
        """Put the fault injector's delayed frames whose time has come on the wire."""
        if self.faults is None:
            return
        for side, frame in self.faults.release():
            if self.controllers.get(side, Controller()).state != BUS_OFF:
                self._send(side, frame)
        self.pump()

    # --- the log ------------------------------------------------------------------------------
    def write_log(self, path: str | Path) -> Path:
        """Write every frame that was on the wire to ``path`` (.log candump, .asc or .blf),
        atomically: absolute timestamps, Tx for the master's frames and Rx for the others'."""
        path = can_log_path(path)
        with atomic_path(path) as tmp:
            writer = can.Logger(str(tmp))
            try:
                for msg in self.record:
                    writer.on_message_received(msg)
            finally:
                writer.stop()
            if path.suffix == ".asc":
                _asc_date_from_triggerblock(Path(tmp))
        return path

    def close(self) -> None:
        for notifier in self._notifiers.values():
            notifier.stop(timeout=1.0)
        self._notifiers.clear()
        for bus in self.buses.values():
            bus.shutdown()
        self.buses.clear()


class _Receiver(can.Listener):
    """A Notifier's listener: each frame to ``Link.receive`` under the link's lock; an interface
    failure is kept as ``Link.receive_error`` (one line) instead of a traceback from the thread."""

    def __init__(self, link: Link, side: str):
        self.link, self.side = link, side

    def on_message_received(self, msg: can.Message) -> None:
        with self.link.lock:
            try:
                self.link.receive(self.side, msg)
            except Exception as exc:  # noqa: BLE001 - as canopen's MessageListener: count, keep receiving
                stats = self.link.stats
                stats.rejected[self.side] = stats.rejected.get(self.side, 0) + 1
                stats.last_rejection = f"0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}: {exc}"

    def on_error(self, exc: Exception) -> None:
        if self.link.receive_error is None:
            self.link.receive_error = f"CAN interface {self.link.config.interface!r}: receive failed: " \
                                      f"{type(exc).__name__}: {exc}"
        time.sleep(0.05)  # the Notifier retries at once: no busy loop while the run ends


def _asc_date_from_triggerblock(path: Path) -> None:
    """python-can's ASCWriter dates the header when the file is opened and the trigger block with
    the first frame: make the header's ``date`` the measurement's start, as the trigger block."""
    lines = path.read_text().splitlines(keepends=True)
    block = next((ln for ln in lines[:8] if ln.startswith("Begin Triggerblock ")), None)
    if lines and block is not None and lines[0].startswith("date "):
        lines[0] = "date " + block[len("Begin Triggerblock "):]
        path.write_text("".join(lines))


class PeriodicTask:
    """A frame the Link sends every ``period_s`` of its clock (canopen's heartbeat producer uses
    it through ``SyncNetwork.send_periodic``): deterministic, no thread. Producers are staggered by
    one bus cycle each (``Link.phase_s``), as drives that powered up at different times."""

    def __init__(self, link: "Link", side: str, can_id: int, data, period_s: float, remote: bool = False):
        self.link, self.side, self.can_id, self.period_s, self.remote = link, side, can_id, float(period_s), remote
        self.data = bytes(data or b"")
        self.next_s = link.clock() + self.period_s + link.phase_s(can_id) % max(self.period_s, 1e-9)
        self.active = True

    def update(self, data) -> None:
        self.data = bytes(data or b"")

    def stop(self) -> None:
        self.active = False
        if self in self.link.periodic:
            self.link.periodic.remove(self)
        self.link._reschedule()

    def due(self, now_s: float) -> bool:
        return self.active and now_s >= self.next_s - 1e-9

    def fire(self) -> None:
        self.next_s += self.period_s
        self.link.transmit(self.side, can.Message(arbitration_id=self.can_id, data=self.data,
                                                  is_extended_id=False, is_remote_frame=self.remote))
