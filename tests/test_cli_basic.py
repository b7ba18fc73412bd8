"""The CLI's basic contract: one-line errors with exit code 2, and the hold demo's drift check."""
import json
import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "waiter_cli", *args], capture_output=True, text=True)


def test_missing_scenario_file_is_one_line_exit_2(tmp_path):
    result = run("scenario", str(tmp_path / "missing.toml"))
    assert result.returncode == 2
    assert result.stderr.strip().count("\n") == 0
    assert "scenario file not found" in result.stderr and "Traceback" not in result.stderr


def test_hold_reports_sub_tenth_millimetre_drift(tmp_path):
    result = run("hold", "--seconds", "0.5", "--out", str(tmp_path))
    assert result.returncode == 0, result.stderr
    slip = json.loads((tmp_path / "hold.json").read_text())["max_cup_slip_m"]
    assert len(slip) == 4 and max(slip) < 1e-4
