import numpy as np
import pytest

from waiter_env.scenario import load_scenario


@pytest.fixture(scope="session")
def scenario():
    return load_scenario()


@pytest.fixture(scope="session")
def model(scenario):
    return scenario.robot_model()


@pytest.fixture(scope="session")
def clearance(scenario):
    """The identification's clearance checker (its own PyBullet client), once per session."""
    from planners.identification.clearance import Clearance

    with Clearance(scenario) as c:
        yield c


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)
