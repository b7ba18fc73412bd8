"""The plots of an executed plan, like the paper's Figs. 12 and 13 (PNG via matplotlib's Agg)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from .atomic import atomic_path  # noqa: E402
from .run import RunTrace  # noqa: E402

COLORS = ("C0", "C1", "C2", "C3", "C4", "C5")


def plot_torques(trace: RunTrace, tau_max_nm, path: Path, title: str = "") -> None:
    """Fig. 12: applied (solid) and feed-forward (dashed) motor torques over Q_M,max."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for j in range(6):
        ax.plot(trace.t, trace.tau[:, j] / tau_max_nm[j], color=COLORS[j], lw=1.2, label=f"J{j + 1}")
        ax.plot(trace.t, trace.tau_ff[:, j] / tau_max_nm[j], color=COLORS[j], lw=1.0, ls="--")
    ax.axvline(trace.t_e, color="0.5", lw=0.8, ls=":")
    ax.set(xlabel="t in s", ylabel="Q_M / Q_M,max", title=title or "motor torques: applied (solid), feed-forward (dashed)")
    ax.set_ylim(-1.05, 1.05)
    ax.grid(alpha=0.3)
    ax.legend(ncol=6, fontsize=8, loc="lower center")
    _save(fig, path)


def plot_tracking_error(trace: RunTrace, path: Path, title: str = "") -> None:
    """Fig. 13: joint tracking errors e_lag = q_d - q in mrad."""
    fig, ax = plt.subplots(figsize=(8, 4.5))
    err = trace.tracking_error_rad * 1e3
    for j in range(6):
        ax.plot(trace.t, err[:, j], color=COLORS[j], lw=1.0, label=f"J{j + 1}")
    ax.axvline(trace.t_e, color="0.5", lw=0.8, ls=":")
    ax.set(xlabel="t in s", ylabel="e_lag in mrad", title=title or "joint tracking errors")
    ax.grid(alpha=0.3)
    ax.legend(ncol=6, fontsize=8)
    _save(fig, path)


def plot_slip(trace: RunTrace, path: Path, title: str = "") -> None:
    """Each cup's displacement on the tray in mm."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i in range(trace.cup_slip_m.shape[1]):
        ax.plot(trace.t, trace.cup_slip_m[:, i] * 1e3, lw=1.0, label=f"cup {i + 1}")
    ax.axvline(trace.t_e, color="0.5", lw=0.8, ls=":")
    ax.set(xlabel="t in s", ylabel="slip in mm", title=title or "cup slip on the tray")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _save(fig, path)


def _save(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.tight_layout()
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
