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


@pytest.fixture(scope="session")
def paper_plan(scenario):
    """The time-optimal plan of the paper's scenario on the nominal model (~10 s), once per session."""
    ocp = pytest.importorskip("planners.ocp")
    return ocp.plan(scenario, options=ocp.OcpOptions(progress=False))


@pytest.fixture
def rng():
    return np.random.default_rng(20261214)
