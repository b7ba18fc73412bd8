"""The paper's Figs. 4-10 for a planned trajectory, as PNG files.

plan_velocities.png (Fig. 4), plan_torques.png (Fig. 5), plan_cups.png (Figs. 6-9),
plan_path_wrist.png (Fig. 10), plus plan_tilt.png (the tray's tilt from vertical).
Figures are drawn on ``matplotlib.figure.Figure`` and saved through the Agg canvas: no pyplot,
and matplotlib's global backend is left alone.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from waiter_env.figures import new_figure, save_png
from waiter_env.robot.model import RobotModel
from waiter_env.scenario import Scenario
from waiter_env.trajectory import Trajectory

from .check import cup_motion


FIGURES = ("plan_velocities", "plan_torques", "plan_cups", "plan_path_wrist", "plan_tilt")


def plot_plan(traj: Trajectory, scenario: Scenario, model: RobotModel, out_dir: str | Path,
              names: tuple[str, ...] = FIGURES) -> list[Path]:
    """Write the plan figures ``names`` (default all, ``FIGURES``) into out_dir; returns their paths."""
    out_dir = Path(out_dir)
    return [_save(_DRAW[name](traj, scenario, model), out_dir / f"{name}.png") for name in names]


def _velocities(traj: Trajectory, scenario: Scenario, model: RobotModel):
    lim, margin, t, x = scenario.limits, scenario.limits.margin, traj.t, traj.states()
    fig = _figure((8, 4.5))
    ax = fig.subplots()
    for j in range(6):
        ax.plot(t, traj.qd[:, j] / lim.qd_max_rad_s[j], label=f"$\\dot q_{j + 1}$")
    ax.plot(t, x[:, 4] / max(np.abs(x[:, 4]).max(), 1e-12), "k--", label="$\\dot s$ / max")
    _limits(ax, margin)
    _finish(ax, "joint velocities / $\\dot q_{max}$ (Fig. 4)", "$\\dot q_j\\,/\\,\\dot q_{j,max}$, $\\dot s$ / max")
    return fig


def _torques(traj: Trajectory, scenario: Scenario, model: RobotModel):
    lim, margin, t = scenario.limits, scenario.limits.margin, traj.t
    fig = _figure((8, 4.5))
    ax = fig.subplots()
    for j in range(6):
        ax.plot(t, traj.tau_ff[:, j] / lim.tau_max_nm[j], label=f"$Q_{{M{j + 1}}}$")
    _limits(ax, margin)
    _finish(ax, "motor torques / $Q_{M,max}$ (Fig. 5)", "$Q_{Mj}\\,/\\,Q_{Mj,max}$")
    return fig


def _cups(traj: Trajectory, scenario: Scenario, model: RobotModel):
    margin, t = scenario.limits.margin, traj.t
    forces = np.array([model.cup_specific_forces(*k) for k in zip(traj.q, traj.qd, traj.qdd)])
    n_cups = forces.shape[1]
    fig = _figure((8, 2.2 * n_cups))
    axes = np.atleast_1d(fig.subplots(n_cups, 1, sharex=True))
    for i, ax in enumerate(axes):
        ax.plot(t, np.hypot(forces[:, i, 0], forces[:, i, 1]), label=f"$a_{{T,{i + 1}}}$")
        ax.plot(t, margin * scenario.cups.mu * forces[:, i, 2], "r--", label="0.9 $\\mu\\, a_z$")
        ax.plot(t, scenario.cups.mu * forces[:, i, 2], "r:", lw=0.8, label="$\\mu\\, a_z$")
        ax.set_ylabel(f"cup {i + 1} in m/s$^2$")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)  # off the curves
        ax.grid(alpha=0.3)
    axes[0].set_title("cup tangential acceleration against the friction limit (Figs. 6-9)")
    axes[-1].set_xlabel("t in s")
    return fig


def _path_wrist(traj: Trajectory, scenario: Scenario, model: RobotModel):
    t, x = traj.t, traj.states()
    fig = _figure((8, 5))
    axes = fig.subplots(2, 1, sharex=True)
    axes[0].plot(t, x[:, 0], "k", label="s")
    for j in range(3):
        axes[1].plot(t, np.degrees(x[:, 1 + j]), label=f"$q_{j + 4}$")
    axes[0].set_ylabel("path parameter s")
    axes[1].set_ylabel("wrist angles in deg")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)  # off the curves
    axes[0].set_title("path parameter and wrist angles (Fig. 10)")
    axes[1].set_xlabel("t in s")
    return fig


def _tilt(traj: Trajectory, scenario: Scenario, model: RobotModel):
    t = traj.t
    speed, accel, tilt = cup_motion(model, traj.q, traj.qd, traj.qdd)
    fig = _figure((8, 3.5))
    ax = fig.subplots()
    ax.plot(t, np.degrees(tilt), "k", label="tilt of the tray normal")
    ax.set_ylabel("tilt of the tray normal in deg")
    ax2 = ax.twinx()
    ax2.plot(t, speed.max(1), "b", lw=0.8, label="max cup speed, m/s")
    ax2.plot(t, accel.max(1) / 10, "g", lw=0.8, label="max cup acceleration / 10, m/s$^2$")
    ax2.set_ylabel("cup speed in m/s, acceleration / 10 in m/s$^2$")
    handles = ax.get_legend_handles_labels()[0] + ax2.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=3, fontsize=8,
              frameon=False)  # under the axes, off the curves
    ax.set_xlabel("t in s")
    ax.grid(alpha=0.3)
    ax.set_title("tray tilt and cup motion")
    return fig


_DRAW = {"plan_velocities": _velocities, "plan_torques": _torques, "plan_cups": _cups,
         "plan_path_wrist": _path_wrist, "plan_tilt": _tilt}


def _limits(ax, margin: float) -> None:
    for v in (margin, -margin):
        ax.axhline(v, color="r", ls="--", lw=0.8, label=f"{100 * margin:.0f} % limit (planned)" if v > 0 else None)
    for v in (1.0, -1.0):
        ax.axhline(v, color="r", ls=":", lw=0.8, label="limit" if v > 0 else None)


def _finish(ax, title: str, ylabel: str) -> None:
    ax.set_title(title)
    ax.set_xlabel("t in s")
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ncol = len(ax.get_legend_handles_labels()[1])
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), fontsize=8, ncol=ncol, frameon=False,
              columnspacing=1.0, handlelength=1.6)  # in one row under the axes, off the curves


def _figure(size: tuple[float, float]):
    return new_figure(size, constrained=False)


def _save(fig, path):
    return save_png(fig, path, tight=True)
