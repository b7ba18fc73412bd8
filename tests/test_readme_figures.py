"""benchmarks/readme_figures.py: the quick subset (bus loads, the k table's plans) against the README
and docs as they are, and its reading of quoted figures and bad input."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = next(p for p in Path(__file__).resolve().parents if (p / "pyproject.toml").is_file())  # wherever tests/ nests it
SCRIPT = ROOT / "benchmarks" / "readme_figures.py"


@pytest.fixture(scope="module")
def figures():
    spec = importlib.util.spec_from_file_location("readme_figures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        del sys.modules[spec.name]


def run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), "--no-progress", *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=300)


def test_quick_subset_finds_no_stale_figure():
    proc = run("--quick")
    stale = [line for line in proc.stdout.splitlines() if line.endswith("STALE")]
    assert not stale, "stale figures:\n" + "\n".join(stale)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert " bus load at 0.4 ms" in proc.stdout and "k table joint 1 torque at k = 1e-7" in proc.stdout


def test_every_anchor_finds_its_figure_once(figures):
    texts = {q.file: (ROOT / q.file).read_text() for q in figures.QUOTES}
    located = [figures.locate(q, texts[q.file]) for q in figures.QUOTES]
    assert {loc.quote.source for loc in located} == set(figures.SOURCES)


def test_precision_is_the_quoted_digits(figures):
    assert figures.half_unit("471") == 0.5
    assert figures.half_unit("0.95") == pytest.approx(0.005)
    assert figures.half_unit("3.3e-3") == pytest.approx(0.5e-4)
    quote = figures.Quote("x", "README.md", "busload_4", lambda d: d, anchor="{v}")
    assert figures.compare(figures.Located(quote, 1, "471"), 487.5) == "STALE"
    assert figures.compare(figures.Located(quote, 1, "98"), 97.5) == "ok"
    assert figures.compare(figures.Located(quote, 1, "0.95"), 0.9473) == "ok"
    assert figures.compare(figures.Located(quote, 1, "3.3e-3"), 9.15e-5) == "STALE"
    timing = figures.Quote("t", "README.md", "demo", lambda d: d, anchor="{v}", timing=True)
    assert figures.compare(figures.Located(timing, 1, "48"), 18.0) == "timing"
    with pytest.raises(ValueError):
        figures.Quote("neither", "README.md", "demo", lambda d: d)


def test_bad_input_is_one_line(tmp_path):
    proc = run("--quick", "--root", str(tmp_path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "README.md" in proc.stderr
    (tmp_path / "docs").mkdir()
    for name in ("README.md", "docs/design.md", "docs/env.md"):
        (tmp_path / name).write_text((ROOT / name).read_text().replace("refuses it at", "refuses it with"))
    proc = run("--quick", "--root", str(tmp_path))
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "matches 0 times" in proc.stderr
    proc = run("--bench", "nothing=/nowhere")
    assert proc.returncode == 2 and len(proc.stderr.strip().splitlines()) == 1
