"""What the HIL tests share (no tests here): a rig with the six drives on a plant. The plans come
from ``tests/support.py`` (``gentle_plan``) and the session fixtures of ``tests/conftest.py``."""
import warnings

from hil.busload import BusLoadWarning
from hil.runner import HilConfig, HilRig
from waiter_env.plant.simulation import PlantConfig


def make_rig(scenario, q0, config=HilConfig(), with_cups=False, **kwargs):
    """``HilRig`` at ``q0`` without the cups unless asked, its bus-load warning silenced."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", BusLoadWarning)
        return HilRig(scenario, config, q0, plant_config=PlantConfig(with_cups=with_cups), **kwargs)
