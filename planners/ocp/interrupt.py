"""Ctrl-C during an IPOPT solve ends the solve and reaches the caller as KeyboardInterrupt.

CasADi catches the KeyboardInterrupt that Python raises inside IPOPT's callbacks, writes a
``WARNING("KeyboardInterruptException")`` line to ``sys.stderr`` and returns the status
``NonIpopt_Exception_Thrown`` (or raises a RuntimeError), so the caller would report a failed
solve. CasADi's Python functions ``vertcat``, ``horzcat`` and the like wrap a test in a bare
``except: pass``, so a KeyboardInterrupt raised there while an OCP is built is lost, and the plan
ran on. ``interruptible()`` notes the signal and raises KeyboardInterrupt after the block instead;
what CasADi wrote meanwhile is passed on unless the block was interrupted.
"""
from __future__ import annotations

import contextlib
import io
import signal
import sys
import threading
from typing import Iterator


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Around CasADi work (a build, a solve). A no-op outside the main thread or under a custom
    SIGINT handler (an outer ``interruptible`` notes the signal then)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return
    seen = []

    def note_and_raise(signum, frame):
        seen.append(signum)
        raise KeyboardInterrupt

    captured = io.StringIO()
    signal.signal(signal.SIGINT, note_and_raise)
    try:
        with contextlib.redirect_stderr(captured):
            yield
    except Exception:
        if seen:
            raise KeyboardInterrupt from None
        raise
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        if not seen:
            sys.stderr.write(captured.getvalue())
    if seen:
        raise KeyboardInterrupt
