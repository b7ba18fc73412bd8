"""The whole identification of Sect. 2.1, from base parameters to the verified model file."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from waiter_env.atomic import write_json
from waiter_env.robot.truth import true_robot_model
from waiter_env.scenario import Scenario

from .base_parameters import BaseParameters, find_base_parameters
from .clearance import Clearance
from .constraints import ExcitationLimits
from .estimation import Estimate, weighted_least_squares
from .excitation.config import ExcitationConfig
from .excitation.optimize import ExcitationResult, seeded_start
from .excitation.store import excitation_for
from .measurement import MeasurementConfig, ProcessedData, process, run_on_plant
from .regressor import stacked_regressor, standard_names
from .verification import base_parameter_error, plot_verification, verify

VERIFICATION_SEED_OFFSET = 1000
REVERSAL_QD_RAD_S = 0.05


def base_count_note(base: BaseParameters) -> str:
    """Why the base-parameter count is what it is, and why it is not the paper's 40."""
    per_body = [int(np.sum((base.independent >= 10 * i) & (base.independent < 10 * (i + 1)))) for i in range(6)]
    n_fric = int(np.sum(base.independent >= 60))
    return (f"{base.n_base} = {base.n_base - n_fric} inertial + {n_fric} friction (viscous and Coulomb "
            f"per joint): the rank of the 72-column regressor (10 standard parameters per body in "
            f"pinocchio's order, plus friction) by QR with column pivoting. Independent columns per "
            f"body 1..6: {per_body}; the others are lumped into them (base_definitions). "
            f"{base.n_base - n_fric} of 60 is the usual count for a 6R arm of this structure "
            f"(REFERENCE.md: 36 + 12 = 48 for a generic 6R with friction). The paper reports 40 for "
            f"its RX130L without stating its parameterization (it cites Neubauer et al. 2014); counts "
            f"of that size follow from assuming some inertia terms zero (products of inertia, lateral "
            f"centres of mass) or from another friction model; we assume neither.")


STANDARD_EQUIVALENT_RULE = (
    "nominal standard parameters with the independent columns shifted so that base_map @ pi "
    "equals base_parameters: the regressor gives exactly the identified base model's torques, and "
    "every body keeps a nonzero mass (pinocchio's FromDynamicParameters divides by it)")


@dataclass(frozen=True)
class IdentifyConfig:
    """Settings of a whole identification run (seeded: the same seed gives the same file).

    ``optimize_excitation`` re-optimizes the excitation even when a stored one matches
    (``excitation.store``); by default a matching stored result is loaded instead.

    ``remeasure``: how many times the excitation is measured again with the last estimate's
    feed-forward and refitted. The first run tracks with the nominal model's feed-forward, whose
    errors the PD corrects with content near the 15 Hz low-pass; the filter distorts it, which
    biased the flat tray's Izz by 2.5 % (0.012 kg m^2 here). One re-measurement with the
    identified feed-forward takes that bias out (1e-5 kg m^2).
    """

    excitation: ExcitationConfig = field(default_factory=ExcitationConfig)
    measurement: MeasurementConfig = field(default_factory=MeasurementConfig)
    base_samples: int = 600
    seed: int = 0
    optimize_excitation: bool = False
    remeasure: int = 1


