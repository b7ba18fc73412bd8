"""What a user of the package meets: its version, a clean stdout, plots that leave matplotlib's
backend alone, one line naming a missing extra, the demo's --out, and no import cycles."""
import ast
import json
import os
import subprocess
import sys
from importlib import metadata
from pathlib import Path

import pytest

import waiter_cli
from waiter_env.console import c_stdout_silenced, json_line

ROOT = Path(__file__).resolve().parents[1]


def _python(code_or_args, timeout=60) -> subprocess.CompletedProcess:
    args = ["-c", code_or_args] if isinstance(code_or_args, str) else list(code_or_args)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=timeout)


def test_version_is_the_installed_one(capsys):
    with pytest.raises(SystemExit) as stop:
        waiter_cli.main(["--version"])
    assert stop.value.code == 0
    assert capsys.readouterr().out.strip() == f"waiter {metadata.version('waiter')}"
    assert waiter_cli.__version__ == metadata.version("waiter")


def test_hold_stdout_is_one_json_document():
    """PyBullet's argv[0]= (C's stdout, at connect) must not reach the command's stdout."""
    done = _python(["-m", "waiter_cli", "hold", "--seconds", "0.01"])
    assert done.returncode in (0, 1), done.stderr
    assert "argv[0]" not in done.stdout
    result = json.loads(done.stdout)
    assert result["seconds"] == 0.01 and len(result["max_cup_slip_m"]) == 4
    assert all(v == float(f"{v:.4g}") for v in result["max_cup_slip_m"])  # 4 significant digits


def test_c_stdout_silenced_keeps_what_comes_before_and_after(capfd):
    import ctypes

    libc = ctypes.CDLL(None)
    print("before", flush=True)
    with c_stdout_silenced():
        libc.printf(b"from C\n")  # buffered in C: flushed while fd 1 is still /dev/null
    print("after", flush=True)
    out = capfd.readouterr().out
    assert out.split() == ["before", "after"]


def test_json_line_rounds_floats_to_four_digits():
    import numpy as np

    line = json_line({"a": 1.0 / 3.0, "b": [np.float64(2.0 / 3.0), 12345.678], "n": 3, "ok": True,
                      "none": None, "arr": np.array([1e-7 / 3])})
    assert json.loads(line) == {"a": 0.3333, "b": [0.6667, 12350.0], "n": 3, "ok": True, "none": None,
                                "arr": [3.333e-08]}


def test_plotting_modules_leave_the_backend_alone(tmp_path):
    code = f"""
import matplotlib
matplotlib.use("svg")
import numpy as np
import planners.ocp.plots, waiter_env.run.plots, planners.bench.report, planners.rl.training
from planners.identification import verification
assert matplotlib.get_backend() == "svg", "an import changed the backend"
rows = [{{"method": m, "family": "paper", "success_rate": 1.0, "t_e_mean_s": 1.6, "max_slip_mm": 0.03,
          "energy_mean_nm2s": 1e5}} for m in ("planner", "naive")]
out = __import__("pathlib").Path(r"{tmp_path}")
planners.bench.report.plot_bench(rows, out / "bench.png")
planners.rl.training.plot_curve(np.arange(30.0), np.sin(np.arange(30.0)), out / "c.png", "t")
assert matplotlib.get_backend() == "svg", "plotting changed the backend"
"""
    done = _python(code)
    assert done.returncode == 0, done.stderr
    assert (tmp_path / "bench.png").stat().st_size > 0 and (tmp_path / "c.png").stat().st_size > 0
    for module in ("planners/ocp/plots.py", "waiter_env/run/plots.py", "planners/bench/report.py",
                   "planners/rl/training.py"):
        assert "matplotlib.use(" not in (ROOT / module).read_text(), module


@pytest.mark.parametrize("argv, hint", [(["train", "--steps", "10"], None),
                                        (["bench", "--episodes", "1"],
                                         "--methods planner,planner-robust,oracle,mpc,toppra,"
                                         "rl-reference,rl-residual-reference,naive")])
def test_rl_commands_without_torch_name_the_extra(argv, hint):
    code = ("import sys; sys.modules['torch'] = None\n"
            f"import waiter_cli; sys.exit(waiter_cli.main({argv!r}))")
    done = _python(code)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    (line,) = [ln for ln in done.stderr.splitlines() if ln.startswith("waiter ")]
    assert line.startswith(f"waiter {argv[0]}: error: ") and '[rl]' in line and 'pip install "waiter[rl]"' in line
    assert hint is None or hint in line


def test_demo_takes_out_and_the_deprecated_logs(monkeypatch, capsys):
    import waiter_demo

    assert waiter_cli.build_parser().parse_args(["demo", "--out", "x"]).out == "x"
    assert waiter_cli.build_parser().parse_args(["demo"]).out == "logs"
    seen = []

    def fake_run_demo(out, quick, scenario, truth_seed, cli):
        seen.append((out, quick, cli))
        return Path(out), 0

    monkeypatch.setattr(waiter_demo, "run_demo", fake_run_demo)
    assert waiter_cli.main(["demo", "--quick", "--out", "a"]) == 0
    assert waiter_cli.main(["demo", "--logs", "b"]) == 0
    assert [(out, quick) for out, quick, _ in seen] == [("a", True), ("b", False)]
    for _, _, cli in seen:  # the stages run through main, a stage's Ctrl-C ending the demo
        assert cli.func is waiter_cli.main and cli.keywords == {"report_interrupt": False}
    assert "--logs is deprecated, use --out" in capsys.readouterr().err


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, at its top or inside a function (relative ones resolved)."""
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            base = package.split(".")[:len(package.split(".")) - node.level + 1] if node.level else []
            module = ".".join(base + [node.module] if node.module else base)
            names |= {module} | {f"{module}.{a.name}" for a in node.names}
    return names


def _module_name(path: Path) -> str:
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def test_no_import_cycle():
    """No module of the project imports, directly or through others, a module that imports it."""
    files = [p for pkg in ("waiter_env", "planners", "hil") for p in (ROOT / pkg).rglob("*.py")]
    files += [ROOT / "waiter_cli.py", ROOT / "waiter_demo.py"]
    modules = {_module_name(p): p for p in files}
    graph = {m: {n for n in _imports(p) if n in modules and n != m} for m, p in modules.items()}
    done, path = set(), []

    def visit(m):
        if m in path:
            raise AssertionError("import cycle: " + " -> ".join(path[path.index(m):] + [m]))
        if m in done:
            return
        path.append(m)
        for n in sorted(graph[m]):
            visit(n)
        path.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)
