"""The figures of a HIL replay (PNG), written by ``replay.replay_plan`` into its output folder.

- ``hil_tracking.png``: each joint's tracking error e_lag = q_d - q through the CAN bus and the
  CiA 402 drives, and, when given a folder of ``waiter run`` (``--compare-run``), the same plan's
  error executed directly on the plant, on one time axis.
- ``hil_drive_states.png``: each drive's CiA 402 state over time, decoded from the statusword the
  trace holds for every bus cycle, with the drives' state changes and faults (their events) marked.

Figures are drawn on ``matplotlib.figure.Figure`` and saved through the Agg canvas, so importing
or calling this module leaves matplotlib's global backend alone.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

from waiter_env.figures import new_figure, save_png

from . import cia402

COLORS = ("C0", "C1", "C2", "C3", "C4", "C5")
STATE_COLORS = {  # CiA 402 state: its colour, in the legend's order
    cia402.OPERATION_ENABLED: "tab:green", cia402.SWITCHED_ON: "tab:cyan",
    cia402.READY_TO_SWITCH_ON: "tab:blue", cia402.SWITCH_ON_DISABLED: "0.6",
    cia402.QUICK_STOP_ACTIVE: "tab:orange", cia402.FAULT_REACTION_ACTIVE: "tab:pink",
    cia402.FAULT: "tab:red", cia402.NOT_READY: "0.2",
}
UNKNOWN_STATE = "no state (invalid statusword)"


def plot_replay(trace: dict, out_dir: str | Path, t_e_s: float | None = None, events=(),
                compare_run: str | Path | None = None, node_ids=(1, 2, 3, 4, 5, 6)) -> list[Path]:
    """Write ``hil_tracking.png`` (if the trace has a reference) and ``hil_drive_states.png`` into
    ``out_dir``; returns their paths.

    Args:
        trace: the arrays of ``loop.Trace`` (``hil_trace.npz``).
        t_e_s: the plan's duration, s (a dotted line).
        events: the drives' events as in hil.json's ``drive_events`` (dicts with t_s, node_id,
            what, code).
        compare_run: a folder written by ``waiter run`` (run_trace.npz, run.json) to draw against.
    """
    out_dir = Path(out_dir)
    paths = []
    if len(trace["q_ref"]):
        direct = None
        if compare_run is not None:
            from waiter_env.run.plots import load_tracking_error

            direct = load_tracking_error(Path(compare_run))[:2]
        paths.append(plot_tracking(trace, out_dir / "hil_tracking.png", t_e_s, direct))
    if len(trace["statusword"]):
        paths.append(plot_drive_states(trace, out_dir / "hil_drive_states.png", t_e_s, events, node_ids))
    return paths


def plot_tracking(trace: dict, path: Path, t_e_s: float | None = None,
                  direct: tuple[np.ndarray, np.ndarray] | None = None) -> Path:
    """Per joint, e_lag = q_d - q in mrad through CAN (colour) and of the direct run (black dashed;
    ``direct`` = (t (N,) s, e_lag (N, 6) rad)), each joint on its own scale."""
    t = trace["t_s"][: len(trace["q_ref"])]
    err = (trace["q_ref"] - trace["q"][: len(t)]) * 1e3
    fig = _figure((11, 6.2))
    axes = fig.subplots(2, 3, sharex=True)
    for j, ax in enumerate(axes.ravel()):
        ax.plot(t, err[:, j], color=COLORS[j], lw=1.3)
        title = f"joint {j + 1}, max |e|: CAN {np.abs(err[:, j]).max():.3g}"
        if direct is not None:
            ax.plot(direct[0], direct[1][:, j] * 1e3, color="k", lw=0.8, ls=(0, (3, 2)))
            title += f", direct {1e3 * np.abs(direct[1][:, j]).max():.3g}"
        if t_e_s is not None:
            ax.axvline(t_e_s, color="0.5", lw=0.8, ls=":")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t in s")
    for ax in axes.ravel():  # each joint on its own scale
        ax.set_ylabel(r"$e_{lag} = q_d - q$ in mrad" if ax in axes[:, 0] else r"$e_{lag}$ in mrad")
    handles = [Line2D([], [], color=COLORS[0], lw=1.3, label="through CAN and the CiA 402 drives (colour per joint)")]
    if direct is not None:
        handles.append(Line2D([], [], color="k", lw=0.8, ls=(0, (3, 2)), label="direct on the plant (waiter run)"))
    if t_e_s is not None:
        handles.append(Line2D([], [], color="0.5", lw=0.8, ls=":", label="t_e, end of plan"))
    fig.legend(handles=handles, loc="outside lower center", ncol=len(handles), fontsize=9)
    fig.suptitle("joint tracking errors through the HIL harness" + (" against the direct run" if direct else ""))
    return _save(fig, path)


def drive_states(statusword: np.ndarray) -> list[list[str]]:
    """The CiA 402 state names of a (cycles, drives) statusword array, per drive: (drives, cycles)."""
    names = {}
    out = []
    for column in np.asarray(statusword, np.int64).reshape(len(statusword), -1).T:
        row = []
        for sw in column.tolist():
            if sw not in names:
                names[sw] = cia402.decode_statusword(sw) or UNKNOWN_STATE
            row.append(names[sw])
        out.append(row)
    return out


def plot_drive_states(trace: dict, path: Path, t_e_s: float | None = None, events=(),
                      node_ids=(1, 2, 3, 4, 5, 6)) -> Path:
    """One bar per drive, coloured by its state in each bus cycle (decoded statusword), with a tick
    at each of its state changes and a cross at each fault the drive recorded. The state a drive
    was left in after the last cycle (the master's disable) is a short bar past the trace's end."""
    t0 = np.asarray(trace["cycle_t_s"], float)
    states = drive_states(trace["statusword"])
    cycle = float(np.median(np.diff(t0))) if len(t0) > 1 else 2e-3
    t1 = t0 + cycle
    fig = _figure((9, 1.0 + 0.42 * len(states)))
    ax = fig.subplots()
    present = []
    for row, names in enumerate(states):
        start = 0
        for k in range(1, len(names) + 1):  # runs of one state as one bar each
            if k == len(names) or names[k] != names[start]:
                state = names[start]
                ax.barh(row, t1[k - 1] - t0[start], left=t0[start], height=0.6,
                        color=STATE_COLORS.get(state, "k"), edgecolor="none")
                present += [state] if state not in present else []
                start = k
    rows = {node: row for row, node in enumerate(node_ids)}
    span = float(t1[-1] - t0[0]) if len(t0) else 1.0
    for e in sorted(events, key=lambda e: e["t_s"]):  # the last change after the trace, per drive
        if e["node_id"] in rows and "->" in e["what"] and e["t_s"] >= t1[-1] - 1e-9:
            after = e["what"].split("->")[-1].strip()
            ax.barh(rows[e["node_id"]], 0.03 * span, left=t1[-1], height=0.6, color=STATE_COLORS.get(after, "k"),
                    edgecolor="none")
            present += [after] if after not in present else []
    changes = [(e["t_s"], rows[e["node_id"]]) for e in events if e["node_id"] in rows and "->" in e["what"]]
    faults = [(e["t_s"], rows[e["node_id"]]) for e in events if e["node_id"] in rows and _code(e) != 0]
    if changes:
        ax.plot(*zip(*changes), ls="none", marker="|", ms=14, mew=1.2, color="k")
    if faults:
        ax.plot(*zip(*faults), ls="none", marker="x", ms=9, mew=2.0, color="tab:red")
    if t_e_s is not None:
        ax.axvline(t_e_s, color="k", lw=0.8, ls=":")
    ax.set_yticks(range(len(states)), [f"drive {n}" for n in node_ids[:len(states)]])
    ax.set_ylim(len(states) - 0.5, -0.5)
    ax.set_xlim(t0[0] - 0.02 * span, t1[-1] + 0.05 * span)
    ax.set_xlabel("t in s")
    ax.set_ylabel("CAN node")
    ax.set_title("CiA 402 state of each drive, from the statusword of every bus cycle", fontsize=10)
    ax.grid(alpha=0.3, axis="x")
    order = [s for s in STATE_COLORS if s in present] + [s for s in present if s not in STATE_COLORS]
    handles = [Patch(color=STATE_COLORS.get(s, "k"), label=s) for s in order]
    handles.append(Line2D([], [], ls="none", marker="|", ms=10, mew=1.2, color="k", label="state change"))
    if faults:
        handles.append(Line2D([], [], ls="none", marker="x", ms=8, mew=2.0, color="tab:red", label="fault"))
    if t_e_s is not None:
        handles.append(Line2D([], [], color="k", lw=0.8, ls=":", label="t_e, end of plan"))
    fig.legend(handles=handles, loc="outside lower center", ncol=min(len(handles), 4), fontsize=8)
    return _save(fig, path)


def _code(event: dict) -> int:
    code = event.get("code", 0)
    return int(code, 16) if isinstance(code, str) else int(code)


def _figure(size: tuple[float, float]):
    return new_figure(size)


def _save(fig, path):
    return save_png(fig, path)
