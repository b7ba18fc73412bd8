"""Stored excitations: the SLSQP result of ``optimize_excitation`` shipped with the package, so
that ``waiter identify`` loads in milliseconds what it would otherwise optimize for minutes.

A stored file (``planners/assets/excitation_*.json``) holds one ``ExcitationResult`` and its key:
the SHA-256 of everything the optimization reads (``key_inputs``): the URDF text (kinematics,
joint limits, collision shapes), the model's standard parameters (inertias and friction) and
gravity, the base parameters' independent columns, the limits, the torque weights, the
clearance's cap and floor, the ExcitationConfig, the seed, and ``REVISION``. The plant's
``[truth]`` is not among them: the optimization never sees it. ``excitation_for`` loads the
stored result whose key matches and optimizes otherwise; a file it cannot read is skipped with a
one-line warning (logger ``planners.identification.excitation.store``).

Regenerate the paper's file after changing the scenario's robot or limits, the URDF, the
ExcitationConfig defaults or the optimization's code (then bump ``REVISION`` too), and commit it::

    waiter identify --optimize-excitation --save-excitation planners/assets/excitation_paper.json

SLSQP's path depends on floating-point rounding, so a fresh optimization reproduces the stored
one only with the same numerical libraries and BLAS thread count (``environment``, recorded in
the file); the stored result is the reproducible one.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, replace
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import numpy as np

from waiter_env.atomic import write_json
from waiter_env.plant.simulation import FLOOR_Z_M
from waiter_env.robot.model import RobotModel

from ..base_parameters import BaseParameters
from ..clearance import Clearance
from ..errors import IdentificationError
from .optimize import ExcitationConfig, ExcitationLimits, ExcitationResult, optimize_excitation

ASSETS_DIR = Path(__file__).resolve().parents[2] / "assets"
PAPER_ASSET = ASSETS_DIR / "excitation_paper.json"
FORMAT = "waiter stored excitation (planners/identification/excitation_store.py)"
REVISION = 1  # bump when a change to the optimization's code changes its result
REGENERATE = "waiter identify --optimize-excitation --save-excitation planners/assets/excitation_paper.json"
LIBRARIES = ("numpy", "scipy", "pin", "pybullet")

log = logging.getLogger(__name__)


def key_inputs(model: RobotModel, base: BaseParameters, clearance: Clearance, limits: ExcitationLimits,
               tau_weight_nm, config: ExcitationConfig, seed: int) -> dict:
    """Everything ``optimize_excitation`` reads from its arguments, as plain JSON values.

    The clearance is taken to be built from the model's URDF (``Clearance(scenario)`` is)."""
    urdf = Path(model.urdf).read_text().replace("\r\n", "\n")
    return {"revision": REVISION,
            "urdf_sha256": hashlib.sha256(urdf.encode()).hexdigest(),
            "standard_parameters": model.standard_parameters().tolist(),
            "gravity_m_s2": model.model.gravity.linear.tolist(),
            "base_independent_columns": base.independent.tolist(),
            "limits": limits.to_json(),
            "tau_weight_nm": np.asarray(tau_weight_nm, float).tolist(),
            "clearance": {"cap_m": clearance.cap_m, "floor_z_m": FLOOR_Z_M},
            "config": json.loads(json.dumps(asdict(config))),
            "seed": int(seed)}


def digest(obj) -> str:
    """SHA-256 of a JSON value, canonical (sorted keys; floats by repr, which keeps every bit)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def environment() -> dict:
    """The numerical libraries and BLAS threads a result was optimized with."""
    def _version(name):
        try:
            return version(name)
        except PackageNotFoundError:
            return None
    threads = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
    return {"versions": {name: _version(name) for name in LIBRARIES},
            "cpu_count": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
            "threads_env": threads}


def read_stored(path: str | Path) -> dict:
    """A stored-excitation file, checked: its format, key, and the result's own checksum.

    Returns the document with ``result`` as an ExcitationResult.

    Raises:
        IdentificationError: unreadable, truncated, or edited since it was written.
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise IdentificationError(f"stored excitation {path} is unreadable: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise IdentificationError(f"stored excitation {path} is not a {FORMAT!r} file")
    key, result = doc.get("key"), doc.get("result")
    if not (isinstance(key, str) and len(key) == 64) or not isinstance(result, dict):
        raise IdentificationError(f"stored excitation {path} lacks its key or its result")
    if digest(result) != doc.get("result_sha256"):
        raise IdentificationError(f"stored excitation {path}: the result does not match its checksum "
                                  f"result_sha256 (edited or corrupt)")
    try:
        return {**doc, "result": ExcitationResult.from_json(result)}
    except IdentificationError as exc:
        raise IdentificationError(f"stored excitation {path}: {exc}") from None


def find_stored(key: str, paths=None) -> tuple[ExcitationResult, Path] | None:
    """The stored result whose key is ``key`` among ``paths`` (default: the shipped files);
    unreadable files are skipped with a one-line warning."""
    for path in sorted(ASSETS_DIR.glob("excitation_*.json")) if paths is None else map(Path, paths):
        try:
            doc = read_stored(path)
        except IdentificationError as exc:
            log.warning("%s; skipped", exc)
            continue
        if doc["key"] == key:
            return doc["result"], path
    return None


def excitation_for(model: RobotModel, base: BaseParameters, clearance: Clearance, limits: ExcitationLimits,
                   tau_weight_nm, config: ExcitationConfig, seed: int, progress: bool = True,
                   optimize: bool = False, stored=None) -> ExcitationResult:
    """The stored excitation for these inputs if one matches (unless ``optimize``), else
    ``optimize_excitation`` with the same arguments. ``result.source`` names which, with the key
    (and ``key_inputs``, which ``save_stored`` needs).

    Args:
        stored: stored files to look in (default: planners/assets/excitation_*.json).
    """
    inputs = key_inputs(model, base, clearance, limits, tau_weight_nm, config, seed)
    key = digest(inputs)
    hit = None if optimize else find_stored(key, stored)
    if hit is not None:
        result, path = hit
        return replace(result, source={"kind": "stored", "asset": path.name, "key": key, "key_inputs": inputs})
    t0 = time.perf_counter()
    result = optimize_excitation(model, base, clearance, limits, tau_weight_nm, config, seed, progress)
    why = "re-optimization asked for" if optimize else "no stored excitation matches the key"
    return replace(result, source={"kind": "optimized", "reason": why, "optimize_s": time.perf_counter() - t0,
                                   "key": key, "key_inputs": inputs})


def save_stored(path: str | Path, result: ExcitationResult) -> Path:
    """Write ``result`` (from ``excitation_for``, whose source holds the key) as a stored
    excitation, atomically; returns the path."""
    source = result.source
    if "key" not in source or "key_inputs" not in source:
        raise IdentificationError("an excitation can be stored only with its key: get it from excitation_for")
    body = {k: v for k, v in result.to_json().items() if k != "source"}
    write_json(path, {"format": FORMAT, "key": source["key"], "key_inputs": source["key_inputs"],
                      "result": body, "result_sha256": digest(body),
                      "optimize_s": source.get("optimize_s"), "environment": environment(),
                      "regenerate": REGENERATE})
    return Path(path)
