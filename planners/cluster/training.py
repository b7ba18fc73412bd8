"""Training seeds as Ray tasks, and hyperparameter grids as Ray Tune trials."""
from __future__ import annotations

import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from waiter_env.atomic import atomic_path, write_json
from waiter_env.errors import WaiterError

from .session import ClusterConfig, ClusterError, as_completed, peak_rss_mb, ray_session


def parse_seeds(text: str) -> tuple[int, ...]:
    """"0,1,2" -> (0, 1, 2); one line naming the bad input otherwise."""
    try:
        seeds = tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise ClusterError(f"--seeds must be comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise ClusterError(f"--seeds must name distinct seeds, got {text!r}")
    return seeds


def _grid_axes(node, prefix: tuple = ()) -> list:
    """[(key path, values)] of every ``{grid_search: [...]}`` in a YAML tree."""
    if isinstance(node, dict) and set(node) == {"grid_search"}:
        values = node["grid_search"]
        if not isinstance(values, list) or not values:
            raise ClusterError(f"{'.'.join(prefix)}: grid_search needs a non-empty list, got {values!r}")
        return [(prefix, values)]
    if isinstance(node, dict):
        return [axis for k, v in node.items() for axis in _grid_axes(v, (*prefix, k))]
    return []


def _set(tree: dict, path: tuple, value) -> dict:
    out = dict(tree)
    out[path[0]] = value if len(path) == 1 else _set(tree[path[0]], path[1:], value)
    return out


def grid_configs(path: str | Path, **overrides) -> dict:
    """The TrainConfig of every point of a hyperparameter grid: an rl-zoo3-style YAML as
    ``waiter train --hyperparams`` reads it (``planners.rl.config_from_hyperparams``), where any value,
    also under env_kwargs, may be Ray Tune's ``{grid_search: [v1, v2, ...]}``::

        WaiterResidual-v0:
          n_timesteps: !!float 1e5
          learning_rate: {grid_search: [1.0e-4, 3.0e-4]}
          env_kwargs:
            config:
              time_cost_per_s: {grid_search: [2.0, 3.0]}

    Returns {label: TrainConfig}, label "learning_rate=0.0001,time_cost_per_s=2" (one per
    combination); every point is validated here, before Ray starts. ``overrides`` as there.
    """
    import yaml

    from ..rl import config_from_hyperparams

    path = Path(path)
    try:
        doc = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ClusterError(f"--grid {path}: cannot read it ({type(exc).__name__})") from None
    try:
        axes = _grid_axes(doc)
    except ClusterError as exc:
        raise ClusterError(f"--grid {path}: {exc}") from None
    points = [{}]
    for key, values in axes:
        points = [{**p, key: v} for p in points for v in values]
    configs = {}
    with tempfile.TemporaryDirectory(prefix="waiter_grid_") as tmp:
        for point in points:
            tree = doc
            for key, value in point.items():
                tree = _set(tree, key, value)
            one = Path(tmp) / "point.yml"
            one.write_text(yaml.safe_dump(tree))
            label = ",".join(f"{key[-1]}={_short(value)}" for key, value in point.items())
            try:
                configs[label] = config_from_hyperparams(one, **overrides)
            except WaiterError as exc:
                raise type(exc)(f"--grid {path} ({label or 'no axes'}): {str(exc).split(': ', 1)[-1]}") from None
    return configs


def _short(value) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def train_one(config) -> dict:
    """``planners.rl.train`` in a temporary folder: its final evaluation and every file it wrote,
    {relative path: bytes} (a worker on another machine sends them back to the driver)."""
    from ..rl import train

    with tempfile.TemporaryDirectory(prefix="waiter_train_") as tmp:
        out = Path(tmp)
        result = train(config, out)
        files = {str(p.relative_to(out)): p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
        policy = str(Path(result.files["policy"]).relative_to(out))
    returns = np.asarray(result.episode_returns, float)
    nan_none = lambda x: None if x is None or not np.isfinite(x) else float(x)
    return {"seed": config.seed, "success_rate": nan_none(result.success_rate),
            "t_e_mean_s": nan_none(result.t_e_mean_s), "eval_episodes": config.eval_episodes,
            "train_wall_s": result.wall_s, "steps_per_s": result.steps_per_s,
            "final_mean_return_20": float(returns[-20:].mean()) if len(returns) else None,
            "policy": policy, "files": files, "rss_mb": peak_rss_mb()}


def _write_files(folder: Path, files: dict) -> None:
    for rel, data in files.items():
        with atomic_path(folder / rel) as tmp:
            tmp.write_bytes(data)


def _tune_trial(params: dict, configs=None) -> None:
    """A Ray Tune trial: one grid point and seed; reports the final evaluation, with the files as
    the trial's checkpoint."""
    from ray import tune

    config = replace(configs[params["point"]], seed=int(params["seed"]), progress=False)
    result = train_one(config)
    with tempfile.TemporaryDirectory(prefix="waiter_trial_") as tmp:
        _write_files(Path(tmp), result.pop("files"))
        metrics = {k: (float("nan") if v is None else v) for k, v in result.items() if not isinstance(v, str)}
        tune.report(metrics, checkpoint=tune.Checkpoint.from_directory(tmp))


def _folder(label: str, seed: int) -> str:
    return f"seed_{seed}" if not label else f"grid/{label.replace(',', '_')}/seed_{seed}"


def train_seeds(configs: dict, seeds: tuple[int, ...], out: str | Path, cluster: ClusterConfig | None = None,
                tune: bool = False) -> dict:
    """Train each of ``configs`` ({grid point label: TrainConfig}; one, labelled "", without a
    grid) once per seed; write each run under ``out`` (``seed_N/`` or ``grid/LABEL/seed_N/``: the
    policy, its curve, train.json) and the summary, ``train_summary.json`` and ``.md``.

    Without ``cluster`` the runs go one after another in this process; with it each run is a Ray
    task; with ``tune`` each is a Ray Tune trial (a local Ray when ``cluster`` is None).
    """
    out = Path(out)
    start = time.perf_counter()
    if tune:
        runs = _train_tune(configs, seeds, out, cluster or ClusterConfig())
    elif cluster is not None:
        runs = _train_ray(configs, seeds, out, cluster)
    else:
        runs = []
        for label, config in configs.items():
            for seed in seeds:
                result = train_one(replace(config, seed=seed))
                _write_files(out / _folder(label, seed), result.pop("files"))
                runs.append({**result, "point": label, "folder": _folder(label, seed), "attempt": 0})
    summary = summarize(runs, configs, seeds, time.perf_counter() - start,
                        "tune" if tune else "ray" if cluster else "serial")
    write_json(out / "train_summary.json", summary)
    with atomic_path(out / "train_summary.md") as tmp:
        tmp.write_text(summary_markdown(summary) + "\n")
    summary["files"] = {"json": out / "train_summary.json", "md": out / "train_summary.md"}
    return summary


def _train_ray(configs: dict, seeds, out: Path, cluster: ClusterConfig) -> list:
    jobs = [(label, seed) for label in configs for seed in seeds]
    with ray_session(cluster, "waiter train --ray") as ray:
        tasks = {label: ray.remote(num_cpus=config.n_envs, max_retries=0)(train_one)
                 for label, config in configs.items()}

        def submit(i: int):
            label, seed = jobs[i]
            return tasks[label].remote(replace(configs[label], seed=seed, progress=False))

        runs = [None] * len(jobs)
        with tqdm(total=len(jobs), desc="training (ray)", unit="run") as bar:
            for i, result, attempt in as_completed(ray, submit, len(jobs),
                                                    lambda i: f"training {_folder(*jobs[i])}", cluster):
                _write_files(out / _folder(*jobs[i]), result.pop("files"))
                runs[i] = {**result, "attempt": attempt, "point": jobs[i][0], "folder": _folder(*jobs[i])}
                bar.update(1)
    return runs


def _train_tune(configs: dict, seeds, out: Path, cluster: ClusterConfig) -> list:
    with ray_session(cluster, "waiter train --grid", tune=True):
        from ray import tune

        trainable = tune.with_resources(tune.with_parameters(_tune_trial, configs=configs),
                                        lambda params: {"cpu": configs[params["point"]].n_envs})
        space = {"point": tune.grid_search(list(configs)), "seed": tune.grid_search(list(seeds))}
        tuner = tune.Tuner(trainable, param_space=space, run_config=tune.RunConfig(
            name="grid", storage_path=str((out / "tune").resolve()), verbose=0,
            failure_config=tune.FailureConfig(max_failures=cluster.max_retries)))
        runs = []
        for result in tuner.fit():
            label, seed = result.config["point"], int(result.config["seed"])
            if result.error is not None:
                line = (str(result.error).strip().splitlines() or ["error"])[-1]
                raise ClusterError(f"the Tune trial {_folder(label, seed)} failed: {line}")
            folder = _folder(label, seed)
            result.checkpoint.to_directory(str(out / folder))
            metrics = {k: result.metrics.get(k) for k in ("success_rate", "t_e_mean_s", "eval_episodes",
                                                           "train_wall_s", "steps_per_s", "final_mean_return_20",
                                                           "rss_mb")}
            metrics = {k: None if isinstance(v, float) and not np.isfinite(v) else v for k, v in metrics.items()}
            policy = next((str(p.relative_to(out / folder)) for p in sorted((out / folder).glob("*.zip"))
                           if p.name != "best_model.zip"), None)
            runs.append({"seed": seed, **metrics, "policy": policy, "point": label, "folder": folder, "attempt": 0})
    order = [(label, seed) for label in configs for seed in seeds]
    return sorted(runs, key=lambda r: order.index((r["point"], r["seed"])))


def _mean_std(values: list) -> dict:
    xs = [float(x) for x in values if x is not None and np.isfinite(x)]
    return {"mean": float(np.mean(xs)) if xs else None,
            "std": float(np.std(xs, ddof=1)) if len(xs) > 1 else (0.0 if xs else None), "n": len(xs)}


def summarize(runs: list, configs: dict, seeds, wall_s: float, executor: str) -> dict:
    """Per grid point: the success rate and t_e of its seeds, mean ± sample standard deviation."""
    points = []
    for label, config in configs.items():
        members = [r for r in runs if r["point"] == label]
        points.append({"point": label, "config": asdict(config), "seeds": [r["seed"] for r in members],
                       "success_rate": _mean_std([r["success_rate"] for r in members]),
                       "t_e_mean_s": _mean_std([r["t_e_mean_s"] for r in members])})
    return {"seeds": list(seeds), "executor": executor, "wall_s": wall_s,
            "retries": sum(1 for r in runs if r.get("attempt", 0) > 0),
            "runs": [{k: v for k, v in r.items() if k != "files"} for r in runs], "points": points}


def summary_markdown(summary: dict) -> str:
    fmt = lambda ms, f: "-" if ms["mean"] is None else f"{f.format(ms['mean'])} ± {f.format(ms['std'])}"
    lines = [f"## Training over seeds {', '.join(map(str, summary['seeds']))} ({summary['executor']})", "",
             "| grid point | seeds | success rate | t_e (s) |", "|---|---|---|---|"]
    for p in summary["points"]:
        lines.append(f"| {p['point'] or '-'} | {len(p['seeds'])} | {fmt(p['success_rate'], '{:.0%}')} | "
                     f"{fmt(p['t_e_mean_s'], '{:.3f}')} |")
    episodes = sorted({p["config"].get("eval_episodes") for p in summary["points"]} - {None})
    each = f", {' or '.join(map(str, episodes))} episodes each" if episodes else ""
    lines += ["", "Mean ± sample standard deviation over the seeds of each run's final evaluation "
                  f"(`planners.rl.train`: deterministic{each}); t_e over successful episodes, - where none "
                  "succeeded."]
    return "\n".join(lines)


