import signal

import numpy as np
import pytest

from waiter_env.scenario import load_scenario


@pytest.fixture(scope="session", autouse=True)
def ctrl_c_reaches_the_tests():
    """A suite started in the background (``make test &``, nohup) inherits SIGINT ignored: Python
    then installs no handler and the commands it starts ignore SIGINT too, so the Ctrl-C tests
    would test nothing. Python's own handler is put in place for the session."""
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        yield
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, signal.SIG_IGN)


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
