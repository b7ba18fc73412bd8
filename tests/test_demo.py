"""`waiter demo --quick` end to end, and an interrupted demo that leaves no run folder behind."""
import json

import imageio.v3 as iio
import pytest

import waiter_demo
from waiter_cli import main


def _strings(doc):
    if isinstance(doc, dict):
        doc = list(doc.values())
    if isinstance(doc, list):
        for value in doc:
            yield from _strings(value)
    elif isinstance(doc, str):
        yield doc


def test_quick_demo_end_to_end(tmp_path, capsys):
    assert main(["demo", "--quick", "--out", str(tmp_path)]) in (0, 1)
    (run,) = list(tmp_path.iterdir())
    assert not run.name.endswith(".partial")
    assert ".partial" not in capsys.readouterr().out  # the stages' "wrote ..." lines name final paths
    for doc in run.rglob("*.json"):  # provenance: relative to the run folder, or absolute; never .partial
        paths = [v for v in _strings(json.loads(doc.read_text()))
                 if "/" in v and " " not in v and v.endswith((".npz", ".json", ".urdf", ".log", ".toml"))]
        missing = [p for p in paths if not (run / p).exists()]
        assert not missing, f"{doc.relative_to(run)} names paths that do not exist: {missing}"
    for stage_file in ("identification/identified.json", "plan/plan.npz", "plan/plan.json",
                       "run/run.json", "run/compare.json", "hil/hil.json", "hil/hil.log"):
        assert (run / stage_file).is_file(), stage_file
    plan = json.loads((run / "plan" / "plan.json").read_text())
    assert plan["solver"]["success"] and plan["t_e"] < plan["level_tray"]["toppra_t_e"]
    report = (run / "report.md").read_text()
    assert "| t_e (s), k = 1e-5 as in the paper | 1.35 |" in report and f"{plan['t_e']:.3f}" in report
    light = json.loads((run / "plan_light_k" / "plan.json").read_text())
    assert light["solver"]["success"] and light["t_e"] < plan["t_e"]  # a lighter jerk weight is faster
    assert "cup slip through HIL (mm)" in report
    frames = iio.imread(run / "waiter.gif", index=None)
    assert frames.ndim == 4 and len(frames) > 10 and frames.std() > 0


def test_interrupted_demo_leaves_nothing(tmp_path):
    calls = []

    def interrupted(argv):
        calls.append(argv[0])
        if argv[0] == "plan":
            raise KeyboardInterrupt
        return 0

    with pytest.raises(KeyboardInterrupt):
        waiter_demo.run_demo(tmp_path / "logs", quick=True, cli=interrupted)
    assert calls == ["identify", "plan"]
    assert not (tmp_path / "logs").exists() or list((tmp_path / "logs").iterdir()) == []


def test_ctrl_c_in_a_stage_ends_the_demo_in_one_line(tmp_path, monkeypatch, capsys):
    """Through ``waiter``'s own main, a stage's Ctrl-C was the stage's "interrupted" line and
    exit 130, and the demo went on with the next stage. It ends the demo now: one line, no folder."""
    import planners.identification.cli as identify_cli
    import planners.ocp.cli as plan_cli

    planned = []

    def identify_interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(identify_cli, "cmd_identify", identify_interrupted)
    monkeypatch.setattr(plan_cli, "cmd_plan", lambda args: planned.append(args) or 0)
    assert main(["demo", "--quick", "--out", str(tmp_path / "logs")]) == 130
    assert planned == [] and list((tmp_path / "logs").iterdir()) == []
    assert [ln for ln in capsys.readouterr().err.splitlines() if "interrupted" in ln] == [
        "waiter demo: interrupted; no partial output was left behind"]


def test_two_runs_never_share_a_folder(tmp_path):
    first = waiter_demo._new_run_dir(tmp_path)
    first.mkdir()
    assert waiter_demo._new_run_dir(tmp_path) != first
