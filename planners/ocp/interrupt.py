"""Ctrl-C during an IPOPT solve ends the solve and reaches the caller as KeyboardInterrupt.

CasADi catches the KeyboardInterrupt that Python raises inside IPOPT's callbacks, writes a
``WARNING("KeyboardInterruptException")`` line to ``sys.stderr`` and returns the status
``NonIpopt_Exception_Thrown`` (or raises a RuntimeError), so the caller would report a failed
solve. CasADi's Python functions ``vertcat``, ``horzcat`` and the like wrap a test in a bare
``except: pass``, so a KeyboardInterrupt raised there while an OCP is built is lost, and the plan
ran on. ``interruptible()`` notes the signal and raises KeyboardInterrupt after the block instead;
what CasADi wrote meanwhile is passed on unless the block was interrupted. The same holds for a
fork (``waiter plan`` forks its checks and plots): a KeyboardInterrupt raised in the fork's
at-fork hooks is only reported, so ``noting_interrupts()`` goes around each.
"""
from __future__ import annotations

import contextlib
import io
import signal
import sys
import threading
from typing import Iterator


@contextlib.contextmanager
def noting_interrupts() -> Iterator[list | None]:
    """Ctrl-C within the block ends it, also where Python only reports the KeyboardInterrupt it
    raised ("Exception ignored in ...": a fork's at-fork hooks, a bare ``except``): the signal is
    noted and KeyboardInterrupt raised after the block. Yields the list of noted signals, or None
    (a no-op) outside the main thread or under a custom SIGINT handler (an outer block notes it)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield None
        return
    seen = []

    def note_and_raise(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, note_and_raise)
    try:
        yield seen
    except Exception:
        if seen:
            raise KeyboardInterrupt from None
        raise
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    if seen:
        raise KeyboardInterrupt


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Around CasADi work (a build, a solve): ``noting_interrupts``, with what CasADi writes to
    stderr held back and passed on unless the block was interrupted."""
    with noting_interrupts() as seen:
        if seen is None:
            yield
            return
        captured = io.StringIO()
        try:
            with contextlib.redirect_stderr(captured):
                yield
        finally:
            if not seen:
                sys.stderr.write(captured.getvalue())
