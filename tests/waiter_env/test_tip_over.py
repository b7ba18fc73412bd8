"""Tall cups tip before they slide: the planner keeps them upright (|f_t| <= (r / h_com) f_z in E
beside eq. 18), and the rotating-cup plant shows the constraint is needed."""
import numpy as np
import pytest

from planners.ocp import OcpOptions, plan
from waiter_env.plant.backend import SimBackend
from waiter_env.control import FeedForward, with_cup_payload
from waiter_env.errors import ScenarioError
from waiter_env.run.execute import reference
from waiter_env.robot.truth import TruthSpec

TALL = {"cups__radius_m": 0.02, "cups__height_m": 0.12, "cups__com_height_m": 0.06, "cups__mu": 0.5, "uncertainty": {}}


@pytest.fixture(scope="module")
def tall(scenario):
    """Tall cups (r / h_com = 1/3 below mu = 0.5) on the nominal robot, so that only the cups differ."""
    positions = np.asarray(scenario.cups.positions_m, float).copy()
    positions[:, 2] = 0.06
    return scenario.replace(**TALL, cups__positions_m=positions).with_truth(TruthSpec())


def max_tilt_deg(scenario, trajectory) -> tuple[float, float]:
    """The plan run in the rotating-cup plant: (largest cup tilt in deg, largest in-plane slip in m)."""
    model = with_cup_payload(scenario.robot_model(), scenario.cups)
    q, qd, qdd = reference(trajectory, 250)
    tau_ff = FeedForward(model).torque(q, qd, qdd)
    tilt, slip = 0.0, 0.0
    with SimBackend(scenario, q0=trajectory.q[0], cup_rotation=True) as backend:
        backend.reset(seed=0, q0=trajectory.q[0])
        for i in range(len(q) - 1):
            backend.track(q[i:i + 1], qd[i:i + 1], tau_ff[i:i + 1])
            if i % 10 == 0:
                tilt = max(tilt, float(np.degrees(backend.plant.cup_tilt_rad().max())))
                slip = max(slip, float(backend.plant.cup_slip_m().max()))
    return tilt, slip


def test_tall_cups_tip_before_they_slide(tall):
    assert tall.cups.tip_ratio < tall.cups.mu and tall.cups.binding() == ["tip"] * 4


def test_the_tip_constraint_keeps_tall_cups_upright_and_is_needed(tall):
    options = OcpOptions(progress=False, level_check=False, n_intervals=100)
    upright = plan(tall, options=options)
    assert upright.meta["cup_binding"] == ["tip"] * 4
    assert upright.meta["cup_cone_coefficient"] == pytest.approx([1 / 3] * 4)
    tilt, slip = max_tilt_deg(tall, upright)
    assert tilt < 2.0 and slip < 1e-3, (tilt, slip)
    careless = plan(tall, options=OcpOptions(progress=False, level_check=False, n_intervals=100, tip=False))
    assert careless.t_e < upright.t_e  # friction alone would allow a faster motion ...
    tilt_careless, _ = max_tilt_deg(tall, careless)
    assert tilt_careless > 2.0, tilt_careless  # ... that tips a cup


def test_a_centre_of_mass_outside_the_cup_or_a_floating_base_is_refused(scenario):
    with pytest.raises(ScenarioError, match="com_height_m = 0.05 m puts the centre of mass outside"):
        scenario.replace(cups__com_height_m=0.05)
    with pytest.raises(ScenarioError, match=r"positions_m\[0\] z = 0.02 m puts the cup's base at z = -0.0400"):
        scenario.replace(cups__height_m=0.12)  # the centre of mass would be 6 cm up, the base under the tray


def test_rotation_is_a_scenario_setting(scenario):
    rotating = scenario.replace(plant__cup_rotation=True)
    with SimBackend(rotating) as backend:
        assert backend.plant.cup_rotation and backend.plant.cup_tilt_rad().shape == (4,)
        assert np.all(backend.plant.cup_tilt_rad() < 1e-6)
    with pytest.raises(ScenarioError, match="plant.cup_rotation must be true or false, got 1"):
        scenario.replace(plant__cup_rotation=1)