@dataclass
class Identification:
    """Everything a run found; ``document()`` is the identified.json content."""

    scenario: Scenario
    config: IdentifyConfig
    base: BaseParameters
    p_true: np.ndarray
    estimate: Estimate
    excitation: ExcitationResult
    limits: ExcitationLimits
    verification: dict
    traces: dict
    measurement: dict
    wall_time_s: dict

    def standard_equivalent(self) -> np.ndarray:
        return standard_equivalent(self.scenario, self.base, self.estimate)

    def document(self) -> dict:
        p, p_true = self.estimate.p_base, self.p_true
        scale = np.maximum(np.abs(p_true), 1e-3 * np.abs(p_true).max())
        return {
            "format": "waiter identified model (waiter_env/robot/identified.py)",
            "standard_equivalent": self.standard_equivalent().tolist(),
            "standard_equivalent_rule": STANDARD_EQUIVALENT_RULE,
            "standard_names": standard_names(),
            "n_base": self.base.n_base,
            "base_parameter_count_note": base_count_note(self.base),
            "base_parameters": p.tolist(),
            "base_parameters_std": self.estimate.std.tolist(),
            "base_parameters_true": p_true.tolist(),
            "base_parameters_true_note": "the plant's true robot (scenario [truth], plant.urdf), which "
                                         "the identification never saw; for judging only",
            "base_param_rel_error": ((p - p_true) / scale).tolist(),
            "truth": self.scenario.truth_report(),
            "independent_columns": self.base.independent.tolist(),
            "base_map": self.base.base_map.tolist(),
            "base_definitions": self.base.definitions(),
            "base_rank": {"rank_tol": self.base.rank_tol, "rank_gap": self.base.rank_gap,
                          "samples": self.config.base_samples},
            "verification": self.verification,
            "excitation": {**self.excitation.to_json(), "limits": self.limits.to_json()},
            "measurement": self.measurement,
            "estimation": {**self.estimate.to_json(), "reversal_qd_rad_s": REVERSAL_QD_RAD_S,
                           "solver": "numpy.linalg.lstsq on W Theta_B p_B = W Q_M (eqs. 2, 3, 10)"},
            "seed": self.config.seed,
            "scenario_source": self.scenario.source,
            "scenario": self.scenario.to_dict(),
            "wall_time_s": self.wall_time_s,
        }

    def write(self, out_dir: str | Path) -> tuple[Path, Path]:
        """identified.json and identification.png in out_dir, both written atomically."""
        out = Path(out_dir)
        json_path, png_path = out / "identified.json", out / "identification.png"
        v = self.verification
        plot_verification(png_path, self.traces, self.scenario.limits.tau_max_nm,
                          v["rel_rms_error"], v["rel_rms_error_nominal"])
        self.scenario.write_plant_urdf(out)
        write_json(json_path, {**self.document(), "plot": png_path.name})
        return json_path, png_path


def standard_equivalent(scenario: Scenario, base: BaseParameters, estimate: Estimate) -> np.ndarray:
    """The (72,) standard-equivalent vector of an estimate (``STANDARD_EQUIVALENT_RULE``)."""
    anchor = scenario.robot_model(friction=False).standard_parameters()
    return base.standard_equivalent(estimate.p_base, anchor)


def estimated_model(scenario: Scenario, base: BaseParameters, estimate: Estimate):
    """The nominal kinematics with an estimate's dynamics, as identified.json's readers build it."""
    return scenario.robot_model().with_parameters(standard_equivalent(scenario, base, estimate))


def fit(model, base: BaseParameters, data: ProcessedData, tau_max_nm,
        reversal_qd_rad_s: float = REVERSAL_QD_RAD_S) -> Estimate:
    """Weighted least squares (eq. 10) on processed samples.

    The equation of joint j is left out where |qd_j| < reversal_qd_rad_s: around a velocity
    reversal the low-passed torque smears the Coulomb step that sign(qd) puts at one instant,
    which biased the friction estimates by up to 5 % (below 1 % without those samples).
    """
    Y = base.columns(stacked_regressor(model, data.q, data.qd, data.qdd))
    return weighted_least_squares(Y, data.tau, tau_max_nm, base.definitions(),
                                  keep=np.abs(data.qd) >= reversal_qd_rad_s)


