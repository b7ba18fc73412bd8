"""Ctrl-C that ends a block of work even where a library loses it (standard library only).

Python raises KeyboardInterrupt where SIGINT's handler runs, and libraries lose it there:
Python only reports one raised in a fork's at-fork hooks ("Exception ignored in ..."), a bare
``except`` swallows it (CasADi's ``vertcat`` & co.), SWIG's overload dispatch turns one raised
while it checks a call's arguments into "Wrong number or type of arguments" (NotImplementedError),
and pybind11 turns one raised while a module initializes into "ImportError: initialization
failed". ``noting_interrupts()`` notes the signal as well, and raises KeyboardInterrupt after
the block, or in place of the error it ended with. ``waiter`` runs each command in such a block;
``plan`` and the forks and compilers it starts run in blocks of their own, which end at once.
"""
from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator


class _InterruptNoter:
    """The SIGINT handler while a ``noting_interrupts`` block runs: counts each signal and raises
    KeyboardInterrupt where it lands, as Python's default handler does."""

    def __init__(self):
        self.count = 0

    def __call__(self, signum, frame):
        self.count += 1
        raise KeyboardInterrupt


class _Noted:
    """What a ``noting_interrupts`` block yields: whether a Ctrl-C came during it."""

    def __init__(self, noter: _InterruptNoter):
        self._noter, self._before = noter, noter.count

    def __bool__(self) -> bool:
        return self._noter.count > self._before


@contextlib.contextmanager
def noting_interrupts() -> Iterator[_Noted | None]:
    """Ctrl-C within the block ends it, also where Python only reports the KeyboardInterrupt it
    raised ("Exception ignored in ...": a fork's at-fork hooks, a bare ``except``) or where a
    library turned it into another error (SWIG's argument checks: "Wrong number or type of
    arguments"): the signal is noted and KeyboardInterrupt raised after the block. Blocks nest,
    each raising at its own end. Yields what is true once a signal came, or None (a no-op)
    outside the main thread or under a SIGINT handler of someone else's."""
    if threading.current_thread() is not threading.main_thread():
        yield None
        return
    handler = signal.getsignal(signal.SIGINT)
    if isinstance(handler, _InterruptNoter):  # within an outer block: its handler notes the signal
        noter, own = handler, False
    elif handler is signal.default_int_handler:
        noter, own = _InterruptNoter(), True
        signal.signal(signal.SIGINT, noter)
    else:
        yield None
        return
    noted = _Noted(noter)
    try:
        yield noted
    except Exception:
        if noted:
            raise KeyboardInterrupt from None
        raise
    finally:
        if own:
            signal.signal(signal.SIGINT, signal.default_int_handler)
    if noted:
        raise KeyboardInterrupt
