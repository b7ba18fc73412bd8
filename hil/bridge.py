"""A python-can-remote bridge in a process of its own: the bus that a HIL bench's drives
(``waiter hil drives --interface remote``) and its masters share, as ``ws://HOST:PORT/``.

``RemoteBridge()`` starts ``python -m can_remote`` on a virtual channel and a free loopback port
and returns once it listens; its ``url`` is what ``--channel`` and ``can.Bus(url,
interface="remote")`` take. ``close()`` (or the end of a ``with`` block) stops it. The tests, the
soak (``benchmarks/drives_soak.py``) and ``benchmarks/hil.py`` start their bridges through it.

``start_bridge`` serves the same bridge in this process instead (``waiter hil drives --bridge``),
and ``Cork`` holds a python-can-remote bus's frames of one loop step back to leave in one TCP
segment.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable

from waiter_env.errors import WaiterError

HOST = "127.0.0.1"
# real-time (SCHED_FIFO) priorities for the processes of a bench that may take them (root)
CAN_REALTIME = hasattr(os, "sched_setscheduler") and hasattr(os, "geteuid") and os.geteuid() == 0


class BridgeError(WaiterError, RuntimeError):
    """The bridge did not start or does not listen."""


def free_port(host: str = HOST) -> int:
    """A TCP port nothing listens on now."""
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen | None = None, timeout_s: float = 10.0,
                  host: str = HOST) -> None:
    """Return once something listens on ``port``; BridgeError if ``proc`` exits first or the time is up."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None:
            raise BridgeError(f"the bridge exited with code {proc.returncode} before it listened on port {port}")
        try:
            with socket.create_connection((host, port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise BridgeError(f"nothing listens on port {port} after {timeout_s:g} s")


def priority(realtime: int, nice: int = 5) -> Callable[[], None]:
    """A ``preexec_fn``: SCHED_FIFO at ``realtime`` where the process may (``CAN_REALTIME``), else ``nice``."""
    def apply() -> None:
        if CAN_REALTIME:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(realtime))
        else:
            os.nice(nice)
    return apply


class RemoteBridge:
    """``python -m can_remote -i virtual`` on ``port`` (default: a free one), started at once.

    Args:
        channel: the virtual CAN channel's name (default ``waiter-PORT``: one bus per bridge).
        port: the TCP port (default: a free one).
        preexec_fn: run in the bridge's process before it starts (``priority(...)``, a nice level).
        log: a file for the bridge's output (default: discarded).
        timeout_s: how long it may take to listen.
    """

    def __init__(self, channel: str | None = None, port: int | None = None,
                 preexec_fn: Callable[[], None] | None = None, log=None, timeout_s: float = 10.0):
        self.port = free_port() if port is None else int(port)
        self.channel = channel or f"waiter-{self.port}"
        out = subprocess.DEVNULL if log is None else log
        self.proc = subprocess.Popen([sys.executable, "-m", "can_remote", "-i", "virtual", "-c", self.channel,
                                      "-H", HOST, "-p", str(self.port)], stdout=out,
                                     stderr=subprocess.STDOUT if log is not None else subprocess.DEVNULL,
                                     preexec_fn=preexec_fn)
        try:
            wait_for_port(self.port, self.proc, timeout_s)
        except BridgeError:
            self.close()
            raise

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}/"

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> RemoteBridge:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def start_bridge(host: str, port: int, channel: str):
    """python-can-remote's server on a virtual ``channel`` in this process (its threads), or a
    one-line BridgeError (port in use, ...)."""
    try:
        from can_remote import RemoteServer
    except ImportError:
        raise BridgeError("--bridge needs python-can-remote (pip install python-can-remote)") from None
    import logging

    logging.getLogger("can_remote").setLevel(logging.WARNING)
    try:
        server = RemoteServer(host, port, channel=channel, interface="virtual")
    except OSError as exc:
        raise BridgeError(f"--bridge {host}:{port}: cannot listen there: {exc.strerror or exc}") from None
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True,
                              name="can-remote-bridge")
    thread.start()
    return server


class Cork:
    """TCP_CORK on a python-can-remote bus's socket (through python-can's public ``fileno``): the
    frames the drives send within one loop step (six TPDOs after a SYNC) leave in one TCP segment
    instead of one each, which spares the loopback path and the bridge a wake-up per frame (the
    drives' sends were a third of the station's time at a 2 ms cycle). No-op on other interfaces."""

    def __init__(self, bus, interface: str):
        self._sock, self.held = None, False
        if interface == "remote":
            try:
                self._sock = socket.fromfd(bus.fileno(), socket.AF_INET, socket.SOCK_STREAM)  # a dup: closed here
                self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 0)
            except (OSError, AttributeError, NotImplementedError):
                self._sock = None

    def hold(self) -> None:
        if self._sock is not None and not self.held:
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 1)
            self.held = True

    def flush(self) -> None:
        if self.held:
            self.held = False
            self._sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_CORK, 0)

    def close(self) -> None:
        if self._sock is not None:
            try:
                self.flush()
            except OSError:
                pass
            self._sock.close()
            self._sock = None
