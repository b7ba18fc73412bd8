"""Every error path of the CLI: one line on stderr, exit code 2, no traceback, nothing half-written."""
import signal
import subprocess
import sys
import time
import tomllib

import numpy as np

from waiter_env.scenario import PAPER_SCENARIO
from support import error_line, small_plan, waiter



def write_scenario(path, edit):
    import copy
    raw = tomllib.loads(PAPER_SCENARIO.read_text())
    raw = copy.deepcopy(raw)
    edit(raw)
    lines = []
    for section, values in raw.items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {value!r}".replace("'", '"'))
    path.write_text("\n".join(lines) + "\n")
    return path


def test_missing_plan_file(tmp_path):
    result = waiter("run", tmp_path / "nope.npz", "--out", tmp_path / "run")
    assert result.returncode == 2
    assert "trajectory file not found" in error_line(result) and "nope.npz" in result.stderr


def test_malformed_scenario(tmp_path):
    bad = write_scenario(tmp_path / "bad.toml", lambda raw: raw["cups"].update(colour="red"))
    result = waiter("plan", "--scenario", bad, "--out", tmp_path / "plan")
    assert result.returncode == 2
    assert "unknown key cups.colour" in error_line(result)
    assert not (tmp_path / "plan").exists()


def test_unreachable_path(tmp_path):
    def far(raw):
        raw["path"]["control_points_m"][2] = [2.6, 0.0, 0.2]
    bad = write_scenario(tmp_path / "far.toml", far)
    result = waiter("plan", "--scenario", bad, "--out", tmp_path / "plan")
    assert result.returncode == 2
    line = error_line(result)
    assert "path leaves the workspace at s =" in line and "out of reach" in line
    assert not (tmp_path / "plan").exists()


def test_non_finite_number_in_a_plan(tmp_path, scenario, model):
    plan = small_plan(scenario, model)
    plan.save(tmp_path / "plan.npz")
    with np.load(tmp_path / "plan.npz") as data:
        arrays = dict(data)
    arrays["tau_ff"][10, 3] = np.inf
    np.savez(tmp_path / "plan.npz", **arrays)
    for argv in (("run", tmp_path / "plan.npz", "--out", tmp_path / "run"),
                 ("hil", "replay", tmp_path / "plan.npz", "--out", tmp_path / "hil")):
        result = waiter(*argv)
        assert result.returncode == 2
        assert "tau_ff holds a non-finite value inf at index (10, 3)" in error_line(result)
    assert not (tmp_path / "run").exists() and not (tmp_path / "hil").exists()


def test_debug_shows_the_traceback(tmp_path):
    result = waiter("--debug", "run", tmp_path / "nope.npz")
    assert result.returncode == 2 and "Traceback" in result.stderr


def test_interrupted_run_leaves_no_half_written_output(tmp_path, scenario, model):
    """SIGINT in the middle of `waiter run`: exit 130, and no output file, whole or partial."""
    plan = small_plan(scenario, model, t_e=20.0).bind(scenario)
    plan.save(tmp_path / "plan.npz")
    out, log = tmp_path / "run", tmp_path / "stderr.txt"
    with open(log, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "waiter_cli", "run", str(tmp_path / "plan.npz"),
                                 "--out", str(out)], stdout=subprocess.DEVNULL, stderr=err)
        deadline = time.time() + 60
        while time.time() < deadline and "executing the plan" not in log.read_text():
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=60)
    stderr = log.read_text()
    assert proc.returncode == 130, stderr
    assert "interrupted" in stderr
    leftovers = [p.name for p in out.rglob("*")] if out.exists() else []
    assert leftovers == [], leftovers
