"""RL Baselines3 Zoo as it is, on the project's ids and shipped YAMLs (issue 31): ``rl_zoo3.train``
finds the ids through ``--gym-packages waiter_env planners``, reads each YAML unedited and trains;
``rl_zoo3.enjoy`` replays what it trained, and ``record_video`` (through ``planners.rl.zoo``) films it;
``waiter train --hyperparams`` reads the same files."""
import subprocess
import sys

import pytest

from planners.rl import (SHIPPED_HYPERPARAMS, SHIPPED_PATH_HYPERPARAMS, SHIPPED_SCRATCH_HYPERPARAMS,
                         config_from_hyperparams)

PACKAGES = ("--gym-packages", "waiter_env", "planners")


def zoo(module, *args, cwd):
    result = subprocess.run([sys.executable, "-m", module, *map(str, args)], cwd=cwd, capture_output=True,
                            text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-2000:] + result.stderr[-2000:]
    return result.stdout


@pytest.mark.parametrize("env_id, yml, method", [("WaiterResidual-v0", SHIPPED_HYPERPARAMS, "residual"),
                                                 ("WaiterPath-v0", SHIPPED_PATH_HYPERPARAMS, "path"),
                                                 ("waiter_env/Waiter-v0", SHIPPED_SCRATCH_HYPERPARAMS, "scratch")])
def test_rl_zoo3_trains_each_shipped_yaml_and_enjoy_replays_it(tmp_path, env_id, yml, method):
    assert config_from_hyperparams(yml).method == method  # the same file for waiter train
    zoo("rl_zoo3.train", "--algo", "ppo", "--env", env_id, *PACKAGES, "-conf", yml, "-n", 1024,
        "-params", "n_steps:512", "--seed", 0, "-f", "logs", "--eval-freq", -1, "--device", "cpu", cwd=tmp_path)
    folder = env_id.replace("/", "-")
    assert (tmp_path / "logs" / "ppo" / f"{folder}_1" / f"{folder}.zip").is_file()
    out = zoo("rl_zoo3.enjoy", "--algo", "ppo", "--env", env_id, *PACKAGES, "-f", "logs", "--exp-id", 1,
              "-n", 60, "--no-render", "--device", "cpu", cwd=tmp_path)
    assert "Loading logs/ppo" in out
    if method == "residual":
        zoo("planners.rl.zoo", "record_video", "--algo", "ppo", "--env", env_id, "-f", "logs", "--exp-id", 1,
            "-n", 20, "-o", "videos", cwd=tmp_path)
        (video,) = (tmp_path / "videos").glob("*.mp4")
        assert video.stat().st_size > 1000
