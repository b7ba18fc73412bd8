"""Ctrl-C during an IPOPT solve ends the solve and reaches the caller as KeyboardInterrupt.

CasADi catches the KeyboardInterrupt that Python raises inside IPOPT's callbacks, writes a
``WARNING("KeyboardInterruptException")`` line to ``sys.stderr`` and returns the status
``NonIpopt_Exception_Thrown`` (or raises a RuntimeError), so the caller would report a failed
solve. CasADi's Python functions ``vertcat``, ``horzcat`` and the like wrap a test in a bare
``except: pass``, so a KeyboardInterrupt raised there while an OCP is built is lost, and the plan
ran on. ``interruptible()`` notes the signal and raises KeyboardInterrupt after the block instead
(``waiter_env.interrupts``, which also lists the other ways a library loses it); what CasADi
wrote meanwhile is passed on unless the block was interrupted.
"""
from __future__ import annotations

import contextlib
import io
import sys
from typing import Iterator

from waiter_env.interrupts import noting_interrupts


@contextlib.contextmanager
def interruptible() -> Iterator[None]:
    """Around CasADi work (a build, a solve): ``noting_interrupts``, with what CasADi writes to
    stderr held back and passed on unless the block was interrupted."""
    with noting_interrupts() as noted:
        if noted is None:
            yield
            return
        captured = io.StringIO()
        try:
            with contextlib.redirect_stderr(captured):
                yield
        finally:
            if not noted:
                sys.stderr.write(captured.getvalue())
