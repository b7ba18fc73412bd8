"""The plan's figures drawn in a forked process while the planner's level-tray check runs.

``waiter plan`` has two independent jobs once the OCP is solved: the level-tray OCP (the check
against TOPP-RA, about 1.4 s) and the plots of Figs. 4-10 (about 1.8 s). On two cores they
overlap. The child writes into a hidden folder beside the outputs; ``finish`` moves the PNGs into
place once the plan is saved, and ``discard`` removes them when planning fails, so a failed or
interrupted plan leaves no figures of a motion that was never written.
"""
from __future__ import annotations

import multiprocessing
import os
import shutil
import sys
from pathlib import Path

from waiter_env.errors import WaiterError


class PlotError(WaiterError, RuntimeError):
    """Drawing the plan's figures failed."""


def _draw(traj, scenario, model, folder: Path, errors) -> None:
    from .plots import plot_plan

    try:
        plot_plan(traj, scenario, model, folder)
    except BaseException as exc:  # the parent reports it in one line
        errors.send(f"{type(exc).__name__}: {exc}")
        os._exit(1)
    os._exit(0)


class PlotsAlongside:
    """Draw ``plot_plan`` in a forked child; inline where fork is not the platform's way."""

    def __init__(self, scenario, model, out: Path):
        self.scenario, self.model, self.out = scenario, model, Path(out)
        self.folder = self.out / ".plots.partial"
        self.process = None
        self.traj = None
        self.created_out = False

    def start(self, traj) -> None:
        """Begin drawing ``traj`` (its motion; the figures read no report)."""
        self.traj = traj
        if not sys.platform.startswith("linux"):
            return  # drawn in finish(): fork is unsafe on macOS and absent on Windows
        self.created_out = not self.out.exists()
        shutil.rmtree(self.folder, ignore_errors=True)
        self.folder.mkdir(parents=True)
        receive, self._send = multiprocessing.Pipe(duplex=False)
        self._receive = receive
        context = multiprocessing.get_context("fork")
        self.process = context.Process(target=_draw, args=(traj, self.scenario, self.model, self.folder, self._send),
                                       daemon=True)
        self.process.start()

    def finish(self) -> list[Path]:
        """Wait for the figures and move them next to the plan; returns their paths."""
        if self.process is None:
            from .plots import plot_plan

            return plot_plan(self.traj, self.scenario, self.model, self.out)
        self.process.join()
        try:
            if self.process.exitcode != 0:
                message = self._receive.recv() if self._receive.poll() else f"exit code {self.process.exitcode}"
                raise PlotError(f"drawing the plan's figures failed: {message}")
            paths = []
            for png in sorted(self.folder.glob("*.png")):
                os.replace(png, self.out / png.name)
                paths.append(self.out / png.name)
            return paths
        finally:
            self.discard()

    def discard(self) -> None:
        """Stop the child, if it still draws, and remove what it wrote."""
        if self.process is not None and self.process.is_alive():
            self.process.terminate()
            self.process.join()
        shutil.rmtree(self.folder, ignore_errors=True)
        if self.created_out and self.out.is_dir() and not any(self.out.iterdir()):
            self.out.rmdir()  # a plan that failed leaves no folder it made
