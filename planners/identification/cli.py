"""``waiter identify``: the identification of Sect. 2.1 on the plant, to identified.json.

The heavy modules (PyBullet prints a banner on import) load only when the command runs.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from waiter_env.options import add_scenario_option, add_truth_option, with_truth_seed
from waiter_env.scenario import load_scenario

from .errors import IdentificationError

DEFAULT_TAU_NOISE = 0.002  # waiter_env.plant.simulation.MeasurementNoise's default
DEFAULT_CUTOFF_HZ = 15.0   # MeasurementConfig's default


DESCRIPTION = """\
Find the base parameters, optimize a Fourier excitation (min cond of the weighted information
matrix), measure it on the PyBullet plant, fit by weighted least squares and verify on a second
trajectory."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "identify", help="identify the dynamic parameters on the plant (paper Sect. 2.1)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="The optimized excitation of the paper's scenario ships with the package and is loaded\n"
               "when everything it depends on matches (its key); otherwise it is optimized (minutes).\n\n"
               "examples:\n  waiter identify --out logs\n"
               "  waiter identify --optimize-excitation --save-excitation "
               "planners/assets/excitation_paper.json --out logs\n"
               "                       # regenerate the shipped excitation")
    p.add_argument("--out", type=Path, default=Path("logs"), help="folder for identified.json and identification.png")
    add_scenario_option(p)
    p.add_argument("--seed", type=int, default=0, help="seed of the excitation start and the noise")
    p.add_argument("--harmonics", type=int, default=5, help="N_F, harmonics of the Fourier series (eq. 4)")
    p.add_argument("--w0", type=float, default=0.8, help="base frequency w0 in rad/s (eq. 4)")
    p.add_argument("--periods", type=float, default=2.0, help="measured Fourier periods per run")
    p.add_argument("--max-iter", type=int, default=150, help="SLSQP iterations")
    p.add_argument("--tau-noise", type=float, default=DEFAULT_TAU_NOISE,
                   help="torque noise, standard deviation as a fraction of Q_max")
    p.add_argument("--encoder-bits", type=int, default=20, help="encoder resolution: 2 pi / 2^bits rad")
    p.add_argument("--no-noise", action="store_true", help="exact readouts (no quantization, no torque noise)")
    p.add_argument("--cutoff-hz", type=float, default=DEFAULT_CUTOFF_HZ,
                   help="zero-phase low-pass corner for q and torques, Hz")
    p.add_argument("--optimize-excitation", action="store_true",
                   help="optimize the excitation even when a stored one (planners/assets/excitation_*.json) matches")
    p.add_argument("--save-excitation", type=Path, default=None, metavar="PATH",
                   help="also write the excitation used, with its key, to PATH (.json), atomically")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    add_truth_option(p)
    p.set_defaults(func=cmd_identify)


def config_from_args(args):
    """The IdentifyConfig of the command-line options, validated."""
    from waiter_env.plant.simulation import MeasurementNoise

    from .excitation.config import ExcitationConfig
    from .measurement import MeasurementConfig
    from .pipeline import IdentifyConfig

    if args.max_iter < 1:
        raise IdentificationError(f"--max-iter must be >= 1, got {args.max_iter}")
    if not 1 <= args.encoder_bits <= 40:
        raise IdentificationError(f"--encoder-bits must be in 1..40, got {args.encoder_bits}")
    if not (np.isfinite(args.tau_noise) and args.tau_noise >= 0):
        raise IdentificationError(f"--tau-noise must be a fraction >= 0, got {args.tau_noise}")
    noise = None if args.no_noise else replace(
        MeasurementNoise(), encoder_resolution_rad=2 * np.pi / 2**args.encoder_bits, tau_std_frac=args.tau_noise)
    excitation = ExcitationConfig(n_harmonics=args.harmonics, w0_rad_s=args.w0, max_iter=args.max_iter)
    excitation.check()
    measurement = MeasurementConfig(n_periods=args.periods, noise=noise, cutoff_hz=args.cutoff_hz)
    measurement.check()
    if args.save_excitation is not None and args.save_excitation.suffix != ".json":
        raise IdentificationError(f"--save-excitation must name a .json file, got {args.save_excitation}")
    return IdentifyConfig(excitation=excitation, measurement=measurement, seed=args.seed,
                          optimize_excitation=args.optimize_excitation)


def cmd_identify(args) -> int:
    from .pipeline import identify

    config = config_from_args(args)
    scenario = with_truth_seed(load_scenario(args.scenario), args)
    result = identify(scenario, config, progress=not args.quiet)
    json_path, png_path = result.write(args.out)
    v, exc = result.verification, result.excitation
    print(f"waiter identify: excitation: {source_line(exc.source)}", file=sys.stderr)
    if args.save_excitation is not None:
        from .excitation.store import save_stored
        print(f"waiter identify: excitation saved to {save_stored(args.save_excitation, exc)}", file=sys.stderr)
    print(f"base parameters: {result.base.n_base} (of 72 standard, friction included)")
    print(f"excitation: cond(information) {exc.cond_start:.4g} at the seeded start -> "
          f"{exc.cond_optimized:.4g} optimized ({exc.cond_start / exc.cond_optimized:.1f}x), "
          f"clearance >= {exc.check_optimized['min_clearance_m']:.3f} m")
    print("verification RMS error / Q_max per joint: identified "
          + " ".join(f"{100 * e:.2f}%" for e in v["rel_rms_error"]) + "; nominal model "
          + " ".join(f"{100 * e:.2f}%" for e in v["rel_rms_error_nominal"]))
    print(f"wrote {json_path} and {png_path} in {result.wall_time_s['total']:.1f} s")
    return judge(v["rel_rms_error"], v["rel_rms_error_nominal"])


VERIFIED_MAX_REL_RMS = 0.01  # the identified model's target: 1 % of Q_max RMS on every joint


def judge(err, err_nominal) -> int:
    """Exit 1, naming the joint, if the identified model misses 1 % of Q_max on the verification
    run or does no better than the nominal model."""
    import sys

    bad = [j for j, (e, n) in enumerate(zip(err, err_nominal)) if e > VERIFIED_MAX_REL_RMS or e >= n]
    for j in bad:
        print(f"waiter identify: check failed: joint {j + 1}: identified RMS error {100 * err[j]:.2f} % of Q_max "
              f"(limit {100 * VERIFIED_MAX_REL_RMS:.0f} %, nominal model {100 * err_nominal[j]:.2f} %)",
              file=sys.stderr)
    return 1 if bad else 0


def source_line(source: dict) -> str:
    """Where the excitation came from, in one line."""
    key = source.get("key", "?")[:12]
    if source.get("kind") == "stored":
        return f"stored result {source['asset']} (key {key}...), not re-optimized (--optimize-excitation does)"
    return f"optimized in {source.get('optimize_s', float('nan')):.1f} s ({source.get('reason', '')}; key {key}...)"
