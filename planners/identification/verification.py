"""Verification on a second trajectory (Fig. 2): torques predicted by the identified base
parameters, Q_M,v = Theta_B p_B, against the measured ones, per joint, and against the nominal
URDF model without friction."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from waiter_env.atomic import atomic_path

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
        "nominal": "URDF inertias, no friction",
    }
    return summary, {"t_s": data.t_s, "measured": data.tau, "identified": identified, "nominal": nominal}


def plot_verification(path: str | Path, traces: dict, tau_max_nm, rel_err, rel_err_nominal) -> None:
    """Fig. 2 for all six joints: measured against identified (and nominal) torques, to a PNG."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 8.5), sharex=True)
    t = traces["t_s"]
    for j, ax in enumerate(axes.T.ravel()):
        ax.plot(t, traces["measured"][:, j], color="0.6", lw=2.2, label=r"measured $Q_{M,m}$")
        ax.plot(t, traces["identified"][:, j], color="k", lw=0.9, label=r"identified $Q_{M,v}$")
        ax.plot(t, traces["nominal"][:, j], color="tab:red", lw=0.7, ls="--", label="nominal, no friction")
        ax.set_title(f"joint {j + 1}: error {100 * rel_err[j]:.2f} % of Q_max "
                     f"(nominal {100 * rel_err_nominal[j]:.2f} %)", fontsize=9)
        ax.set_ylabel("torque in N m")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t in s")
    axes[0, 0].legend(fontsize=8, loc="upper right")
    fig.suptitle("Verification of the identification (paper Fig. 2), second trajectory")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
