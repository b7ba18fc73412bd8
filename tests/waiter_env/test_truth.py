"""The plant is the true robot, not the nominal model: only the plant reads [truth]; every run
names the robot it simulated; a truth no body can have is refused."""
import json
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pinocchio as pin
import pytest

from waiter_env.plant.simulation import Plant, PlantConfig, default_start
from waiter_env.scenario import load_scenario
from waiter_env.robot.truth import COM_SHIFT_M, FRICTION_FACTOR, MASS_DEVIATION, TruthSpec, true_robot_model
from support import ROOT

# the modules that may read a scenario's truth: the plant, the truth itself, the scenario that
# carries it, and the writers and judges of what a run simulated (never a planner or controller)
MAY_READ_TRUTH = {"waiter_env/plant/simulation.py", "waiter_env/robot/truth.py", "waiter_env/scenario.py",
                  "waiter_env/cli.py", "planners/identification/pipeline.py", "hil/replay.py",
                  "waiter_env/run/cli.py"}


def test_paper_truth_has_the_documented_sizes(scenario):
    truth = scenario.truth
    dev = np.abs(truth.mass_factors - 1.0)
    assert np.all((dev >= MASS_DEVIATION[0] - 1e-12) & (dev <= MASS_DEVIATION[1] + 1e-12))
    shift = np.linalg.norm(truth.com_offset_m, axis=1)
    assert np.all((shift >= COM_SHIFT_M[0]) & (shift <= COM_SHIFT_M[1]))
    for f in (truth.viscous_factors, truth.coulomb_factors):
        assert np.all((f >= FRICTION_FACTOR[0]) & (f <= FRICTION_FACTOR[1]))
    assert truth.payload_mass_kg > 0 and not truth.is_nominal


def test_seeded_truth_is_reproducible_physical_and_in_range(scenario):
    text = scenario.urdf.read_text()
    a, b, c = (TruthSpec.random(k, text) for k in (3, 3, 4))
    assert np.array_equal(a.mass_factors, b.mass_factors) and np.array_equal(a.com_offset_m, b.com_offset_m)
    assert not np.array_equal(a.mass_factors, c.mass_factors)
    for seed in range(20):
        truth = scenario.with_random_truth(seed).truth  # validated: every body physical
        dev = np.abs(truth.mass_factors - 1.0)
        assert np.all((dev >= MASS_DEVIATION[0]) & (dev <= MASS_DEVIATION[1]))
        shift = np.linalg.norm(truth.com_offset_m, axis=1)
        assert np.all((shift >= COM_SHIFT_M[0] - 1e-12) & (shift <= COM_SHIFT_M[1] + 1e-12))


def test_only_the_plant_sees_the_truth(scenario):
    """A wildly different truth changes the plant and nothing that decides a motion: the nominal
    model, the planner's start and the env's first observation are identical."""
    from waiter_env.env.waiter import WaiterEnv

    nominal = scenario.with_truth(TruthSpec())
    heavy = scenario.with_truth(replace(scenario.with_random_truth(7).truth, payload_mass_kg=2.0))
    assert np.array_equal(nominal.robot_model().standard_parameters(), heavy.robot_model().standard_parameters())
    envs = [WaiterEnv(s) for s in (nominal, heavy)]
    try:
        (obs_a, _), (obs_b, _) = (env.reset(seed=0) for env in envs)
        assert np.array_equal(obs_a, obs_b)
        assert np.array_equal(envs[0].model.standard_parameters(), envs[1].model.standard_parameters())
    finally:
        for env in envs:
            env.close()
    # ... while the plants differ: PyBullet's inverse dynamics is the nominal model's in one only
    model = nominal.robot_model(friction=False)
    q, qd, qdd = default_start(nominal), np.full(6, 0.5), np.full(6, 2.0)
    gap = []
    for s in (nominal, heavy):
        with Plant(s, PlantConfig(with_cups=False)) as plant:
            tau = plant.client.calculateInverseDynamics(plant.robot_id, q.tolist(), qd.tolist(), qdd.tolist())
            gap.append(np.abs(np.array(tau) - model.rigid_body_torque(q, qd, qdd)).max())
    assert gap[0] < 1e-6 < 10.0 < gap[1]


def modules_naming(pattern: str, allowed: set) -> list[str]:
    """The project's modules outside ``allowed`` whose text matches ``pattern``."""
    regex = re.compile(pattern)
    return [rel for package in ("waiter_env", "planners", "hil") for path in sorted((ROOT / package).rglob("*.py"))
            if (rel := path.relative_to(ROOT).as_posix()) not in allowed and regex.search(path.read_text())]


