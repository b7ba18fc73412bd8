"""``run_bench``: every method on every draw, serially or as Ray tasks, and the report files."""
from __future__ import annotations

import time
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path

from tqdm import tqdm

from waiter_env.atomic import write_json
from waiter_env.errors import WaiterError
from waiter_env.scenario import Scenario, load_scenario

from .config import BenchConfig, controller_model, draw_variants, variant_scenarios
from .episode import episode_and_builds, run_episode_spec
from .methods import Methods, naive_for, worker_methods
from .report import aggregate, markdown, write_report


@dataclass
class BenchReport:
    episodes: list
    rows: list  # one dict per method, over all episodes
    family_rows: list  # one dict per (family, method)
    markdown: str
    files: dict
    meta: dict


def run_bench(config: BenchConfig, out: str | Path, cluster=None) -> BenchReport:
    """Run every method on every scenario draw; write bench.csv, bench.md, bench.json, bench.png.

    ``cluster``: a ``planners.cluster.ClusterConfig`` to run each episode as a Ray task (None: one
    after another in this process). The table is the same either way.
    """
    config.check()
    out = Path(out)
    start = time.perf_counter()
    nominal = load_scenario(config.scenario)
    variants = draw_variants(config, nominal)
    specs = [(v, m) for v in variants for m in config.methods]
    records = partial(write_controller_records, nominal, variants, out / "variants")
    report = partial(bench_report, config, nominal, variants, out, start)
    if cluster is None:
        records()
        episodes = []
        for v, method in tqdm(specs, desc="bench", unit="episode", disable=not config.progress):
            episodes.append(run_episode_spec(config, nominal, v, method))
        methods = worker_methods(config, nominal)
        return report(episodes, {"executor": "serial", "retries": 0, "motions_built": dict(methods.built),
                                 "ocps_built": methods.transcriptions.built})
    # local workers share this machine's compile cache: fill it while Ray starts; the records need
    # a core the episodes leave free (planners.cluster.run_bench_episodes)
    prepare = [partial(compile_for_workers, config, nominal, variants)] if cluster.address is None else []
    from ..cluster.episodes import run_bench_episodes

    return run_bench_episodes(episode_and_builds, config, nominal, specs, cluster, prepare=prepare,
                              spare=[records], finish=report)


def compile_for_workers(config: BenchConfig, nominal: Scenario, variants: list) -> None:
    """The planner's OCP compiled into this machine's compile cache (``nlp.jit_cache_dir``), so
    that workers on this machine load it instead of compiling it. One OCP serves every draw (its
    cups, payload and mu are parameters). A draw the planner cannot plan is left to its episode."""
    if "planner" not in config.methods or not variants:
        return
    try:
        Methods(config, nominal).compile_planner(variant_scenarios(nominal, variants[0])[0])
    except WaiterError:
        return


def write_controller_records(nominal: Scenario, variants: list, folder: Path) -> None:
    """The records of each draw: its feed-forward model, ``folder/<family>_<index>_controller.json``,
    and the world the plant simulated, robot and cups (``Scenario.truth_report``), ``..._truth.json``."""
    for v in variants:
        known, true = variant_scenarios(nominal, v)
        name = f"{v.family}_{v.index:03d}"
        controller_model(known, folder / f"{name}_controller.json")
        write_json(folder / f"{name}_truth.json", true.truth_report())


def bench_report(config: BenchConfig, nominal: Scenario, variants: list, out: Path, start: float,
                 episodes: list, executor: dict) -> BenchReport:
    """Aggregate the episodes and write the report files (``run_bench``)."""
    naive_T, naive_check = naive_for(config, nominal) if "naive" in config.methods else (None, None)
    rows = [aggregate([e for e in episodes if e.method == m], m, "all") for m in config.methods]
    family_rows = [aggregate([e for e in episodes if e.method == m and e.family == f], m, f)
                   for f in config.families for m in config.methods]
    meta = {"config": asdict(config), "wall_s": time.perf_counter() - start, "naive_duration_s": naive_T,
            "naive_check": naive_check, "retries": executor["retries"], "executor": executor}
    md = markdown(rows, family_rows, config, meta)
    files = write_report(out, episodes, rows, family_rows, md, meta, variants)
    return BenchReport(episodes, rows, family_rows, md, files, meta)


