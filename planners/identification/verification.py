"""Verification on a second trajectory (Fig. 2): torques predicted by the identified base
parameters, Q_M,v = Theta_B p_B, against the measured ones, per joint, and against the nominal
model (URDF inertias with the scenario's nominal friction). The plant is the true robot
(scenario [truth]), which neither model knows."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from waiter_env.figures import new_figure, save_png

from .base_parameters import BaseParameters
from .measurement import ProcessedData
from .regressor import stacked_regressor


def rel_rms(pred_nm: np.ndarray, meas_nm: np.ndarray, tau_max_nm) -> np.ndarray:
    """RMS of pred - meas per joint divided by Q_max, (6,)."""
    return np.sqrt(np.mean((pred_nm - meas_nm) ** 2, axis=0)) / np.asarray(tau_max_nm, float)


def verify(model, base: BaseParameters, p_base: np.ndarray, pi_nominal: np.ndarray,
           data: ProcessedData, tau_max_nm) -> tuple[dict, dict]:
    """Errors of the identified and the nominal model on processed verification data.

    Returns:
        (summary for the JSON, torque traces (n, 6) for the plot: measured, identified, nominal).
    """
    Y = stacked_regressor(model, data.q, data.qd, data.qdd)
    identified = base.columns(Y) @ p_base
    nominal = Y @ pi_nominal
    err = rel_rms(identified, data.tau, tau_max_nm)
    err_nom = rel_rms(nominal, data.tau, tau_max_nm)
    summary = {
        "rel_rms_error": err.tolist(),
        "rel_rms_error_nominal": err_nom.tolist(),
        "rel_rms_error_raw": rel_rms(identified, data.tau_raw, tau_max_nm).tolist(),
        "rms_error_nm": (err * tau_max_nm).tolist(),
        "rel_rms_error_of_signal": (np.sqrt(np.mean((identified - data.tau) ** 2, axis=0))
                                    / np.sqrt(np.mean(data.tau ** 2, axis=0))).tolist(),
        "identified_better_than_nominal": bool(np.all(err < err_nom)),
        "n_samples": len(data.t_s), "duration_s": float(data.t_s[-1] - data.t_s[0]),
        "reference": "measured motor torques, zero-phase low-passed like the fit data "
                     "(rel_rms_error_raw: unfiltered); errors divided by Q_max",
        "nominal": "the nominal model: URDF inertias and the scenario's nominal [friction]",
    }
    return summary, {"t_s": data.t_s, "measured": data.tau, "identified": identified, "nominal": nominal}


def base_parameter_error(model, base: BaseParameters, p_base: np.ndarray, p_true: np.ndarray,
                         data: ProcessedData, tau_max_nm) -> dict:
    """How far the estimate lies from the true robot's base parameters.

    Per parameter, (p - p_true) / max(|p_true|, 1e-3 max |p_true|); and since a base parameter
    that the motion hardly excites is free to be off without harm, also the torque error that the
    parameter error alone causes on the verification run, RMS / Q_max per joint, and the largest
    relative error among the parameters that matter (their true share of some joint's torque has
    an RMS of at least 1 % of Q_max).
    """
    Y = base.columns(stacked_regressor(model, data.q, data.qd, data.qdd))  # (n, 6, n_base)
    tau_max = np.asarray(tau_max_nm, float)
    scale = np.maximum(np.abs(p_true), 1e-3 * np.abs(p_true).max())
    rel = (p_base - p_true) / scale
    share = np.sqrt(np.mean((Y * p_true) ** 2, axis=0)) / tau_max[:, None]  # (6, n_base)
    significant = np.flatnonzero(share.max(axis=0) >= 0.01)
    return {"rel_error": rel.tolist(),
            "torque_rel_rms_error": rel_rms(Y @ p_base, Y @ p_true, tau_max).tolist(),
            "significant": significant.tolist(),
            "max_abs_rel_error_significant": float(np.abs(rel[significant]).max()) if significant.size else 0.0,
            "significant_rule": "the parameter's true share of some joint's torque has an RMS >= 1 % of "
                                "Q_max on the verification run"}


def plot_verification(path: str | Path, traces: dict, tau_max_nm, rel_err, rel_err_nominal) -> None:
    """Fig. 2 for all six joints, to a PNG: measured against identified and nominal torques, and
    under each joint the residuals, measured minus identified and measured minus nominal, on one
    scale. Beside it, ``<name>_residuals.png`` (``plot_residuals``): measured minus identified
    on its own scale.

    ``traces`` is the second return value of ``verify``; the nominal curves are whatever model
    its ``nominal`` key holds.
    """
    fig = _figure((12, 12.5))
    grid = fig.add_gridspec(6, 2, height_ratios=(2, 1) * 3)
    t, measured = traces["t_s"], traces["measured"]
    for j in range(6):
        row, col = 2 * (j % 3), j // 3
        ax = fig.add_subplot(grid[row, col])
        res = fig.add_subplot(grid[row + 1, col], sharex=ax)
        _torque_panel(ax, t, traces, j)
        ax.set_title(f"joint {j + 1}: RMS error {100 * rel_err[j]:.2f} % of Q_max "
                     f"(nominal model {100 * rel_err_nominal[j]:.2f} %)", fontsize=10)
        res.plot(t, measured[:, j] - traces["nominal"][:, j], color="tab:red", lw=0.8,
                 label="residual: measured \u2212 nominal model")
        res.plot(t, measured[:, j] - traces["identified"][:, j], color="k", lw=0.8,
                 label="residual: measured \u2212 identified")
        res.set_ylabel("residual in N m")
        res.grid(alpha=0.3)
        ax.tick_params(labelbottom=False)
        if row == 4:
            res.set_xlabel("t in s")
    _legend_below(fig, fig.axes[:2])
    fig.suptitle("Verification of the identification (paper Fig. 2) on a second trajectory: "
                 "torques and residuals")
    _save(fig, path)
    path = Path(path)
    plot_residuals(path.with_name(f"{path.stem}_residuals{path.suffix}"), traces, tau_max_nm, rel_err)


def plot_residuals(path: str | Path, traces: dict, tau_max_nm, rel_err) -> None:
    """Measured minus identified torque per joint in % of Q_max, each joint on its own scale,
    with the band of +-1 RMS, to a PNG."""
    fig = _figure((12, 8))
    axes = fig.subplots(3, 2, sharex=True)
    t = traces["t_s"]
    residual = 100 * (traces["measured"] - traces["identified"]) / np.asarray(tau_max_nm, float)
    for j, ax in enumerate(axes.T.ravel()):
        ax.plot(t, residual[:, j], color="k", lw=0.7, label="measured \u2212 identified")
        ax.axhspan(-100 * rel_err[j], 100 * rel_err[j], color="tab:blue", alpha=0.2, label="\u00b1 RMS")
        ax.set_title(f"joint {j + 1}: RMS {100 * rel_err[j]:.2f} % of Q_max", fontsize=10)
        ax.set_ylabel("residual in % of Q_max")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t in s")
    _legend_below(fig, axes[:1, 0])
    fig.suptitle("Verification residuals of the identified model (paper Fig. 2), measured \u2212 identified torque")
    _save(fig, path)


def _torque_panel(ax, t: np.ndarray, traces: dict, j: int) -> None:
    """Joint j's measured, identified and nominal torques."""
    ax.plot(t, traces["measured"][:, j], color="0.6", lw=2.2, label=r"measured $Q_{M,m}$")
    ax.plot(t, traces["identified"][:, j], color="k", lw=0.9, label=r"identified $Q_{M,v}$")
    ax.plot(t, traces["nominal"][:, j], color="tab:red", lw=0.8, ls="--", label="nominal model")
    ax.set_ylabel("torque in N m")
    ax.grid(alpha=0.3)


def _legend_below(fig, axes) -> None:
    """One figure legend under the panels with the entries of ``axes``."""
    handles, labels = [], []
    for ax in axes:
        h, lab = ax.get_legend_handles_labels()
        handles, labels = handles + h, labels + lab
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), fontsize=9)


def _figure(size: tuple[float, float]):
    return new_figure(size)


def _save(fig, path):
    return save_png(fig, path)