def test_no_planner_or_controller_reads_the_truth():
    """Static guard: ``.truth`` and ``true_robot_model`` appear only in the modules allowed to."""
    assert modules_naming(r"\.truth\b|true_robot_model|plant_urdf_text", MAY_READ_TRUTH) == []


def test_no_method_reads_the_cups_truth():
    """Static guard: the cups' true world (``true_cups``, ``with_cup_truth``) is read by the
    plant, the scenario that carries it and the bench that builds the worlds and tells the oracle
    (the online re-planner, planners/mpc.py, among the rest, never)."""
    allowed = {"waiter_env/scenario.py", "waiter_env/plant/simulation.py", "planners/bench/config.py",
               "planners/bench/episode.py"}
    assert modules_naming(r"true_cups\(|with_cup_truth\(", allowed) == []


def test_plant_urdf_is_the_robot_the_plant_simulates(scenario, tmp_path):
    """plant.urdf loads in Pinocchio with the truth's masses and the payload, no cups, and is the
    model ``true_robot_model`` judges with (tests/waiter_env/test_model.py holds it equal to PyBullet's)."""
    path = scenario.write_plant_urdf(tmp_path)
    assert "<cup" not in path.read_text() and "cup0" not in path.read_text()
    truth_model = pin.buildModelFromUrdf(str(path))
    nominal = scenario.robot_model(friction=False).model
    for j in range(1, 6):
        ratio = truth_model.inertias[j].mass / nominal.inertias[j].mass
        assert ratio == pytest.approx(scenario.truth.mass_factors[j - 1], rel=1e-9)
    tray_extra = truth_model.inertias[6].mass - nominal.inertias[6].mass
    assert tray_extra == pytest.approx(scenario.truth.mass_factors[5] * 0.3 - 0.3 + scenario.truth.payload_mass_kg)
    report = scenario.truth_report()
    assert report["links"]["tray"]["mass_kg"] == pytest.approx(1.5 + scenario.truth.payload_mass_kg)
    true = true_robot_model(scenario, friction=False)
    assert np.allclose(true.standard_parameters()[:60],
                       np.concatenate([truth_model.inertias[i].toDynamicParameters() for i in range(1, 7)]))


def cli(*args):
    return subprocess.run([sys.executable, "-m", "waiter_cli", *args], capture_output=True, text=True)


@pytest.mark.parametrize("edit, field", [
    (lambda t: t.replace("mass_factors = [1.08,", "mass_factors = [-0.1,"), "truth.mass_factors[0]"),
    (lambda t: t.replace("  [1.08, 1.10, 1.15],", "  [0.1, 0.1, 5.0],"), "truth.inertia_factors[3]"),
    (lambda t: t.replace("payload_mass_kg = 0.5", "payload_mass_kg = -1.0"), "truth.payload_mass_kg"),
])
def test_unphysical_truth_is_refused_in_one_line(tmp_path, scenario, edit, field):
    text = (ROOT / "waiter_env" / "scenarios" / "paper.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(edit(text))
    assert bad.read_text() != text
    result = cli("scenario", str(bad))
    lines = [line for line in result.stderr.strip().splitlines() if not line.startswith("pybullet build")]
    assert result.returncode == 2 and len(lines) == 1 and field in lines[0], result.stderr
    assert "Traceback" not in result.stderr


def test_triangle_inequality_names_the_moments(scenario):
    from waiter_env.errors import ScenarioError

    bad = np.ones((6, 3))
    bad[3] = [0.1, 0.1, 5.0]  # link_4 is slender (Izz small): its Ixx, Iyy shrunk below Izz's share
    with pytest.raises(ScenarioError, match=r"truth.inertia_factors\[3\].*triangle inequality"):
        scenario.with_truth(replace(scenario.truth, inertia_factors=bad))


def test_cli_truth_seed_reaches_the_plant(tmp_path):
    result = cli("hold", "--seconds", "0.05", "--truth-seed", "5", "--out", str(tmp_path))
    assert result.returncode in (0, 1), result.stderr
    doc = json.loads((tmp_path / "hold.json").read_text())
    drawn = load_scenario().with_random_truth(5).truth
    assert doc["truth"]["spec"]["mass_factors"] == pytest.approx(drawn.mass_factors.tolist())
    masses = [float(link.find("inertial/mass").get("value"))
              for link in ET.parse(tmp_path / "plant.urdf").getroot().findall("link") if link.get("name") == "link_1"]
    assert masses == pytest.approx([40.0 * drawn.mass_factors[0]])
    result = cli("hold", "--seconds", "0.05", "--truth-seed", "-1")
    assert result.returncode == 2 and "--truth-seed must be >= 0, got -1" in result.stderr
