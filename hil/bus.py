"""The bus layer: python-can buses and a synchronous frame dispatcher (no notifier threads).

Two sides share one CAN channel: the master (controller) and the drive station (the six drive
emulators). Each side has its own python-can bus on that channel. ``Link`` puts every frame a
side sends on the wire (through the fault injector, with a timestamp from the link's clock),
records it for the CAN log, and then dispatches whatever is pending on every bus, in order, in
the calling thread. A master's SDO request is therefore answered before ``send_message``
returns, and a run repeats exactly.

The in-process ``virtual`` interface is the default, on a channel unique to the link, so that
parallel runs never hear each other. Any other python-can interface (``socketcan`` on vcan0, ...)
can be chosen by ``BusConfig``.
"""
from __future__ import annotations

import os
import queue
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import can
import canopen
from can.interfaces.virtual import VirtualBus

from waiter_env.atomic import atomic_path
from waiter_env.errors import WaiterError

from .busload import BusTiming

LOG_SUFFIXES = (".log", ".asc", ".blf")


class BusConfigError(WaiterError, ValueError):
    """A bus configuration that cannot be opened or used."""


@dataclass(frozen=True)
class BusConfig:
    """Which bus, how fast, which cycle.

    Attributes:
        interface: python-can interface name ("virtual", "socketcan", ...).
        channel: its channel; None gives a virtual channel unique to the run.
        timing: bit rates (classic CAN or CAN FD) for the bus-load model.
        cycle_s: the bus (SYNC) cycle, s; a multiple of the drives' 400 us loop.
        recv_timeout_s: how long a dispatch waits for a frame on a real bus (0 on virtual).
    """

    interface: str = "virtual"
    channel: str | None = None
    timing: BusTiming = field(default_factory=BusTiming)
    cycle_s: float = 0.002
    recv_timeout_s: float = 0.0

    @property
    def is_virtual(self) -> bool:
        return self.interface == "virtual"


class FlatCopyVirtualBus(VirtualBus):
    """python-can's virtual bus, which hands each receiver a copy of the frame: made here with the
    Message constructor instead of ``copy.deepcopy`` (a Message holds scalars and its data bytes,
    so the copy is the same, at a fifth of the cost; it was a third of a lock-step cycle). Its
    receive queue is a ``queue.SimpleQueue`` (unbounded, as the virtual bus's default), whose
    put/get the stock virtual buses on the same channel call just the same."""

    def __init__(self, channel, **kwargs):
        super().__init__(channel=channel, **kwargs)
        from can.interfaces.virtual import channels_lock

        with channels_lock:
            fast = queue.SimpleQueue()
            self.channel[self.channel.index(self.queue)] = fast
            self.queue = fast

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            bus_queue.put(can.Message(timestamp=timestamp, arbitration_id=msg.arbitration_id,
                                      is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                                      is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                                      data=bytes(msg.data), is_fd=msg.is_fd, is_rx=bus_queue is not self.queue,
                                      bitrate_switch=msg.bitrate_switch,
                                      error_state_indicator=msg.error_state_indicator),
                          block=True, timeout=timeout)

    def take(self) -> can.Message | None:
        """The next received frame without waiting (the link counts what is pending), or None."""
        try:
            return self.queue.get_nowait()
        except queue.Empty:
            return None


def open_bus(config: BusConfig, channel: str) -> can.BusABC:
    """One python-can bus on ``channel``; a failure is a one-line BusConfigError."""
    if config.is_virtual:
        return FlatCopyVirtualBus(channel=channel, preserve_timestamps=True)
    kwargs = {"interface": config.interface, "channel": channel}
    if config.timing.fd:
        kwargs["fd"] = True
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise BusConfigError(f"cannot open CAN interface {config.interface!r} channel {channel!r}: {exc}") from None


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
class LinkStats:
    """Frame counts of a run: sent per side, on the wire, dropped at bus-off."""

    sent: dict = field(default_factory=lambda: {"master": 0, "drives": 0, "log": 0})
    on_wire: int = 0
    lost_bus_off: int = 0
    rejected: dict = field(default_factory=dict)
    last_rejection: str | None = None

    def as_dict(self) -> dict:
        return {"sent": dict(self.sent), "on_wire": self.on_wire, "lost_bus_off": self.lost_bus_off,
                "rejected_by_master": dict(self.rejected), "last_rejection": self.last_rejection}


