"""The run, comparison and verification plots and the demo report that embeds them, on small
synthetic data (no plant, no solver)."""
import json
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import numpy as np

from planners.identification.verification import plot_verification
from waiter_demo import collect_figures, report_markdown
from waiter_env.run import cli as run_cli
from waiter_env.atomic import write_json, write_npz
from waiter_env.run.execute import RunTrace
from waiter_env.run.plots import plot_compare_tracking_error, plot_slip, plot_torques, plot_tracking_error
from support import PNG, png_size

TAU_MAX = np.array([600.0, 700.0, 300.0, 40.0, 40.0, 20.0])


def synthetic_trace(error_scale: float = 1e-5, ff: bool = True, n: int = 400) -> RunTrace:
    t = np.arange(n) * 4e-3
    wave = np.sin(np.outer(t, np.arange(1, 7)))
    q_ref = 0.5 * wave
    tau_ff = 0.4 * TAU_MAX * wave if ff else np.zeros((n, 6))
    tau = 0.4 * TAU_MAX * wave + 0.01 * TAU_MAX * np.cos(3 * t)[:, None]
    slip = np.linspace(0, 1e-5, n)[:, None] * np.ones(4)
    return RunTrace(t=t, q=q_ref - error_scale * wave, qd=np.zeros((n, 6)), q_ref=q_ref, tau=tau, tau_ff=tau_ff,
                    cups_E=np.zeros((n, 4, 3)), cup_slip_m=slip, saturated=np.zeros(n, bool), t_e=0.8 * t[-1])


def write_run(out: Path, trace: RunTrace) -> dict:
    """The files ``waiter run`` leaves in a run folder, with the summary it returns."""
    summary = {"t_e_s": trace.t_e, **trace.summary(TAU_MAX)}
    write_npz(out / "run_trace.npz", **trace.arrays())
    write_json(out / "run.json", summary)
    return summary


def test_run_plots_are_pngs_of_the_figure_size(tmp_path):
    trace = synthetic_trace()
    plot_torques(trace, TAU_MAX, tmp_path / "torques.png", "motor torques, test")
    plot_tracking_error(trace, tmp_path / "tracking.png")
    plot_slip(trace, tmp_path / "slip.png")
    assert png_size(tmp_path / "torques.png") == (990, 715)  # 9 x 6.5 in at 110 dpi, not cropped
    assert png_size(tmp_path / "tracking.png") == (990, 495)
    assert png_size(tmp_path / "slip.png") == (990, 385)
    assert not list(tmp_path.glob(".*"))


def test_compare_plot_overlays_the_runs(tmp_path):
    dirs = {"identified": tmp_path, "nominal": tmp_path / "nominal", "none": tmp_path / "none"}
    for kind, scale in zip(dirs, (1e-5, 2e-5, 1e-3)):
        write_run(dirs[kind], synthetic_trace(scale, ff=kind != "none"))
    out = tmp_path / "compare_tracking_error.png"
    plot_compare_tracking_error(dirs, out, "joint tracking errors of test.npz")
    assert png_size(out) == (1210, 715)


def test_run_command_writes_the_compare_plot(tmp_path, monkeypatch):
    kinds = {"identified": 1e-5, "nominal": 2e-5, "none": 1e-3}
    def fake_run(plan, scenario, plant, kind, args, out):
        return {**write_run(out, synthetic_trace(kinds[kind], kind != "none")), "checks": {}, "ok": True}

    monkeypatch.setattr(run_cli, "run_one", fake_run)
    monkeypatch.setattr(run_cli.Trajectory, "load", staticmethod(lambda path: None))
    scenario = Namespace(robot_model=lambda: None, limits=Namespace(qd_max_rad_s=None))
    monkeypatch.setattr(run_cli, "plan_worlds", lambda plan, args: (scenario, scenario))
    monkeypatch.setattr(run_cli, "check_plan", lambda *a: None)
    args = Namespace(plan=tmp_path / "plan.npz", scenario=None, feedforward=None, model="identified.json",
                     compare=True, out=str(tmp_path / "run"), backend="sim")
    assert run_cli.run_command(args) == 0
    assert set(json.loads((tmp_path / "run" / "compare.json").read_text())) == set(kinds)
    assert png_size(tmp_path / "run" / "compare_tracking_error.png") == (1210, 715)


