"""The robust plan: it keeps the cups where the nominal plan slides them, costs little t_e, puts its
cones at the corner worlds, and a range too wide for any motion is one line, exit 2, before IPOPT runs."""
import json

import numpy as np
import pytest

import waiter_cli
from planners.ocp import WaiterOcp
from planners.ocp.robust import robust_cones
from waiter_env.control import with_cup_payload
from waiter_env.robot.model import stick_ratios
from waiter_env.trajectory import Trajectory
from support import cli, edited

# the acceptance's world: mu 0.27 where 0.34 is believed, every cup 8 mm off in x and y
HIDDEN = {"mu": 0.27, "cup_offsets_m": [[0.008, 0.008], [0.008, -0.008], [-0.008, 0.008], [-0.008, -0.008]]}


@pytest.fixture(scope="module")
def runs(tmp_path_factory, scenario):
    """`waiter plan` and `waiter plan --robust` on the hidden world's scenario, each then `waiter run`."""
    tmp = tmp_path_factory.mktemp("robust")
    world = tmp / "hidden.toml"
    world.write_text(scenario.with_cup_truth(**HIDDEN).to_toml())
    out = {}
    for name, extra in (("nominal", ()), ("robust", ("--robust",))):
        code = waiter_cli.main([str(a) for a in ("plan", "--scenario", world, "--out", tmp / name, "--no-plots",
                                                 "--no-level-check", *extra)])
        assert code == 0, name
        run_code = waiter_cli.main(["run", str(tmp / name / "plan.npz"), "--out", str(tmp / f"run_{name}")])
        out[name] = {"plan": json.loads((tmp / name / "plan.json").read_text()), "exit": run_code,
                     "run": json.loads((tmp / f"run_{name}" / "run.json").read_text()),
                     "traj": Trajectory.load(tmp / name / "plan.npz")}
    return out


def test_the_robust_plan_keeps_the_cups_where_the_nominal_plan_slides_them(runs):
    nominal, robust = runs["nominal"], runs["robust"]
    assert nominal["exit"] == 1 and not nominal["run"]["checks"]["cup_slip"]["ok"]
    assert robust["exit"] == 0 and max(robust["run"]["max_cup_slip_m"]) < 1e-3
    assert robust["plan"]["t_e"] <= 1.10 * nominal["plan"]["t_e"]
    for name in runs:  # both runs name the world they ran in
        assert runs[name]["run"]["truth"]["cups"]["mu"] == 0.27


def test_plan_json_compares_with_the_nominal_plan_and_names_what_binds(runs):
    rb = runs["robust"]["plan"]["robust"]
    assert rb["t_e_nominal"] == pytest.approx(runs["nominal"]["plan"]["t_e"], rel=1e-6)
    assert rb["t_e_ratio"] == pytest.approx(rb["t_e"] / rb["t_e_nominal"]) and rb["t_e_ratio"] > 1.0
    assert rb["binds"] == "mu" and rb["binds_as"] == "uncertainty.mu = [0.26, 0.4]"
    shares = rb["cost_first_order_s"]
    assert set(shares) == {"mu", "cup_position_m", "com_height_factor", "cup_mass_factor"}
    assert shares["mu"] > shares["cup_position_m"] > 0  # to first order they add up to about the cost
    assert 0.7 < sum(shares.values()) / rb["cost_s"] < 1.3
    assert rb["worlds"] == 32 and len(rb["non_slip_per_cup"]) == 4 and max(rb["non_slip_per_cup"]) < 1.001


def test_the_robust_plan_feeds_forward_the_nominal_cups(runs, scenario, model):
    """Its torque limit is planned with the heaviest cups, but tau_ff is the cell's best guess."""
    traj = runs["robust"]["traj"]
    k = slice(0, None, 400)
    expected = with_cup_payload(model, scenario.cups).inverse_dynamics(traj.q[k], traj.qd[k], traj.qdd[k])
    assert np.allclose(traj.tau_ff[k], expected, atol=1e-6)


def test_the_corner_worlds_bound_every_world_in_the_box(runs, scenario, model):
    """The cone's violation is convex in the cup point, so no point of a cup's position box at any
    fill height asks more friction than the worst of its 8 corners (sampled along the plan)."""
    cones = robust_cones(scenario)
    assert len(cones) == 32 and np.allclose(cones.mu, 0.26)
    traj, rng = runs["robust"]["traj"], np.random.default_rng(5)
    corners = model.with_cup_points(cones.points_m)
    cups = np.asarray(scenario.cups.positions_m, float)
    inside = cups[cones.cups].copy()
    inside[:, :2] += rng.uniform(-0.008, 0.008, (len(cones), 2))
    inside[:, 2] += rng.uniform(-0.004, 0.004, len(cones))  # com 0.8-1.2 x 0.02 m
    sampled = model.with_cup_points(inside)
    for i in range(0, len(traj.t), 97):
        state = traj.q[i], traj.qd[i], traj.qdd[i]
        worst = stick_ratios(corners.cup_specific_forces(*state), 0.26)
        seen = stick_ratios(sampled.cup_specific_forces(*state), 0.26)
        for c in range(4):
            assert seen[cones.cups == c].max() <= worst[cones.cups == c].max() + 1e-9


@pytest.mark.parametrize("values, fragments", [
    ({"cup_mass_factor": [0.7, 100.0]}, ["torque of joint 2", "uncertainty.cup_mass_factor = [0.7, 100]"]),
    ({"mu": [0.0005, 0.4]}, ["slides or tips", "uncertainty.mu = [0.0005, 0.4]"]),
], ids=["heaviest-cups", "lowest-mu"])
def test_a_range_too_wide_for_any_motion_is_refused_before_ipopt(tmp_path, capfd, monkeypatch, values, fragments):
    """Refused by the checks before the first IPOPT iteration (benchmarks/uncertainty.py times it)."""
    def no_solve(*args, **kwargs):
        raise AssertionError("IPOPT ran on a range no motion fits")

    monkeypatch.setattr(WaiterOcp, "solve", no_solve)
    code, lines = cli(capfd, "plan", "--robust", "--scenario", edited(tmp_path, "uncertainty", **values),
                      "--out", tmp_path / "plan", "--no-plots")
    assert code == 2 and len(lines) == 1 and "Traceback" not in lines[0], lines
    assert all(f in lines[0] for f in fragments), lines[0]
    assert not (tmp_path / "plan" / "plan.npz").exists()


def test_a_robust_plan_needs_ranges(tmp_path, capfd, scenario):
    exact = tmp_path / "exact.toml"
    exact.write_text(scenario.replace(uncertainty={}).to_toml())
    code, lines = cli(capfd, "plan", "--robust", "--scenario", exact, "--out", tmp_path / "plan", "--no-plots")
    assert code == 2 and len(lines) == 1 and "needs an [uncertainty] section" in lines[0], lines
