"""What several test modules share, so that no test module imports another: running the CLI and
reading its one-line errors, small plans, the hold controller, PNG checks and scenario edits.
The plans that take seconds are session fixtures in conftest.py."""
import copy
import re
import struct
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

import waiter_cli
from waiter_env.scenario import PAPER_SCENARIO
from waiter_env.trajectory import rest_to_rest_along_path

ROOT = Path(__file__).resolve().parents[1]  # the repository
PAPER_RAW = tomllib.loads(PAPER_SCENARIO.read_text())
PROGRESS_BAR = re.compile(r"\[\d\d:\d\d")  # tqdm's "[00:01, 17.6it/s]"
PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 16


def own_lines(stderr: str) -> list[str]:
    """What the command itself wrote to stderr: no PyBullet banner, no progress bars, no blanks."""
    return [ln for ln in re.split(r"[\r\n]", stderr) if ln.strip() and not ln.startswith("pybullet build time")
            and not PROGRESS_BAR.search(ln)]


def cli(capfd, *argv) -> tuple[int, list[str]]:
    """``waiter ARGV`` in this process: its exit code and its own stderr lines (fd 2, C code's too)."""
    capfd.readouterr()
    try:
        code = waiter_cli.main([str(a) for a in argv])
    except SystemExit as exc:  # argparse
        code = exc.code
    return code, own_lines(capfd.readouterr().err)


def assert_one_line(code: int, lines: list[str], *fragments, exit_code: int = 2) -> None:
    assert code == exit_code and len(lines) == 1, (code, lines)
    assert "Traceback" not in lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def waiter(*args, **kw):
    return subprocess.run([sys.executable, "-m", "waiter_cli", *map(str, args)], capture_output=True,
                          text=True, **kw)


def error_line(result) -> str:
    """The CLI's own stderr, less PyBullet's build banner and progress bars."""
    lines = [ln for ln in result.stderr.splitlines()
             if ln.strip() and not ln.startswith("pybullet build time") and "it/s]" not in ln]
    assert len(lines) == 1, result.stderr
    assert "Traceback" not in result.stderr
    return lines[0]


def gentle_plan(scenario, model, t_e=0.8, ds=0.02, n=16):
    """Rest to rest along s from 0 to ds in t_e (bang-bang jerk), the tray level: cups stay put."""
    return rest_to_rest_along_path(model, scenario.wrist_path(), t_e, ds, n, scenario.plant.dt_s, {"t_e": t_e})


def small_plan(scenario, model, n=20, t_e=3.0):
    """Rest-to-rest motion along s from 0 to 0.3 with a smooth (bang-bang jerk) profile."""
    return gentle_plan(scenario, model, t_e=t_e, ds=0.3, n=n)


def hold_torque(model, plant, q_ref, qd_ref=np.zeros(6), omega_rad_s=100.0):
    """Inverse-dynamics feed-forward (gravity and friction) plus a critically damped joint PD.

    The PD gains scale with each joint's inertia (explicit damping must satisfy
    kd dt / M_ii < 2, and the wrist's M_ii is 1e-2 kg m^2). The friction feed-forward matters:
    without it a slowly moving joint sticks until the PD error beats its Coulomb torque, and the
    stick-slip that follows jolts the cups."""
    import pinocchio as pin
    q, qd = plant.q, plant.qd
    m_ii = np.diag(pin.crba(model.model, model.data, q))
    kp, kd = m_ii * omega_rad_s**2, 2.0 * m_ii * omega_rad_s
    return model.inverse_dynamics(q_ref, qd_ref, np.zeros(6)) + kp * (q_ref - q) + kd * (qd_ref - qd)


def tilted_pose(model, q_start, axis_E, angle_rad):
    """The start pose with the tray turned by angle about axis_E (in E), the wrist centre fixed."""
    R_level, _ = model.tray_pose(q_start)
    R = R_level @ Rotation.from_rotvec(np.asarray(axis_E) / np.linalg.norm(axis_E) * angle_rad).as_matrix()
    return np.concatenate([q_start[:3], model.wrist_angles(q_start[:3], R, near=q_start[3:])])


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels from the PNG header; fails on anything but a PNG."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def edited(tmp_path, section: str, **values) -> str:
    raw = copy.deepcopy(PAPER_RAW)
    raw.setdefault(section, {}).update(values)
    path = tmp_path / "edited.toml"
    path.write_text(tomli_w.dumps(raw))
    return str(path)
