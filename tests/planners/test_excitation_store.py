"""The stored excitation (planners/assets/excitation_paper.json): its key matches the paper's
scenario, it is loaded instead of optimizing, anything else optimizes, and a bad file is a
one-line warning, never a traceback."""
import json
import logging

import numpy as np
import pytest

from planners.identification.excitation import store
from planners.identification.base_parameters import find_base_parameters
from planners.identification.errors import IdentificationError
from planners.identification.excitation import (ConditionObjective, ExcitationConfig, ExcitationLimits,
                                                optimize_excitation)
from planners.identification.excitation.optimize import _Epigraph
from planners.identification.pipeline import IdentifyConfig

PAPER = IdentifyConfig()


@pytest.fixture(scope="module")
def base(model):
    return find_base_parameters(model, PAPER.base_samples, PAPER.seed)


@pytest.fixture(scope="module")
def limits(scenario, model):
    return ExcitationLimits.from_scenario(scenario, model, PAPER.excitation)


@pytest.fixture(scope="module")
def args(scenario, model, base, clearance, limits):
    """optimize_excitation's arguments as identify() passes them for the paper's scenario."""
    return (model, base, clearance, limits, np.asarray(scenario.limits.tau_max_nm, float), PAPER.excitation,
            PAPER.seed)


@pytest.fixture(scope="module")
def shipped():
    return store.read_stored(store.PAPER_ASSET)


@pytest.fixture
def no_optimizing(monkeypatch, shipped):
    """Replace the optimization by a stub that records its calls and returns the shipped result."""
    calls = []

    def stub(*a, **kw):
        calls.append(a)
        return shipped["result"]

    monkeypatch.setattr(store, "optimize_excitation", stub)
    return calls


def test_shipped_key_matches_the_paper_scenario(args, shipped):
    """Fails when the scenario's robot or limits, the URDF, the ExcitationConfig defaults, the seed
    or REVISION change: then regenerate the file (store.REGENERATE)."""
    inputs = store.key_inputs(*args)
    changed = sorted(k for k in inputs if inputs[k] != shipped["key_inputs"].get(k))
    assert not changed, f"stored excitation is stale in {changed}; regenerate: {store.REGENERATE}"
    assert store.digest(inputs) == shipped["key"]


def test_key_ignores_the_plants_truth_and_follows_the_robot(scenario, args):
    from waiter_env.robot.truth import TruthSpec

    key = store.digest(store.key_inputs(*args))
    nominal = scenario.with_truth(TruthSpec())
    model_n = nominal.robot_model()
    assert store.digest(store.key_inputs(model_n, *args[1:])) == key
    heavier = scenario.replace(friction__viscous_nm_s_rad=np.array(scenario.friction.viscous_nm_s_rad) * 1.01)
    assert store.digest(store.key_inputs(heavier.robot_model(), *args[1:])) != key


def test_matching_key_loads_without_optimizing(args, shipped, no_optimizing):
    result = store.excitation_for(*args, progress=False)
    assert no_optimizing == []
    assert result.source["kind"] == "stored" and result.source["asset"] == "excitation_paper.json"
    assert result.source["key"] == shipped["key"]
    np.testing.assert_array_equal(result.optimized.coefficients, shipped["result"].optimized.coefficients)
    body = {k: v for k, v in result.to_json().items() if k != "source"}
    assert store.digest(body) == json.loads(store.PAPER_ASSET.read_text())["result_sha256"]


@pytest.mark.parametrize("change", ["config", "seed", "flag"])
def test_mismatching_key_or_the_flag_optimizes(args, no_optimizing, change):
    model, base, clearance, limits, tau, config, seed = args
    if change == "config":
        config = ExcitationConfig(max_iter=config.max_iter - 1)
    elif change == "seed":
        seed += 1
    result = store.excitation_for(model, base, clearance, limits, tau, config, seed, progress=False,
                                  optimize=change == "flag")
    assert len(no_optimizing) == 1 and result.source["kind"] == "optimized"
    assert ("asked for" in result.source["reason"]) == (change == "flag")


