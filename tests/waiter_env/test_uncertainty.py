"""What the methods do not know: [uncertainty]'s ranges are validated, the cups' truth in [truth]
reaches the plant and the judges and nothing that decides a motion, and a malformed range or cup
truth is one line and exit 2."""
import json

import numpy as np
import pybullet as pb
import pytest

from planners.ocp import OcpOptions, WaiterOcp, planning_model
from waiter_env.env.waiter import WaiterEnv
from waiter_env.plant.simulation import CUP_FOOT_RADIUS_M, Plant, PlantConfig, default_start
from waiter_env.uncertainty import UncertaintySpec
from support import assert_one_line, cli, edited, hold_torque, tilted_pose

HIDDEN = {"mu": 0.27, "cup_mass_factor": 1.25, "com_height_factor": 1.15,
          "cup_offsets_m": [[0.008, 0.008], [0.008, -0.008], [-0.008, 0.008], [-0.008, -0.008]]}


def test_the_paper_scenario_states_what_is_uncertain(scenario):
    u = scenario.uncertainty
    assert not u.is_empty and scenario.truth.cups_are_nominal
    low, high = u.mu_range(scenario.cups.mu)
    assert low < scenario.cups.mu < high and u.position_box_m > 0
    assert u.mass_factor_range()[0] < 1 < u.mass_factor_range()[1]
    assert u.com_factor_range()[0] < 1 < u.com_factor_range()[1]
    assert UncertaintySpec().is_empty and UncertaintySpec().mu_range(0.34) == (0.34, 0.34)


def test_a_range_left_out_is_known_exactly(scenario):
    exact = scenario.replace(uncertainty={"mu": [0.3, 0.4]})
    u = exact.uncertainty
    assert u.mu_range(0.34) == (0.3, 0.4) and u.position_box_m == 0 and u.mass_factor_range() == (1.0, 1.0)


def test_uncertain_draws_stay_in_their_ranges(scenario):
    u, rng = scenario.uncertainty, np.random.default_rng(3)
    for _ in range(50):
        world = u.draw(rng, scenario.cups.mu, scenario.cups.count)
        assert 0.26 <= world["mu"] <= 0.40 and 0.7 <= world["cup_mass_factor"] <= 1.3
        assert 0.8 <= world["com_height_factor"] <= 1.2 and np.all(np.abs(world["cup_offsets_m"]) <= 0.008)
        drawn = scenario.with_cup_truth(**world)  # every draw is a valid world
        assert drawn.truth_within_uncertainty()


@pytest.mark.parametrize("values, fragments", [
    ({"mu": [0.40, 0.26]}, ["uncertainty.mu = [0.4, 0.26]", "low end 0.4 is above its high end 0.26"]),
    ({"mu": [0.20, 0.30]}, ["uncertainty.mu = [0.2, 0.3]", "nominal value (cups.mu = 0.34) lies outside"]),
    ({"mu": [-0.1, 0.4]}, ["uncertainty.mu = [-0.1, 0.4]", "must be > 0"]),
    ({"cup_mass_factor": [1.1, 1.3]}, ["uncertainty.cup_mass_factor = [1.1, 1.3]", "nominal factor 1"]),
    ({"com_height_factor": [0.8, 2.5]}, ["uncertainty.com_height_factor = [0.8, 2.5]", "outside a cup 0.04 m high"]),
    ({"cup_position_m": -0.002}, ["uncertainty.cup_position_m must be >= 0 m, got -0.002"]),
    ({"cup_position_m": 0.08}, ["uncertainty.cup_position_m = 0.08 m moves a cup off the tray"]),
    ({"cup_position_m": 0.03}, ["uncertainty.cup_position_m = 0.03 m can make cups", "overlap"]),
    ({"mu": [0.3]}, ["uncertainty.mu must be shape (2,)"]),
    ({"mu": [0.26, 1e300]}, ["uncertainty.mu = [0.26, 1e+300]", "high end must be <= 10"]),
    ({"cup_mass_factor": [0.0, 1.3]}, ["uncertainty.cup_mass_factor = [0, 1.3]", "must be > 0"]),
    ({"spread": 0.1}, ["unknown key uncertainty.spread"]),
], ids=lambda v: next(iter(v)) if isinstance(v, dict) else None)
def test_a_malformed_range_is_one_line(tmp_path, capfd, values, fragments):
    code, lines = cli(capfd, "scenario", edited(tmp_path, "uncertainty", **values))
    assert_one_line(code, lines, *fragments)


@pytest.mark.parametrize("values, fragments", [
    ({"mu": 0.0}, ["truth.mu must be in (0, 10], got 0"]),
    ({"mu": -0.3}, ["truth.mu must be in (0, 10], got -0.3"]),
    ({"cup_mass_factor": -1.0}, ["truth.cup_mass_factor must be in (0, 100], got -1"]),
    ({"com_height_factor": 2.5}, ["truth.com_height_factor = 2.5", "outside a cup 0.04 m high"]),
    ({"cup_offsets_m": [[0.0, 0.0]]}, ["truth.cup_offsets_m must be one [dx, dy] per cup", "got shape (1, 2)"]),
    ({"cup_offsets_m": [[0.0, 0.0, 0.0]] * 4}, ["truth.cup_offsets_m must be shape (n, 2)"]),
    ({"mu": float("nan")}, ["truth.mu holds a non-finite number"]),
    ({"cup_offsets_m": [[0.0, 0.0], [0.0, 0.0], [0.2, 0.0], [0.0, 0.0]]}, ["truth.cup_offsets_m[2] puts cup 3 at",
                                                                         "leaves the tray"]),
    ({"cup_offsets_m": [[0.0, 0.04], [0.0, -0.04], [0.0, 0.0], [0.0, 0.0]]},
     ["truth.cup_offsets_m makes cups 1 and 2 overlap"]),
], ids=lambda v: next(iter(v)) if isinstance(v, dict) else None)
def test_a_malformed_cup_truth_is_one_line(tmp_path, capfd, values, fragments):
    code, lines = cli(capfd, "scenario", edited(tmp_path, "truth", **values))
    assert_one_line(code, lines, *fragments)


