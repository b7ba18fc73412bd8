"""The report's figures: the HIL replay's plots, the demo GIF (a camera that follows the tray,
coloured cups, real time) and the lighter-jerk plan's plots in the report. Short plans only."""
import numpy as np
import pytest
from PIL import Image

import waiter_demo
from hil import cia402
from hil.faults import parse_fault_specs
from hil.plots import drive_states
from hil.replay import ReplayError, replay_plan
from hil.runner import HilConfig
from waiter_env.plant.simulation import Plant
from waiter_env.run.gif import GifConfig, annotate, follow_camera, make_plan_gif
from support import PNG, gentle_plan, png_size

GIF_LIMIT_BYTES = 2_000_000


@pytest.fixture(scope="module")
def gentle(scenario, model):
    """Rest to rest over s = 0..0.005 in 0.5 s, the tray level: the cups stay put."""
    return gentle_plan(scenario, model, t_e=0.5, ds=0.005, n=8).bind(scenario)


def _drawn_figures(monkeypatch, module) -> list:
    """Collect the figures ``module`` saves (its ``_save(fig, path)``), still writing them."""
    figures, save = [], module._save
    monkeypatch.setattr(module, "_save", lambda fig, path: (figures.append(fig), save(fig, path))[1])
    return figures


def _check_labels_and_legends(fig) -> None:
    """Every axes has a y label, the bottom ones an x label, and no legend covers an axes."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    assert all(ax.get_ylabel() for ax in fig.axes), [ax.get_title() for ax in fig.axes if not ax.get_ylabel()]
    assert any(ax.get_xlabel() for ax in fig.axes)
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]
    for legend in legends:
        box = legend.get_window_extent(renderer)
        for ax in fig.axes:
            assert not box.overlaps(ax.get_window_extent(renderer)), "a legend covers the curves"


def test_replay_draws_tracking_against_the_run_and_drive_states(scenario, gentle, tmp_path, monkeypatch):
    from waiter_cli import main
    import hil.plots

    gentle.save(tmp_path / "plan.npz")
    assert main(["run", str(tmp_path / "plan.npz"), "--out", str(tmp_path / "run")]) == 0
    figures = _drawn_figures(monkeypatch, hil.plots)
    assert main(["hil", "replay", str(tmp_path / "plan.npz"), "--compare-run", str(tmp_path / "run"),
                 "--out", str(tmp_path / "hil")]) == 0
    assert png_size(tmp_path / "hil" / "hil_tracking.png") == (1210, 682)  # 11 x 6.2 in at 110 dpi
    assert png_size(tmp_path / "hil" / "hil_drive_states.png") == (990, 387)
    tracking, states = figures
    assert len(tracking.axes) == 6 and all(len(ax.lines) >= 2 for ax in tracking.axes)  # CAN and the direct run
    for fig in figures:
        _check_labels_and_legends(fig)
    trace = np.load(tmp_path / "hil" / "hil_trace.npz")
    assert {s for row in drive_states(trace["statusword"]) for s in row} == {cia402.OPERATION_ENABLED}


def test_replay_figures_show_a_drive_fault(scenario, gentle, tmp_path):
    config = HilConfig(faults=parse_fault_specs(["drive:3@0.2"], 0))
    result = replay_plan(scenario, gentle, tmp_path, config, progress=False)
    assert (tmp_path / "hil_tracking.png").is_file() and (tmp_path / "hil_drive_states.png").is_file()
    states = drive_states(result.trace["statusword"])
    assert states[2][0] == cia402.OPERATION_ENABLED and states[2][-1] == cia402.FAULT
    assert cia402.FAULT not in states[0]


def test_replay_refuses_a_compare_folder_without_a_run(scenario, gentle, tmp_path):
    with pytest.raises(ReplayError, match="run_trace.npz"):
        replay_plan(scenario, gentle, tmp_path / "hil", progress=False, compare_run=tmp_path)
    assert not (tmp_path / "hil").exists()


def test_statusword_decodes_to_every_state():
    for state in cia402.STATE_BITS:
        machine = cia402.StateMachine(state=state)
        assert cia402.decode_statusword(machine.statusword | cia402.TARGET_REACHED) == state
    assert cia402.decode_statusword(0x0067) is None  # bit 6 with bits 0-2: no state


def test_follow_camera_shows_each_cup_in_its_colour(scenario):
    width, height = 240, 180
    with Plant(scenario) as plant:
        camera = follow_camera(plant, GifConfig(size=(width, height)))
        rgb = plant.render(width, height, camera).astype(int)
        R, origin = plant.tray_pose()
        tops = origin + (plant.cup_positions_E() + [0.0, 0.0, scenario.cups.height_m / 2]) @ R.T
    (centre,), _ = camera.project(camera.target_m, width, height)
    assert np.allclose(centre, [width / 2, height / 2], atol=0.5)  # aimed at the cups
    px, depth = camera.project(tops, width, height)
    assert np.all(np.isfinite(depth))
    r, g, b = rgb[px[:, 1].astype(int), px[:, 0].astype(int)].T
    assert r[0] > g[0] + 60 and r[0] > b[0] + 60  # red
    assert g[1] > r[1] + 40 and g[1] > b[1] + 40  # green
    assert min(r[2], g[2], b[2]) > 170  # white
    assert r[3] > g[3] + 50 and b[3] > g[3] + 50  # magenta


def test_gif_plays_in_real_time_under_2_mb(scenario, model, tmp_path):
    plan = gentle_plan(scenario, model, t_e=0.3, ds=0.005, n=8).bind(scenario)
    durations = make_plan_gif(plan, tmp_path / "tiny.gif", GifConfig(size=(160, 120), every_steps=3))
    assert (tmp_path / "tiny.gif").stat().st_size < GIF_LIMIT_BYTES
    with Image.open(tmp_path / "tiny.gif") as gif:
        stored = []
        for k in range(gif.n_frames):
            gif.seek(k)
            stored.append(gif.info["duration"])
    assert stored == durations and len(stored) > 10
    simulated_ms = 10 * (int(np.ceil(0.3 / 0.01)) + 20)  # the env's steps: t_e plus 20 control steps
    assert sum(stored[:-1]) == simulated_ms  # each frame lasts the simulated time to the next
    assert stored[-1] == 1000  # the last frame is held


def test_gif_frames_carry_a_speed_other_than_real_time(scenario):
    rgb, depth = np.full((120, 160, 3), 128, np.uint8), np.ones((120, 160))
    with Plant(scenario, q0=None) as plant:
        camera = follow_camera(plant, GifConfig(size=(160, 120)))
    path_m = scenario.wrist_path().position(np.linspace(0, 1, 50))
    args = (rgb, depth, camera, path_m, np.linspace(0, 1, 50), 0.5, path_m[25], 0.84, 30.0)
    real, slow = annotate(*args, speed=1.0), annotate(*args, speed=0.5)
    assert (real != rgb).any() and (real[:40] != slow[:40]).any()  # the clock and the speed are drawn
    assert (real[40:] == slow[40:]).all()


def test_demo_plots_the_light_plan_and_compares_hil_with_the_run(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(waiter_demo, "make_gif", lambda *args: None)
    waiter_demo.run_demo(tmp_path, quick=True, cli=lambda argv: calls.append(argv) or 0)
    light = next(argv for argv in calls if "plan_light_k" in argv)
    assert "--no-plots" not in light
    hil = next(argv for argv in calls if argv[0] == "hil")
    assert hil[hil.index("--compare-run") + 1] == "run"


def test_report_embeds_the_light_plan_and_hil_plots(tmp_path):
    names = ["plan/plan_torques.png", "plan_light_k/plan_torques.png", "plan_light_k/plan_velocities.png",
             "plan_light_k/plan_tilt.png", "hil/hil_tracking.png", "hil/hil_drive_states.png"]
    for name in names:
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(PNG)
    figures = waiter_demo.collect_figures(tmp_path)
    report = waiter_demo.report_markdown(figures, [], quick=False)
    embedded = [line[line.index("](") + 2:-1] for line in report.splitlines() if line.startswith("![")]
    assert embedded[1:] == ["plan/plan_torques.png", "plan_light_k/plan_velocities.png",
                            "plan_light_k/plan_torques.png", "plan_light_k/plan_tilt.png", "hil/hil_tracking.png",
                            "hil/hil_drive_states.png"]
    assert "### Plan with a lighter jerk weight, k = 1e-07" in report
    captions = {path: caption for _, path, caption in figures["plots"]}
    assert captions["plan_light_k/plan_torques.png"].startswith("lighter jerk weight k = 1e-07, Fig. 5")
    assert "direct" in captions["hil/hil_tracking.png"] and "statusword" in captions["hil/hil_drive_states.png"]


def test_plan_plots_label_their_axes_and_keep_legends_off_the_curves(scenario, model, gentle, tmp_path, monkeypatch):
    import planners.ocp.plots as ocp_plots

    figures = _drawn_figures(monkeypatch, ocp_plots)
    ocp_plots.plot_plan(gentle, scenario, model, tmp_path)
    assert sorted(p.name for p in tmp_path.glob("*.png")) == sorted(
        f"plan_{n}.png" for n in ("velocities", "torques", "cups", "path_wrist", "tilt"))
    tilt = figures[-1]
    assert len(tilt.axes) == 2 and "m/s" in tilt.axes[1].get_ylabel()  # the right axis is labelled
    for fig in figures:
        _check_labels_and_legends(fig)