@pytest.mark.parametrize("damage", ["truncated", "not json", "edited", "wrong format", "bad shape"])
def test_bad_stored_file_is_one_warning_then_optimizes(tmp_path, args, no_optimizing, caplog, damage):
    text = store.PAPER_ASSET.read_text()
    doc = json.loads(text)
    if damage == "truncated":
        text = text[:len(text) // 2]
    elif damage == "not json":
        text = "\x00\x01 binary"
    elif damage == "edited":
        doc["result"]["optimized"]["coefficients"][0][1] += 1e-9
        text = json.dumps(doc)
    elif damage == "wrong format":
        text = json.dumps({**doc, "format": "something else"})
    else:
        doc["result"]["optimized"]["coefficients"] = [[1.0, 2.0]]
        doc["result_sha256"] = store.digest(doc["result"])
        text = json.dumps(doc)
    bad = tmp_path / "excitation_bad.json"
    bad.write_text(text)
    with caplog.at_level(logging.WARNING, logger=store.__name__):
        result = store.excitation_for(*args, progress=False, stored=[bad])
    assert len(no_optimizing) == 1 and result.source["kind"] == "optimized"
    (record,) = caplog.records
    assert "\n" not in record.getMessage() and str(bad) in record.getMessage()
    with pytest.raises(IdentificationError, match="stored excitation"):
        store.read_stored(bad)


def test_saved_file_reads_back_exactly(tmp_path, args, no_optimizing):
    used = store.excitation_for(*args, progress=False, optimize=True)
    path = store.save_stored(tmp_path / "excitation_copy.json", used)
    assert [p.name for p in tmp_path.iterdir()] == ["excitation_copy.json"]  # nothing half-written left
    again = store.excitation_for(*args, progress=False, stored=[path])
    assert again.source["kind"] == "stored" and again.source["asset"] == "excitation_copy.json"
    strip = lambda r: {k: v for k, v in r.to_json().items() if k != "source"}  # noqa: E731
    assert strip(again) == strip(used)


def test_saving_needs_the_key(shipped, tmp_path):
    with pytest.raises(IdentificationError, match="key"):
        store.save_stored(tmp_path / "x.json", shipped["result"])


def test_line_search_values_equal_log_eigenvalues_bit_for_bit(model, base, scenario, shipped, rng):
    config = PAPER.excitation
    objective = ConditionObjective(model, base, scenario.limits.tau_max_nm, config.w0_rad_s,
                                   config.n_harmonics, config.n_objective)
    epigraph = _Epigraph(objective, None, 66, config.n_low_eigen, config.n_high_eigen)
    x = shipped["result"].optimized.coefficients.ravel()
    for xk in (x, x + 1e-3 * rng.standard_normal(x.size)):
        full, _ = objective.log_eigenvalues(xk, config.n_low_eigen, config.n_high_eigen)
        assert np.array_equal(epigraph.log_eigenvalues(xk), full)


def test_cli_save_excitation_needs_a_json_path(tmp_path, capsys):
    from waiter_cli import main

    assert main(["identify", "--save-excitation", str(tmp_path / "x.txt"), "--out", str(tmp_path)]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert "--save-excitation" in line and "x.txt" in line


@pytest.mark.slow
def test_stored_excitation_equals_a_fresh_optimization(args, shipped):
    """Bit for bit, as long as the libraries and BLAS threads are those the file was made with
    (SLSQP's path follows floating-point rounding)."""
    if shipped["environment"] != store.environment():
        pytest.skip(f"numerical environment differs from the stored file's: {shipped['environment']}")
    fresh = optimize_excitation(*args, progress=False)
    strip = lambda r: {k: v for k, v in r.to_json().items() if k != "source"}  # noqa: E731
    np.testing.assert_array_equal(fresh.optimized.coefficients, shipped["result"].optimized.coefficients)
    assert strip(fresh) == strip(shipped["result"])


def test_waiter_identify_says_where_the_excitation_came_from(tmp_path, capsys):
    from waiter_cli import main

    assert main(["identify", "--out", str(tmp_path), "--quiet"]) == 0
    assert "excitation: stored result excitation_paper.json" in capsys.readouterr().err
    source = json.loads((tmp_path / "identified.json").read_text())["excitation"]["source"]
    assert source["kind"] == "stored" and source["asset"] == "excitation_paper.json"