def identify(scenario: Scenario, config: IdentifyConfig = IdentifyConfig(),
             progress: bool = True) -> Identification:
    """Base parameters, optimized excitation, measurement on the plant, weighted least squares
    and verification on a second trajectory."""
    clock = _Clock()
    model = scenario.robot_model()
    tau_max = np.asarray(scenario.limits.tau_max_nm, float)
    base = find_base_parameters(model, config.base_samples, config.seed)
    # the plant's robot, for judging the estimate only: nothing below fits or plans with it
    p_true = base.from_standard(true_robot_model(scenario).standard_parameters())
    clock.lap("base_parameters")
    limits = ExcitationLimits.from_scenario(scenario, model, config.excitation)
    with Clearance(scenario) as clearance:
        exc = excitation_for(model, base, clearance, limits, tau_max, config.excitation, config.seed,
                             progress, optimize=config.optimize_excitation)
        verif_traj = seeded_start(model, clearance, limits, config.excitation,
                                  config.seed + VERIFICATION_SEED_OFFSET)
    clock.lap("excitation")
    mconf = config.measurement
    feedforward = model
    for k in range(1 + config.remeasure):
        raw = run_on_plant(scenario, exc.optimized, mconf, config.seed, progress,
                           "excitation run" if k == 0 else f"excitation run {k + 1} (identified FF)", feedforward)
        data = process(raw, mconf)
        estimate = fit(model, base, data, tau_max)
        feedforward = estimated_model(scenario, base, estimate)
    clock.lap("measurement_and_fit")
    raw_v = run_on_plant(scenario, verif_traj, mconf, config.seed + VERIFICATION_SEED_OFFSET, progress,
                         "verification run", feedforward)
    data_v = process(raw_v, mconf)
    summary, traces = verify(model, base, estimate.p_base, model.standard_parameters(), data_v, tau_max)
    summary.update(moving_sample_errors(traces, data_v.qd, tau_max))
    summary["base_param_error"] = base_parameter_error(model, base, estimate.p_base, p_true, data_v, tau_max)
    summary["trajectory"] = verif_traj.to_json()
    summary["trajectory_seed"] = config.seed + VERIFICATION_SEED_OFFSET
    clock.lap("verification")
    measurement = {"config": _plain(asdict(mconf)), "dt_s": raw.dt_s,
                   "excitation_run": _run_summary(raw, data), "verification_run": _run_summary(raw_v, data_v),
                   "derivatives": "qd, qdd from the sampled q: zero-phase Butterworth low-pass "
                                  "(scipy.signal.sosfiltfilt) and central differences"}
    return Identification(scenario, config, base, p_true, estimate, exc, limits, summary, traces,
                          measurement, clock.laps)


def moving_sample_errors(traces: dict, qd: np.ndarray, tau_max_nm) -> dict:
    """RMS errors / Q_max per joint on the samples the fit uses (|qd_j| >= REVERSAL_QD_RAD_S).

    What is left outside them is the plant's stiction at velocity reversals, where a joint sticks
    for a few ms with any torque within +-Coulomb and no sign(qd) model can follow.
    """
    keep = np.abs(qd) >= REVERSAL_QD_RAD_S
    tau_max = np.asarray(tau_max_nm, float)
    rms = lambda pred: [float(np.sqrt(np.mean((pred[keep[:, j], j] - traces["measured"][keep[:, j], j]) ** 2))
                              / tau_max[j]) for j in range(len(tau_max))]
    return {"rel_rms_error_moving": rms(traces["identified"]), "rel_rms_error_nominal_moving": rms(traces["nominal"]),
            "moving_rule": f"samples with |qd_j| >= {REVERSAL_QD_RAD_S} rad/s, as in the fit"}


def _run_summary(raw, data: ProcessedData) -> dict:
    return {"duration_s": float(len(raw.t_s) * raw.dt_s), "steps": len(raw.t_s),
            "samples_used": len(data.t_s), "saturated_steps": raw.saturated_steps,
            "max_tracking_error_rad": raw.max_tracking_error_rad.tolist()}


def _plain(obj):
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (tuple, list)):
        return [_plain(v) for v in obj]
    return obj


class _Clock:
    def __init__(self):
        self.t0 = self.last = time.perf_counter()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.perf_counter()
        self.laps[name] = now - self.last
        self.laps["total"] = now - self.t0
        self.last = now
