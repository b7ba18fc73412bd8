"""One plan, one scenario; every command judges its outcome (issue: plans that cannot lie)."""
import json
import subprocess
import sys

import numpy as np
import pytest

from waiter_env.errors import PlanFileError
from waiter_env.trajectory import Trajectory
from support import ROOT, small_plan



def cli(*args):
    result = subprocess.run([sys.executable, "-m", "waiter_cli", *map(str, args)], capture_output=True, text=True)
    result.lines = [line for line in result.stderr.strip().splitlines() if not line.startswith("pybullet build")]
    return result


@pytest.fixture
def bound_plan(tmp_path, scenario, model):
    """A short, gentle plan bound to a 3-cup variant of the paper's scenario."""
    three = scenario.replace(cups__positions_m=np.asarray(scenario.cups.positions_m)[:3])
    plan = small_plan(three, three.robot_model(), n=20, t_e=2.0).bind(three)
    plan.save(tmp_path / "plan.npz")
    return tmp_path / "plan.npz", three


def test_the_plan_carries_its_scenario_and_the_summary_is_derived(bound_plan):
    path, three = bound_plan
    with np.load(path) as data:
        assert str(data["scenario_sha256"]) == three.sha256()
        assert "[cups]" in str(data["scenario_toml"])
    path.with_suffix(".json").unlink()  # the summary lost: nothing is
    plan = Trajectory.load(path)
    assert plan.scenario().cups.count == 3 and plan.scenario().sha256() == three.sha256()


def test_an_altered_scenario_is_caught(bound_plan):
    path, _ = bound_plan
    with np.load(path) as data:
        arrays = dict(data)
    arrays["scenario_toml"] = np.array(str(arrays["scenario_toml"]).replace("mu = 0.34", "mu = 0.5"))
    np.savez(path, **arrays)
    with pytest.raises(PlanFileError, match="does not match its SHA-256"):
        Trajectory.load(path).scenario()


def test_run_uses_the_plans_scenario_and_refuses_another(bound_plan, tmp_path):
    path, three = bound_plan
    result = cli("run", path, "--out", tmp_path / "run", "--settle", "0.02")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "run" / "run.json").read_text())
    assert len(summary["max_cup_slip_m"]) == 3 and summary["scenario_sha256"] == three.sha256()
    assert summary["ok"] and all(c["ok"] for c in summary["checks"].values())
    paper = ROOT / "waiter_env" / "scenarios" / "paper.toml"
    result = cli("run", path, "--scenario", paper, "--out", tmp_path / "other")
    assert result.returncode == 2 and len(result.lines) == 1
    assert "is not the plan's scenario: cups.positions_m differs" in result.lines[0]
    assert not (tmp_path / "other" / "run.json").exists()


def test_a_plan_without_its_scenario_is_refused(tmp_path, scenario, model):
    plan = small_plan(scenario, model, n=20, t_e=2.0)
    plan.meta.pop("scenario", None)
    plan.save(tmp_path / "plan.npz")
    result = cli("run", tmp_path / "plan.npz", "--out", tmp_path / "run")
    assert result.returncode == 2 and "carries no scenario" in result.lines[0] and len(result.lines) == 1


def test_plant_scenario_runs_the_plan_on_another_world_and_the_run_fails_its_check(bound_plan, tmp_path):
    """The paper's scenario with mu = 0.02: the cups slide, and `waiter run` says so (exit 1)."""
    path, three = bound_plan
    slick = tmp_path / "slick.toml"
    slick.write_text(three.replace(cups__mu=0.02, uncertainty={}).to_toml())
    result = cli("run", path, "--plant-scenario", slick, "--out", tmp_path / "run", "--settle", "0.02")
    assert result.returncode == 1, result.stderr
    assert any(line.startswith("waiter run: check failed: cup_slip") for line in result.lines)
    summary = json.loads((tmp_path / "run" / "run.json").read_text())
    assert not summary["checks"]["cup_slip"]["ok"] and summary["checks"]["cup_slip"]["value"] > 1e-3
    assert summary["plant_scenario_sha256"] != summary["scenario_sha256"] == three.sha256()


def test_a_plan_beyond_the_joint_limits_is_refused_before_it_runs(bound_plan, tmp_path):
    path, _ = bound_plan
    plan = Trajectory.load(path)
    plan.q[len(plan.t) // 2, 5] += 10.0  # q6 10 rad past anything
    plan.save(tmp_path / "bad.npz")
    result = cli("run", tmp_path / "bad.npz", "--out", tmp_path / "run")
    assert result.returncode == 2 and len(result.lines) == 1
    assert "setpoint refused" in result.lines[0] and "joint 6: position" in result.lines[0]
    assert not (tmp_path / "run").exists()


def test_hil_replay_judges_its_outcome_on_the_plans_world(bound_plan, tmp_path):
    path, three = bound_plan
    result = cli("hil", "replay", path, "--out", tmp_path / "hil")
    assert result.returncode == 0, result.stderr
    summary = json.loads((tmp_path / "hil" / "hil.json").read_text())
    assert len(summary["max_cup_slip_m"]) == 3 and summary["ok"]
    assert summary["scenario_sha256"] == three.sha256()


@pytest.mark.parametrize("damage", ["truncated", "empty"])
def test_a_damaged_plan_file_is_one_line(bound_plan, tmp_path, damage):
    path, _ = bound_plan
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 3] if damage == "truncated" else b"")
    result = cli("run", path, "--out", tmp_path / "run")
    assert result.returncode == 2 and len(result.lines) == 1 and "not a readable .npz" in result.lines[0]
    assert "Traceback" not in result.stderr


SIDECAR_DAMAGE = {"truncated": b'{"t_e": 1.6, "solver": {"st', "binary": bytes(range(256)), "list-shaped": b"[1, 2, 3]"}


@pytest.mark.parametrize("damage", SIDECAR_DAMAGE)
def test_a_damaged_summary_loses_nothing(bound_plan, damage):
    """plan.json is derived: a plan whose summary is damaged loads whole from its npz."""
    path, three = bound_plan
    before = Trajectory.load(path)
    path.with_suffix(".json").write_bytes(SIDECAR_DAMAGE[damage])
    after = Trajectory.load(path)
    assert after.meta == before.meta and after.scenario().sha256() == three.sha256()
    assert np.array_equal(after.q, before.q)


@pytest.mark.parametrize("damage", SIDECAR_DAMAGE)
def test_an_old_plan_with_a_damaged_summary_is_one_line(bound_plan, tmp_path, damage):
    """A plan written before the npz carried its report reads the report from plan.json."""
    path, _ = bound_plan
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files if k not in ("meta_json", "scenario_toml", "scenario_sha256")}
    old = tmp_path / "old" / "plan.npz"
    old.parent.mkdir()
    np.savez(old, **arrays)
    old.with_suffix(".json").write_bytes(SIDECAR_DAMAGE[damage])
    result = cli("run", old, "--out", tmp_path / "run")
    assert result.returncode == 2 and len(result.lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    assert ("not valid JSON" if damage != "list-shaped" else "must be a JSON object, got list") in result.lines[0]
