"""`waiter bench --ray` and `waiter train --seeds` on a local 2-CPU Ray (planners.cluster): the same
table as the serial run, a killed worker retried, one-line errors, no Ray left behind."""
import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="needs the [cluster] extra")

from planners.bench import BenchConfig, run_bench  # noqa: E402
from planners.cluster.session import ClusterConfig, ClusterError, as_completed, ray_session  # noqa: E402
from planners.cluster.training import grid_configs, parse_seeds, summarize, summary_markdown  # noqa: E402
from support import error_line, waiter

METHODS4 = ("planner", "toppra", "rl", "naive")  # 4 episodes: every method on one randomized draw
BENCH_ARGS = ("--episodes", "1", "--families", "randomized", "--seed", "3")


def ray_processes() -> set[int]:
    """Pids of Ray's own daemons (raylet, gcs_server) and workers on this machine."""
    out = set()
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            except OSError:
                continue
            if "raylet" in cmd or "gcs_server" in cmd or cmd.startswith("ray::"):
                out.add(int(d.name))
    return out


def descendants(pid: int) -> list[int]:
    children: dict = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def rows(path: Path) -> dict:
    with open(path) as fh:
        return {r["method"]: r for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    out = tmp_path_factory.mktemp("serial")
    run_bench(BenchConfig(episodes=1, families=("randomized",), seed=3, methods=METHODS4, progress=False), out)
    return out


@pytest.fixture(scope="module")
def before():
    return ray_processes()


def test_bench_on_a_local_ray_gives_the_serial_rows(serial, before, tmp_path):
    out = tmp_path / "ray"
    res = waiter("bench", "--ray", "--ray-cpus", "2", *BENCH_ARGS, "--methods", ",".join(METHODS4), "--out", out)
    assert res.returncode == 0, res.stderr
    # identical row for row: bench.csv holds no wall time
    assert (out / "bench.csv").read_text() == (serial / "bench.csv").read_text()
    assert (out / "bench_families.csv").read_text() == (serial / "bench_families.csv").read_text()
    meta = json.loads((out / "bench.json").read_text())
    assert meta["retries"] == 0 and meta["executor"]["executor"] == "ray" and meta["executor"]["cluster_cpus"] == 2
    assert sum(w["episodes"] for w in meta["executor"]["workers"].values()) == 4
    assert 0 < meta["executor"]["worker_peak_rss_mb"] < 4000
    ser = json.loads((serial / "bench.json").read_text())
    strip = lambda e: {k: v for k, v in e.items() if k != "wall_s"}
    assert [strip(e) for e in meta["episodes"]] == [strip(e) for e in ser["episodes"]]
    assert "bench (ray)" in res.stderr and "4/4" in res.stderr  # the tqdm bar counted every episode
    records = lambda folder: sorted(p.name for p in (folder / "variants").iterdir())  # noqa: E731
    assert records(out) == records(serial) != []  # written on a core the episodes left free
    assert ray_processes() <= before  # the local Ray is gone with the command


def test_a_worker_killed_mid_episode_is_retried_and_the_table_is_whole(serial, before, tmp_path):
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "waiter_cli", "bench", "--ray", "--ray-cpus", "2", *BENCH_ARGS,
                             "--methods", "planner,naive", "--out", str(out)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    victim, deadline = None, time.monotonic() + 120
    while victim is None and time.monotonic() < deadline and proc.poll() is None:
        running = [p for p in descendants(proc.pid) if cmdline(p).startswith("ray::bench_episode_task")]
        if running:
            victim = running[0]
        time.sleep(0.2)
    assert victim is not None, "no worker ever ran an episode"
    time.sleep(1.0)  # mid-episode: planning takes seconds
    os.kill(victim, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=600)
    assert proc.returncode == 0, stderr
    assert "was run again after its Ray worker died" in stderr
    meta = json.loads((out / "bench.json").read_text())
    assert meta["retries"] == 1 and len(meta["executor"]["retried"]) == 1
    got, want = rows(out / "bench.csv"), rows(serial / "bench.csv")
    assert list(got) == ["planner", "naive"]
    assert got["planner"] == want["planner"] and got["naive"] == want["naive"]
    assert ray_processes() <= before


def test_a_task_whose_worker_dies_runs_again_and_a_second_death_is_one_line(before, tmp_path):
    """The driver's own retry (bench episodes and training seeds alike): it knows which task ran twice."""
    def dies_first(marker: str) -> str:  # nested: Ray pickles it by value, the workers need no test module
        if not os.path.exists(marker):
            Path(marker).touch()
            os.kill(os.getpid(), signal.SIGKILL)  # as the OOM killer would
        return marker

    markers = [str(tmp_path / "first"), str(tmp_path / "second")]
    Path(markers[1]).touch()  # only the first task's worker dies, once
    with ray_session(ClusterConfig(num_cpus=2)) as ray:
        task = ray.remote(num_cpus=1, max_retries=0)(dies_first)
        runs = sorted(as_completed(ray, lambda i: task.remote(markers[i]), 2, str, ClusterConfig()))
        assert runs == [(0, markers[0], 1), (1, markers[1], 0)]  # (index, result, attempt)
        Path(markers[0]).unlink()
        with pytest.raises(ClusterError, match=r"^task 0: its worker died 1 time\(s\) \(WorkerCrashedError"):
            list(as_completed(ray, lambda i: task.remote(markers[0]), 1, lambda i: f"task {i}",
                               ClusterConfig(max_retries=0)))
    assert ray_processes() <= before


def test_a_local_session_leaves_none_of_its_processes(before):
    """Its autoscaler monitor is stopped before ray.shutdown (planners.cluster.session._stop_autoscaler_monitor):
    the monitor, the other Python daemons, the raylet, the GCS and the workers all end with it."""
    earlier = set(descendants(os.getpid()))  # e.g. multiprocessing's forkserver of other tests
    with ray_session(ClusterConfig(num_cpus=2)) as ray:
        ray.get(ray.remote(num_cpus=1)(lambda: os.getpid()).remote())
        started = set(descendants(os.getpid())) - earlier
        assert any("monitor.py" in cmdline(p) for p in started)
    assert not [cmdline(p) for p in started if Path(f"/proc/{p}").exists() and cmdline(p)]
    assert ray_processes() <= before


def test_the_drivers_background_jobs_run_at_a_lower_priority():
    """The compile while Ray starts and the records on a spare core (run_bench_episodes): their threads
    and the compiler they start at nice >= 10, the driver's own thread untouched."""
    from concurrent.futures import ThreadPoolExecutor

    from planners.cluster.episodes import BACKGROUND_NICE, _lower_priority

    own = os.getpriority(os.PRIO_PROCESS, 0)
    child_nice = "cut -d' ' -f19 /proc/self/stat"
    with ThreadPoolExecutor(1, initializer=_lower_priority) as background:
        assert background.submit(os.getpriority, os.PRIO_PROCESS, 0).result() >= BACKGROUND_NICE
        spawned = background.submit(subprocess.run, ["sh", "-c", child_nice], capture_output=True, text=True)
        assert int(spawned.result().stdout) >= BACKGROUND_NICE
    assert os.getpriority(os.PRIO_PROCESS, 0) == own


def test_a_ray_that_cannot_start_is_one_line_exit_2(tmp_path):
    t0 = time.perf_counter()
    res = waiter("bench", "--ray", "127.0.0.1:1", "--episodes", "1", "--methods", "naive", "--out", tmp_path / "b")
    assert res.returncode == 2
    assert "cannot reach a Ray head at 127.0.0.1:1" in error_line(res)
    assert time.perf_counter() - t0 < 60 and not (tmp_path / "b").exists()
    res = waiter("bench", "--ray", "no-port", "--episodes", "1", "--methods", "naive", "--out", tmp_path / "b")
    assert res.returncode == 2 and "is not HOST:PORT" in error_line(res)


def test_pinned_workers_are_refused_on_ray(tmp_path):
    res = waiter("train", "--seeds", "0,1", "--ray", "--pin-workers", "--steps", "64", "--out", tmp_path / "t")
    assert res.returncode == 2 and "--pin-workers cannot be used on Ray" in error_line(res)
    assert not (tmp_path / "t").exists()


def test_without_ray_the_flag_names_the_extra(tmp_path):
    code = ("import sys; sys.modules['ray'] = None; import waiter_cli; "
            f"sys.exit(waiter_cli.main(['bench', '--ray', '--episodes', '1', '--methods', 'naive', '--out', "
            f"{str(tmp_path / 'b')!r}]))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 2
    assert 'pip install "waiter[cluster]"' in error_line(res)


def test_cluster_options_are_checked():
    with pytest.raises(ClusterError, match="num_cpus must be >= 1"):
        ClusterConfig(num_cpus=0)
    assert parse_seeds("0, 1,2") == (0, 1, 2)
    for bad in ("0,x", "1,1", ""):
        with pytest.raises(ClusterError, match="--seeds"):
            parse_seeds(bad)


def test_a_grid_in_the_hyperparameter_yaml_gives_one_config_per_point(tmp_path):
    path = tmp_path / "grid.yml"
    path.write_text("WaiterResidual-v0:\n"
                    "  n_timesteps: 2048\n  n_envs: 1\n"
                    "  learning_rate: {grid_search: [1.0e-4, 3.0e-4]}\n"
                    "  env_kwargs:\n    config:\n      time_cost_per_s: {grid_search: [2.0, 3.0]}\n")
    configs = grid_configs(path, eval_episodes=2)
    assert list(configs) == ["learning_rate=0.0001,time_cost_per_s=2", "learning_rate=0.0001,time_cost_per_s=3",
                             "learning_rate=0.0003,time_cost_per_s=2", "learning_rate=0.0003,time_cost_per_s=3"]
    c = configs["learning_rate=0.0003,time_cost_per_s=2"]
    assert c.learning_rate == 3e-4 and c.residual.time_cost_per_s == 2.0 and c.total_steps == 2048
    assert c.n_envs == 1 and c.eval_episodes == 2 and c.method == "residual"
    path.write_text("planners.rl.residual:WaiterResidual-v0:\n  gamma: {grid_search: [0.99, 2.0]}\n")
    with pytest.raises(Exception, match="gamma=2.*gamma must be in"):
        grid_configs(path)


def test_the_summary_is_mean_and_std_over_seeds():
    runs = [{"seed": s, "point": "", "success_rate": r, "t_e_mean_s": t, "attempt": 0}
            for s, r, t in ((0, 1.0, 2.0), (1, 0.5, 3.0), (2, 0.0, None))]
    summary = summarize(runs, {"": BenchConfig()}, (0, 1, 2), 1.0, "ray")
    point = summary["points"][0]
    assert point["success_rate"]["mean"] == pytest.approx(0.5) and point["success_rate"]["std"] == pytest.approx(0.5)
    assert point["t_e_mean_s"] == {"mean": 2.5, "std": pytest.approx(0.7071, abs=1e-4), "n": 2}
    from planners.rl import TrainConfig

    text = summary_markdown(summarize(runs[2:], {"": TrainConfig(eval_episodes=4)}, (2,), 1.0, "ray"))
    assert "4 episodes each" in text and "| - | 1 | 0% ± 0% | - |" in text and "nan" not in text


TINY_TRAIN = ("--steps", "256", "--envs", "1", "--eval-every", "0", "--eval-episodes", "1", "--checkpoint-every", "0")


def test_train_seeds_as_ray_tasks_write_each_run_and_the_summary(before, tmp_path):
    pytest.importorskip("stable_baselines3")
    out = tmp_path / "seeds"
    res = waiter("train", "--seeds", "0,1", "--ray", "--ray-cpus", "2", *TINY_TRAIN, "--out", out)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["executor"] == "ray" and summary["seeds"] == [0, 1] and summary["retries"] == 0
    runs = {r["seed"]: r for r in summary["runs"]}
    for seed in (0, 1):
        meta = json.loads((out / f"seed_{seed}" / "train.json").read_text())
        assert meta["config"]["seed"] == seed and runs[seed]["success_rate"] == meta["success_rate"]
        assert (out / f"seed_{seed}" / runs[seed]["policy"]).read_bytes()[:2] == b"PK"  # the policy zip
        assert (out / f"seed_{seed}" / "curve.png").is_file()
    rates = [runs[s]["success_rate"] for s in (0, 1)]
    point = summary["points"][0]["success_rate"]
    assert point["mean"] == pytest.approx(sum(rates) / 2) and point["n"] == 2
    assert "± " in (out / "train_summary.md").read_text()
    assert ray_processes() <= before


@pytest.mark.slow
def test_a_grid_runs_as_tune_trials(tmp_path):
    pytest.importorskip("stable_baselines3")
    grid = tmp_path / "grid.yml"
    grid.write_text("planners.rl.residual:WaiterResidual-v0:\n  n_timesteps: 256\n  n_envs: 1\n"
                    "  learning_rate: {grid_search: [1.0e-4, 3.0e-4]}\n")
    out = tmp_path / "grid"
    res = waiter("train", "--seeds", "0", "--grid", grid, "--ray-cpus", "2", *TINY_TRAIN[4:], "--out", out)
    assert res.returncode == 0, res.stderr
    summary = json.loads((out / "train_summary.json").read_text())
    assert summary["executor"] == "tune" and [p["point"] for p in summary["points"]] == [
        "learning_rate=0.0001", "learning_rate=0.0003"]
    for p in summary["points"]:
        assert (out / "grid" / p["point"] / "seed_0" / "train.json").is_file()
