"""Every bad scenario gets a one-line error that names the field and the value."""
import copy
import tomllib

import numpy as np
import pytest

from waiter_env.errors import ScenarioError
from waiter_env.scenario import PAPER_SCENARIO, Scenario, load_scenario


@pytest.fixture(scope="module")
def raw():
    return tomllib.loads(PAPER_SCENARIO.read_text())


def broken(raw, section, key, value):
    out = copy.deepcopy(raw)
    if value is KeyError:
        del out[section][key]
    else:
        out[section][key] = value
    return out


def assert_one_line_error(raw_dict, *fragments):
    with pytest.raises(ScenarioError) as info:
        Scenario.from_dict(raw_dict, "test.toml")
    message = str(info.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message, message


def test_paper_scenario_loads(scenario):
    assert scenario.cups.mu == 0.34
    assert scenario.cups.count == 4
    assert scenario.ocp.n_intervals == 250 and scenario.ocp.k_jerk == 1e-5
    assert scenario.plant.dt_s == 4e-4 and scenario.limits.margin == 0.9
    assert np.allclose(scenario.path.control_points_m[2], [1.8, 0.0, 0.2])


def test_round_trip_through_dict(scenario):
    again = Scenario.from_dict(scenario.to_dict())
    assert again.to_dict() == scenario.to_dict()


def test_unknown_key(raw):
    assert_one_line_error(broken(raw, "cups", "colour", "red"), "unknown key cups.colour")


def test_unknown_section(raw):
    out = copy.deepcopy(raw)
    out["weather"] = {"rain": 1}
    assert_one_line_error(out, "unknown section [weather]")


def test_wrong_shape(raw):
    assert_one_line_error(broken(raw, "limits", "tau_max_nm", [1126.0, 1126.0]),
                          "limits.tau_max_nm", "shape (6,)", "(2,)")


def test_wrong_shape_of_control_points(raw):
    assert_one_line_error(broken(raw, "path", "control_points_m", [[0.0, 1.0]] * 5),
                          "path.control_points_m", "shape (n, 3)")


@pytest.mark.parametrize("mu", [0.0, -0.34])
def test_mu_not_positive(raw, mu):
    assert_one_line_error(broken(raw, "cups", "mu", mu), "cups.mu must be > 0", str(mu))


def test_cup_off_the_tray(raw):
    positions = copy.deepcopy(raw["cups"]["positions_m"])
    positions[2] = [0.33, 0.055, 0.02]
    assert_one_line_error(broken(raw, "cups", "positions_m", positions),
                          "cups.positions_m[2]", "0.33", "leaves the tray")


def test_non_finite_number(raw):
    assert_one_line_error(broken(raw, "limits", "margin", float("nan")), "limits.margin", "non-finite")
    assert_one_line_error(broken(raw, "friction", "coulomb_nm", [1, 1, 1, float("inf"), 1, 1]),
                          "friction.coulomb_nm", "non-finite")


def test_path_leaves_the_workspace(raw):
    cp = copy.deepcopy(raw["path"]["control_points_m"])
    cp[2] = [2.6, 0.0, 0.2]
    assert_one_line_error(broken(raw, "path", "control_points_m", cp),
                          "path leaves the workspace at s =", "out of reach")


def test_missing_required_key(raw):
    assert_one_line_error(broken(raw, "friction", "viscous_nm_s_rad", KeyError),
                          "missing key friction.viscous_nm_s_rad")


def test_missing_file_and_bad_toml(tmp_path):
    with pytest.raises(ScenarioError, match="scenario file not found"):
        load_scenario(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[cups\nmu = ")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
