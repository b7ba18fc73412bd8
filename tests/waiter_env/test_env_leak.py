"""No native leak per reset (issue 14): 5000 resets may grow RSS by < 2 MB, so 1000 by < 0.4 MB.

The leak was PyBullet's file cache: the plant wrote its URDF to a new temporary file per reset,
and PyBullet keeps every file it reads by name (waiter_env/plant/simulation.py)."""
import os
import sys

import pytest

from waiter_env.env.randomization import RandomizeConfig
from waiter_env.env.waiter import EnvConfig, WaiterEnv

BOUND_MB_PER_5000 = 2.0


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm")
@pytest.mark.parametrize("config, resets", [(EnvConfig(), 1000), (EnvConfig(randomize=RandomizeConfig()), 300)])
def test_resets_do_not_grow_the_native_memory(scenario, config, resets):
    """The default env 1000 times, and the randomized one (a new world, URDF and truth each
    reset) 300 times, after a warm-up that lets the allocator reach its working set."""
    env = WaiterEnv(scenario, config=config)
    try:
        for seed in range(50):
            env.reset(seed=seed)
        before = rss_mb()
        for seed in range(resets):
            env.reset(seed=seed)
        grown = rss_mb() - before
    finally:
        env.close()
    assert grown < BOUND_MB_PER_5000 * resets / 5000, f"{grown:.2f} MB over {resets} resets"