def test_verification_plot_writes_torques_and_residuals(tmp_path, rng):
    t = np.linspace(0, 2, 300)
    measured = TAU_MAX * 0.3 * np.sin(np.outer(t, np.arange(1, 7)))
    traces = {"t_s": t, "measured": measured, "identified": measured + rng.normal(0, 0.5, measured.shape),
              "nominal": 0.9 * measured}
    plot_verification(tmp_path / "identification.png", traces, TAU_MAX, [0.002] * 6, [0.03] * 6)
    assert png_size(tmp_path / "identification.png") == (1320, 1375)
    assert png_size(tmp_path / "identification_residuals.png") == (1320, 880)




def test_report_embeds_every_png_in_report_order(tmp_path):
    names = ["hil/hil_extra.png", "run/none/run_torques.png", "run/compare_tracking_error.png",
             "run/run_tracking_error.png", "run/run_torques.png", "plan/plan_velocities.png",
             "identification/identification_residuals.png", "identification/identification.png",
             "plan/plan_torques.png", "run/nominal/run_slip.png"]
    for name in names + ["run/.run_torques.png.abc.part.png"]:  # the last one an atomic write in flight
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(PNG)
    write_json(tmp_path / "run" / "run.json", {"feedforward": "identified", "max_cup_slip_m": [0.0],
                                               "max_tracking_error_rad": [0.0]})
    figures = collect_figures(tmp_path)
    report = report_markdown(figures, [], quick=True)
    embedded = [line[line.index("](") + 2:-1] for line in report.splitlines() if line.startswith("![")]
    assert embedded[0] == "waiter.gif" and sorted(embedded[1:]) == sorted(names)
    order = ["identification/identification.png", "identification/identification_residuals.png",
             "plan/plan_velocities.png", "plan/plan_torques.png", "run/run_torques.png",
             "run/run_tracking_error.png", "run/nominal/run_slip.png", "run/none/run_torques.png",
             "run/compare_tracking_error.png", "hil/hil_extra.png"]
    assert embedded[1:] == order
    captions = dict((path, caption) for _, path, caption in figures["plots"])
    assert "identified feed-forward" in captions["run/run_torques.png"]
    assert "PD alone" in captions["run/none/run_torques.png"]
    assert all(captions.values())


BACKEND_SCRIPT = """
import sys
from pathlib import Path
import matplotlib
matplotlib.use("svg")
import numpy as np
import planners.identification.verification as verification
import waiter_env.run.plots as run_plots
from waiter_env.run.execute import RunTrace
assert matplotlib.get_backend() == "svg", "import changed the backend"
out, n = Path(sys.argv[1]), 50
t, ones = np.linspace(0, 1, n), np.ones((n, 6))
trace = RunTrace(t, ones, ones, ones, ones, ones, np.zeros((n, 4, 3)), np.zeros((n, 4)), np.zeros(n, bool), 0.5)
run_plots.plot_torques(trace, np.ones(6), out / "torques.png")
run_plots.plot_tracking_error(trace, out / "tracking.png")
verification.plot_verification(out / "v.png", dict(t_s=t, measured=ones, identified=ones, nominal=ones),
                               np.ones(6), [0] * 6, [0] * 6)
assert matplotlib.get_backend() == "svg", "plotting changed the backend"
"""


def test_plot_modules_leave_the_backend_alone(tmp_path):
    result = subprocess.run([sys.executable, "-c", BACKEND_SCRIPT, str(tmp_path)], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert len(list(tmp_path.glob("*.png"))) == 4