class Link:
    """The wire between the sides: fault injection, recording, synchronous dispatch.

    Args:
        config: the bus configuration.
        clock: returns the timestamp of a frame put on the wire now, s.
        faults: an object with ``on_wire(side, msg) -> list[can.Message]`` and
            ``release() -> list[(side, msg)]`` (``hil.faults.FrameFaults``), or None.
    """

    def __init__(self, config: BusConfig, clock: Callable[[], float], faults=None):
        self.config = config
        self.clock = clock
        self.faults = faults
        self.channel = config.channel or f"waiter-hil-{os.getpid()}-{id(self):x}"
        self.buses: dict[str, can.BusABC] = {}
        self.handlers: dict[str, Callable[[can.Message], None]] = {}
        self.record: list[can.Message] = []
        self.bus_off: set[str] = set()
        self.stats = LinkStats()
        self.periodic: list[PeriodicTask] = []
        self._next_periodic_s = float("inf")
        self._pending: dict[str, int] = {}
        self._pumping = False

    def attach(self, side: str, handler: Callable[[can.Message], None]) -> can.BusABC:
        """Open a bus for ``side``; frames received on it are handed to ``handler``."""
        if side in self.buses:
            raise BusConfigError(f"side {side!r} is already attached")
        self.buses[side] = open_bus(self.config, self.channel)
        self.handlers[side] = handler
        self._pending[side] = 0
        return self.buses[side]

    def network(self, side: str) -> SyncNetwork:
        """A canopen network for ``side`` whose received frames are notified synchronously."""
        net = SyncNetwork(self, side)

        def deliver(msg: can.Message) -> None:
            # as canopen's own MessageListener: a frame its callbacks cannot digest is logged and
            # skipped, never allowed to stop the reception
            if msg.is_remote_frame:
                return
            try:
                net.notify(msg.arbitration_id, msg.data, msg.timestamp)
            except Exception as exc:  # noqa: BLE001 - any callback error, as MessageListener
                self.stats.rejected[side] = self.stats.rejected.get(side, 0) + 1
                self.stats.last_rejection = f"0x{msg.arbitration_id:03X} {bytes(msg.data).hex()}: {exc}"

        net.bus = self.attach(side, deliver)
        return net

    def transmit(self, side: str, msg: can.Message) -> None:
        """Put a frame from ``side`` on the wire (unless that side is bus-off), then dispatch."""
        sent = self.stats.sent
        sent[side] = sent.get(side, 0) + 1
        if side in self.bus_off:
            self.stats.lost_bus_off += 1
            return
        if self.faults is None:
            self._put(side, msg)
        else:
            for frame in self.faults.on_wire(side, msg):
                self._put(side, frame)
        if not self._pumping:
            self.pump()

    def tick(self) -> None:
        """Send the periodic frames (heartbeats) that are due at the clock's time."""
        now = self.clock()
        if now < self._next_periodic_s - 1e-9:
            return
        for task in [t for t in self.periodic if t.due(now)]:
            task.fire()
        self._reschedule()

    def _reschedule(self) -> None:
        self._next_periodic_s = min((t.next_s for t in self.periodic if t.active), default=float("inf"))

    def release_delayed(self) -> None:
        """Put the fault injector's delayed frames whose time has come on the wire."""
        if self.faults is None:
            return
        for side, frame in self.faults.release():
            if side not in self.bus_off:
                self._put(side, frame)
        self.pump()

    def inject(self, msg: can.Message) -> None:
        """A frame from a third node on the bus (e.g. a recorded log): seen by every side."""
        self.stats.sent["log"] += 1
        self._put("log", msg)
        self.pump()

    def _put(self, side: str, msg: can.Message) -> None:
        msg.timestamp = self.clock()
        self.record.append(msg)
        self.stats.on_wire += 1
        if side == "log":
            for other, handler in self.handlers.items():
                if other not in self.bus_off:
                    handler(msg)
            return
        self.buses[side].send(msg)
        pending = self._pending
        for other in pending:
            if other != side:
                pending[other] += 1

    def pump(self) -> None:
        """Dispatch every pending frame on every bus, in order, until all are empty."""
        if self._pumping:
            return
        self._pumping = True
        try:
            if self.config.is_virtual:
                self._pump_virtual()
            else:
                self._pump_polling()
        finally:
            self._pumping = False

    def _pump_virtual(self) -> None:
        # the virtual bus delivers in send(): the frames waiting on each bus are counted exactly
        pending, buses, handlers, off = self._pending, self.buses, self.handlers, self.bus_off
        busy = True
        while busy:
            busy = False
            for side, n in pending.items():
                if n:
                    busy = True
                    pending[side] = n - 1
                    msg = buses[side].take()
                    if msg is not None and side not in off and not msg.is_error_frame:
                        handlers[side](msg)
                    break

    def _pump_polling(self) -> None:
        timeout = self.config.recv_timeout_s
        busy = True
        while busy:
            busy = False
            for side, bus in self.buses.items():
                msg = bus.recv(timeout)
                while msg is not None:
                    busy = True
                    if side not in self.bus_off and not msg.is_error_frame:
                        self.handlers[side](msg)
                    msg = bus.recv(timeout)
        for side in self._pending:
            self._pending[side] = 0

    def set_bus_off(self, side: str) -> None:
        """``side`` leaves the bus: it neither sends nor receives from now on."""
        self.bus_off.add(side)

    def write_log(self, path: str | Path) -> Path:
        """Write every frame that was on the wire to ``path`` (.log candump, .asc or .blf), atomically."""
        path = Path(path)
        if path.suffix not in LOG_SUFFIXES:
            raise BusConfigError(f"CAN log {path}: unsupported suffix {path.suffix!r} (use {', '.join(LOG_SUFFIXES)})")
        with atomic_path(path) as tmp:
            writer = can.Logger(str(tmp))
            try:
                for msg in self.record:
                    msg.channel = msg.channel or "can0"
                    writer.on_message_received(msg)
            finally:
                writer.stop()
        return path

    def close(self) -> None:
        for bus in self.buses.values():
            bus.shutdown()
        self.buses.clear()


class PeriodicTask:
    """A frame the Link sends every ``period_s`` of its clock (canopen's heartbeat producer uses
    it through ``SyncNetwork.send_periodic``): deterministic, no thread."""

    def __init__(self, link: "Link", side: str, can_id: int, data, period_s: float, remote: bool = False):
        self.link, self.side, self.can_id, self.period_s, self.remote = link, side, can_id, float(period_s), remote
        self.data = bytes(data or b"")
        self.next_s = link.clock() + self.period_s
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
