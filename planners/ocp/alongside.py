"""Work that ``waiter plan`` does alongside the solve, in forked processes (Linux; inline elsewhere).

``plan`` has three jobs besides the tilting OCP: the level-tray OCP (the check against TOPP-RA,
about 1.3 s), and, once the motion is known, the five figures of Figs. 4-10 (about 1.6 s). The
level-tray check depends on TOPP-RA's motion alone, so it runs beside the solve; the figures are
drawn by two children (``PLOT_GROUPS``), into a hidden folder beside the outputs. On two cores
this takes the check and half the drawing off the command's critical path. ``finish`` moves the
PNGs into place once the plan is saved, and ``discard`` removes them when planning fails, so a
failed or interrupted plan leaves no figures of a motion that was never written.
"""
from __future__ import annotations

import multiprocessing
import os
import pickle
import shutil
import sys
from pathlib import Path

from waiter_env.errors import WaiterError
from waiter_env.interrupts import noting_interrupts


# the figures of plots.FIGURES in two children of about equal drawing time (0.8 s each here)
PLOT_GROUPS = (("plan_cups", "plan_path_wrist"), ("plan_velocities", "plan_torques", "plan_tilt"))


class ChildError(WaiterError, RuntimeError):
    """A call run in a forked child died, or raised what cannot be sent back."""


class PlotError(WaiterError, RuntimeError):
    """Drawing the plan's figures failed."""


def can_fork() -> bool:
    """Fork is the platform's way (Linux); on macOS it is unsafe and Windows has none."""
    return sys.platform.startswith("linux")


class ForkedCall:
    """``fn(*args)`` in a forked child from now on; ``result()`` waits for its value, or raises
    what it raised. Where fork is not the platform's way, ``result()`` calls it inline."""

    def __init__(self, fn, *args, fork: bool = True):
        self.fn, self.args, self.process = fn, args, None
        if fork and can_fork():
            self._receive, send = multiprocessing.Pipe(duplex=False)
            self.process = multiprocessing.get_context("fork").Process(target=_child, args=(fn, args, send),
                                                                       daemon=True)
            with noting_interrupts():  # a Ctrl-C during the fork lands in its hooks, which only report it
                self.process.start()
            send.close()

    @classmethod
    def inline(cls, fn, *args) -> "ForkedCall":
        """The same interface, called in this process at ``result()``."""
        return cls(fn, *args, fork=False)

    def result(self):
        if self.process is None:
            return self.fn(*self.args)
        try:
            kind, value = self._receive.recv()
        except EOFError:  # the child died without a word
            self.process.join()
            raise ChildError(f"{self.fn.__name__} in its child process ended with exit code "
                            f"{self.process.exitcode}") from None
        self.process.join()
        if kind == "raise":
            raise value
        return value

    def cancel(self) -> None:
        """Stop the child if it still runs."""
        if self.process is not None and self.process.is_alive():
            self.process.terminate()
            self.process.join()


def _child(fn, args, send) -> None:
    try:
        outcome = ("return", fn(*args))
    except BaseException as exc:  # the parent raises it
        outcome = ("raise", exc)
    try:
        pickle.dumps(outcome)
    except Exception:
        outcome = ("raise", ChildError(f"{fn.__name__}: {type(outcome[1]).__name__}: {outcome[1]}"))
    send.send(outcome)
    send.close()
    os._exit(0)


def _draw(traj, scenario, model, folder: Path, names) -> list[str]:
    from .plots import plot_plan

    try:
        return [str(p) for p in plot_plan(traj, scenario, model, folder, names)]
    except Exception as exc:
        raise PlotError(f"drawing the plan's figures failed: {type(exc).__name__}: {exc}") from None


class PlotsAlongside:
    """Draw ``plot_plan`` in forked children (``PLOT_GROUPS``); inline where fork is not the platform's way."""

    def __init__(self, scenario, model, out: Path):
        self.scenario, self.model, self.out = scenario, model, Path(out)
        self.folder = self.out / ".plots.partial"
        self.calls: list[ForkedCall] = []
        self.traj = None
        self.created_out = False

    def start(self, traj) -> None:
        """Begin drawing ``traj`` (its motion; the figures read no report)."""
        self.traj = traj
        if not can_fork():
            return  # drawn in finish()
        self.created_out = not self.out.exists()
        shutil.rmtree(self.folder, ignore_errors=True)
        self.folder.mkdir(parents=True)
        self.calls = [ForkedCall(_draw, traj, self.scenario, self.model, self.folder, names) for names in PLOT_GROUPS]

    def finish(self) -> list[Path]:
        """Wait for the figures and move them next to the plan; returns their paths."""
        if not self.calls:
            from .plots import plot_plan

            return plot_plan(self.traj, self.scenario, self.model, self.out)
        try:
            drawn = [Path(p) for call in self.calls for p in call.result()]
            paths = []
            for png in drawn:
                os.replace(png, self.out / png.name)
                paths.append(self.out / png.name)
            return paths
        finally:
            self.discard()

    def discard(self) -> None:
        """Stop the children, if they still draw, and remove what they wrote."""
        for call in self.calls:
            call.cancel()
        self.calls = []
        shutil.rmtree(self.folder, ignore_errors=True)
        if self.created_out and self.out.is_dir() and not any(self.out.iterdir()):
            self.out.rmdir()  # a plan that failed leaves no folder it made