def test_a_truth_outside_the_ranges_is_allowed_and_said(scenario):
    """The truth may leave the ranges (what happens when a method was told wrong); the records say so."""
    wet = scenario.with_cup_truth(mu=0.2)
    assert not wet.truth_within_uncertainty() and wet.truth_report()["cups"]["within_uncertainty"] is False


def test_the_plant_simulates_the_true_cups(scenario):
    """PyBullet's cups carry the true mu and mass and stand at their true points, filled to the
    true height; the nominal world's do not."""
    hidden = scenario.with_cup_truth(**HIDDEN)
    for world, mu, mass, shift, com in ((scenario, 0.34, 0.15, 0.0, 0.02),
                                        (hidden, 0.27, 0.15 * 1.25, 0.008, 0.02 * 1.15)):
        with Plant(world, PlantConfig()) as plant:
            c, links = plant.client, plant.cups.links
            assert [c.getDynamicsInfo(plant.robot_id, k)[1] for k in links] == pytest.approx([mu] * 4)
            assert [c.getDynamicsInfo(plant.robot_id, k)[0] for k in links] == pytest.approx([mass] * 4)
            pos = plant.cup_readouts()[0]
            assert np.allclose(np.abs(pos[:, :2] - np.asarray(scenario.cups.positions_m)[:, :2]), shift, atol=1e-6)
            assert np.allclose(pos[:, 2], com, atol=1e-6)
            feet = [pb.getCollisionShapeData(plant.robot_id, k, physicsClientId=plant._cid)[0][5][2] for k in links]
            assert np.allclose(np.array(feet) + com, CUP_FOOT_RADIUS_M, atol=1e-9)  # its foot on the tray top


def test_a_cup_slides_at_its_true_mu_not_the_nominal_one(scenario, model):
    """A tray held still at atan(0.30), between atan(true mu 0.27) and atan(nominal 0.34), keeps
    the nominal world's cups and loses the hidden world's: the plant's friction is the truth's."""
    q = tilted_pose(model, default_start(scenario), [0.0, 1.0, 0.0], np.arctan(0.30))
    slips = []
    for world in (scenario, scenario.with_cup_truth(mu=0.27)):
        with Plant(world, PlantConfig(), q0=q) as plant:
            while plant.t_s < 0.4:
                plant.step(hold_torque(model, plant, q))
            slips.append(float(plant.cup_readouts()[1].max()))
    assert slips[0] < 1e-4 and slips[1] > 5e-3, slips


def test_no_method_sees_the_cups_truth(scenario):
    """A different cup truth changes no OCP (its parameters and bounds), no model and the env's
    observation only where it measures the cups on the tray (a tray camera)."""
    hidden = scenario.with_cup_truth(**HIDDEN)
    options = OcpOptions(progress=False)
    ocps = [WaiterOcp(s, planning_model(s, None, options), options) for s in (scenario, hidden)]
    for a, b in zip(ocps[0].bounds(0.34), ocps[1].bounds(0.34)):
        assert np.array_equal(a, b)
    assert np.array_equal(scenario.robot_model().standard_parameters(), hidden.robot_model().standard_parameters())
    envs = [WaiterEnv(s) for s in (scenario, hidden)]
    try:
        (a, _), (b, _) = (env.reset(seed=0) for env in envs)
        cups = envs[0].obs_slices()["cups"]
        differ = np.flatnonzero(a != b)
        assert differ.size and np.all((differ >= cups.start) & (differ < cups.stop))
        assert np.allclose(np.abs(b[cups]), 0.008, atol=1e-6)  # the camera sees each cup 8 mm off in x and y
        assert envs[0].mu == envs[1].mu == scenario.cups.mu
    finally:
        for env in envs:
            env.close()


def test_run_json_names_the_true_cups(tmp_path, capfd, scenario):
    """`waiter hold` on a hidden world: its JSON's truth block has the cups' true values."""
    path = tmp_path / "hidden.toml"
    path.write_text(scenario.with_cup_truth(**HIDDEN).to_toml())
    code, _ = cli(capfd, "hold", "--scenario", path, "--seconds", "0.05", "--out", tmp_path / "hold")
    assert code in (0, 1)
    cups = json.loads((tmp_path / "hold" / "hold.json").read_text())["truth"]["cups"]
    assert cups["mu"] == 0.27 and cups["mass_kg"] == pytest.approx(0.15 * 1.25)
    assert np.allclose(cups["offsets_m"], HIDDEN["cup_offsets_m"]) and cups["nominal"] is False
    assert cups["com_height_m"] == pytest.approx(0.023) and cups["within_uncertainty"] is True
