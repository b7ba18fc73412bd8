"""Ray for the two jobs that outgrow one machine: `waiter bench --ray` and `waiter train --seeds`.

Needs the [cluster] extra (``pip install "waiter[cluster]"``: Ray with Tune). Ray is imported only
here, and only when asked for.

Bench: each (method, scenario draw) episode is one Ray task calling
``planners.bench.run_episode_spec``, whose result depends only on (method, draw, seed). Each worker
process keeps its own ``planners.bench.Methods`` (``worker_methods``): the RL policy loaded once, the
naive duration found once, and the motions of the last scenarios it planned, each plan with the OCP
it built and compiled (the paper family's draws repeat: one plan and one C compile per worker).

Retries: a task whose worker or node died (``WORKER_DIED``) is submitted again by the driver, up to
``ClusterConfig.max_retries`` times (``_as_completed``), so the driver knows which episode or seed
ran twice and reports it. The tasks themselves have Ray's ``max_retries=0``: Ray's own retry would
hide the second attempt, and telling it apart from inside the task needs an actor, one more
process to start before the first episode.

Train: each seed is one Ray task that calls ``planners.rl.train`` in a temporary folder and returns
the files it wrote, which the driver writes under ``--out``; with a hyperparameter grid
(``grid_configs``: the rl-zoo3 YAML of ``--hyperparams`` with Tune's ``{grid_search: [...]}``
values), each (grid point, seed) is a Ray Tune trial instead. ``train_summary.json`` / ``.md`` give
each run's final evaluation (``TrainResult.success_rate``, ``t_e_mean_s``) and, per grid point,
their mean ± sample standard deviation over the seeds.

Results always land on the machine that runs the command: workers return them, they write nothing
the driver needs (Tune keeps its trial records under ``--out/tune``).
"""
from __future__ import annotations

import contextlib
import os
import socket
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from waiter_env.atomic import atomic_path, write_json
from waiter_env.errors import MissingExtraError, WaiterError

EXTRA = "cluster"
# keep a local Ray light: no usage reports, no dashboard (ray_session), a small object store
RAY_ENV_DEFAULTS = {"RAY_USAGE_STATS_ENABLED": "0"}
# the errors of a task whose process or node died (not of its code): the driver runs it again
WORKER_DIED = ("WorkerCrashedError", "NodeDiedError", "OutOfMemoryError")


class ClusterError(WaiterError):
    """Ray cannot start or be reached, or an episode's worker died more often than it is retried."""


def require_ray(what: str = "--ray", tune: bool = False):
    """``ray`` (with ``ray.tune`` if asked) imported, or a one-line ``MissingExtraError`` naming the extra."""
    try:
        import ray
        if tune:
            import ray.tune  # noqa: F401 (needs pandas, pyarrow, ...: Ray's own [tune] extra)
    except ImportError as exc:
        missing = getattr(exc, "name", None) or "ray"
        raise MissingExtraError(f"{what} needs the optional dependencies [{EXTRA}] (ray[tune]); {missing} is not "
                                f"installed: pip install \"waiter[{EXTRA}]\"") from None
    return ray


@dataclass(frozen=True)
class ClusterConfig:
    """Where Ray runs.

    Attributes:
        address: a running cluster's head, "HOST:PORT" (as `ray start --head` prints it) or "auto";
            None starts a local Ray for this command alone.
        num_cpus: CPUs of the local Ray (None: the machine's); ignored with an address.
        max_retries: how often a task whose worker died is run again.
        object_store_mb: the local Ray's shared-memory object store (episodes pass little data).
        connect_timeout_s: how long to wait for a head's port to answer before giving up.
    """

    address: str | None = None
    num_cpus: int | None = None
    max_retries: int = 1
    object_store_mb: int = 100
    connect_timeout_s: float = 5.0

    def __post_init__(self):
        if self.num_cpus is not None and self.num_cpus < 1:
            raise ClusterError(f"num_cpus must be >= 1, got {self.num_cpus}")
        if self.max_retries < 0:
            raise ClusterError(f"max_retries must be >= 0, got {self.max_retries}")
        if self.object_store_mb < 80:  # Ray refuses less than 75 MiB
            raise ClusterError(f"object_store_mb must be >= 80, got {self.object_store_mb}")

    def run_bench_episodes(self, bench, config, nominal, specs: list, prepare=(), spare=(), finish=None):
        """``run_bench_episodes`` on this cluster (what ``planners.bench.run_bench`` calls)."""
        return run_bench_episodes(bench, config, nominal, specs, self, prepare, spare, finish)


def _check_reachable(address: str, timeout_s: float) -> None:
    """Ray waits minutes for a head that is not there; a TCP connect tells at once."""
    if address in ("auto", "local") or address.startswith("ray://"):
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ClusterError(f"Ray address {address!r} is not HOST:PORT (as `ray start --head` prints it)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ClusterError(f"cannot reach a Ray head at {address}: {reason} "
                           f"(start one with `ray start --head`, or leave the address out for a local Ray)") from None


@contextlib.contextmanager
def ray_session(cluster: ClusterConfig, what: str = "--ray", tune: bool = False):
    """Ray connected (or a local one started) for the block; shut down after it if it started here."""
    ray = require_ray(what, tune)
    for key, value in RAY_ENV_DEFAULTS.items():
        os.environ.setdefault(key, value)
    started = not ray.is_initialized()
    if started:
        if cluster.address is not None:
            _check_reachable(cluster.address, cluster.connect_timeout_s)
            kwargs = {"address": cluster.address}
        else:
            kwargs = {"address": "local", "num_cpus": cluster.num_cpus or os.cpu_count(), "include_dashboard": False,
                      "object_store_memory": cluster.object_store_mb * 2**20}
        try:
            ray.init(**kwargs, log_to_driver=False, logging_level="ERROR")
        except Exception as exc:  # Ray raises ConnectionError, RuntimeError, ValueError: one line all the same
            lines = [ln for ln in str(exc).splitlines() if ln.strip()] or [type(exc).__name__]
            where = cluster.address or "local"
            raise ClusterError(f"cannot start Ray ({where}): {lines[0]}") from None
    try:
        yield ray
    finally:
        if started:
            if cluster.address is None:
                _stop_autoscaler_monitor(ray)
            ray.shutdown()


def _stop_autoscaler_monitor(ray) -> None:
    """Stop the local Ray's autoscaler monitor before ``ray.shutdown``, which would stop the GCS
    first: the monitor's SIGTERM handler then reports to a GCS that is gone, and Ray SIGKILLs it
    after a 1 s timeout (1.0 s of the 1.35 s of ``ray.shutdown``, measured with Ray 2.61). A local
    Ray has nothing to autoscale. Ray's own Node API; a Ray without it shuts down as before."""
    node = getattr(getattr(getattr(ray, "_private", None), "worker", None), "_global_node", None)
    with contextlib.suppress(Exception):
        node.kill_monitor(check_alive=False)


def peak_rss_mb() -> float:
    """This process's peak resident memory (VmHWM), MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


# --- bench -----------------------------------------------------------------------------------
POLICY_FIELDS = ("policy", "residual_policy")  # BenchConfig's policy files, sent to the workers


def _policy_files(config) -> dict:
    """{field: bytes} of the policy files the config names (a worker on another machine has no
    access to the driver's files; the shipped policies are in every installed waiter)."""
    return {name: Path(getattr(config, name)).read_bytes() for name in POLICY_FIELDS
            if getattr(config, name, None) is not None}


def _local_policies(config, files: dict):
    """The config with its policy files written in this worker's temp folder, named by content
    (so that the worker's cache, keyed by the paths, keeps across episodes)."""
    import hashlib

    changes = {}
    for name, data in files.items():
        path = Path(tempfile.gettempdir()) / f"waiter_{name}_{hashlib.sha256(data).hexdigest()[:16]}.zip"
        if not path.is_file():
            with atomic_path(path) as tmp:
                tmp.write_bytes(data)
        changes[name] = str(path)
    return replace(config, **changes) if changes else config


def bench_episode_task(bench, config, nominal, variant, method: str, policies: dict):
    """One bench episode in a Ray worker (``bench``: the module ``planners.bench``, passed in so that
    this module does not import it back): (Episode, facts about the worker)."""
    import ray

    run_episode_spec, worker_methods = bench.run_episode_spec, bench.worker_methods
    config = _local_policies(config, policies)
    episode = run_episode_spec(config, nominal, variant, method)
    methods = worker_methods(config, nominal)
    return episode, {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(), "rss_mb": peak_rss_mb(),
                     "motions_built": dict(methods.built), "ocps_built": methods.transcriptions.built}


def _episode_name(variant, method: str) -> str:
    return f"{method} on {variant.family} draw {variant.index}"


def run_bench_episodes(bench, config, nominal, specs: list, cluster: ClusterConfig, prepare=(), spare=(),
                       finish=None):
    """The bench's episodes ``specs`` [(Variant, method)] as Ray tasks (``bench``: the module
    ``planners.bench``), in the order of ``specs``, and what happened: retries, workers, their
    peak memory; ``finish(episodes, executor)`` of them if given, else the pair.

    The driver's own work runs in threads beside the episodes, where it takes no CPU from them:
    the callables ``prepare`` from before Ray starts (the tasks do not wait for them), ``spare``
    once a local worker has no episode left to start (at once on a remote cluster), both at a
    lower CPU priority (``_lower_priority``); ``finish`` while Ray shuts down."""
    prepare, spare = list(prepare or ()), list(spare or ())
    with ThreadPoolExecutor(max(len(prepare) + len(spare), 1), thread_name_prefix="waiter-driver",
                            initializer=_lower_priority) as background, \
            ThreadPoolExecutor(1, thread_name_prefix="waiter-report") as report:
        jobs = [background.submit(f) for f in prepare]

        def start_spare():  # once, however often called
            jobs.extend(background.submit(f) for f in spare)
            spare.clear()

        if cluster.address is not None:  # the workers are elsewhere: this machine is spare already
            start_spare()
        with ray_session(cluster, "waiter bench --ray") as ray:
            cpus = ray.cluster_resources().get("CPU", 0.0)
            episodes, infos, retried, wall = _run_tasks(ray, bench, config, nominal, specs, cluster, start_spare, cpus)
            start_spare()
            for job in jobs:
                job.result()
            executor = _executor(cluster, cpus, infos, retried, wall)
            if finish is None:
                return episodes, executor
            finished = report.submit(finish, episodes, executor)
        return finished.result()


BACKGROUND_NICE = 10


def _lower_priority() -> None:
    """This thread (and the compiler it starts) at nice ``BACKGROUND_NICE``, so that it takes only
    the CPU that Ray's start-up and the episodes leave: the driver's compile while Ray starts made
    ``ray.init`` take 3.9-4.1 s instead of 2.8 s on 2 cores (measured). Linux keeps a nice value per
    thread; elsewhere, or when it cannot be raised, the thread keeps its priority."""
    if sys.platform.startswith("linux"):
        import threading

        with contextlib.suppress(OSError):
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(),
                           max(os.getpriority(os.PRIO_PROCESS, 0), BACKGROUND_NICE))


def _run_tasks(ray, bench, config, nominal, specs: list, cluster: ClusterConfig, on_spare, cpus: float):
    """Each episode a task: (episodes, infos, the names of those run again, wall s). ``on_spare()``
    is called whenever fewer episodes are left than the cluster has ``cpus``."""
    start = time.perf_counter()
    task = ray.remote(num_cpus=1, max_retries=0)(bench_episode_task)
    config_ref, nominal_ref, policies = ray.put(config), ray.put(nominal), ray.put(_policy_files(config))
    episodes, infos, retried = [None] * len(specs), [None] * len(specs), []
    left = len(specs)
    with tqdm(total=len(specs), desc="bench (ray)", unit="episode", disable=not config.progress) as bar:
        for i, (episode, info), attempt in _as_completed(
                ray, lambda i: task.remote(bench, config_ref, nominal_ref, *specs[i], policies), len(specs),
                lambda i: _episode_name(*specs[i]), cluster):
            episodes[i], infos[i] = episode, {**info, "attempt": attempt}
            if attempt > 0:
                retried.append(_episode_name(*specs[i]))
                bar.set_postfix(retries=len(retried), refresh=False)
            bar.update(1)
            left -= 1
            if left < cpus:
                on_spare()
    return episodes, infos, retried, time.perf_counter() - start


def _as_completed(ray, submit, count: int, name, cluster: ClusterConfig):
    """(i, result, attempt) of the tasks ``submit(i)``, i < ``count``, as they finish. One whose worker
    or node died is submitted again, ``cluster.max_retries`` times at most (``name(i)`` names it in
    the error after that)."""
    died = tuple(getattr(ray.exceptions, cls) for cls in WORKER_DIED)
    refs = {submit(i): i for i in range(count)}
    attempts, pending = [0] * count, list(refs)
    while pending:
        (ref,), pending = ray.wait(pending, num_returns=1)
        i = refs.pop(ref)
        try:
            result = _result(ray, ref, name(i), died)
        except died as exc:
            if attempts[i] >= cluster.max_retries:
                first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
                raise ClusterError(f"{name(i)}: its worker died {attempts[i] + 1} time(s) "
                                   f"({type(exc).__name__}: {first})") from None
            attempts[i] += 1
            ref = submit(i)
            refs[ref] = i
            pending.append(ref)
            continue
        yield i, result, attempts[i]


def _executor(cluster: ClusterConfig, cpus: float, infos: list, retried: list, wall: float) -> dict:
    """What the bench reports of its Ray run: retries, each worker's episodes, memory and builds."""
    workers: dict = {}
    for info in infos:
        w = workers.setdefault(f"{info['node'][:8]}:{info['pid']}", {"episodes": 0, "peak_rss_mb": 0.0})
        w["episodes"] += 1
        w["peak_rss_mb"] = max(w["peak_rss_mb"], info["rss_mb"])
        w["ocps_built"] = max(w.get("ocps_built", 0), info["ocps_built"])  # compiled OCPs (transcriptions)
        built = w.setdefault("motions_built", {})
        for method, n in info["motions_built"].items():  # counts so far when the episode ended: keep the last
            built[method] = max(built.get(method, 0), n)
    return {"executor": "ray", "address": cluster.address or "local", "cluster_cpus": cpus,
            "max_retries": cluster.max_retries, "retries": len(retried), "retried": retried,
            "tasks_wall_s": wall, "workers": workers,
            "worker_peak_rss_mb": max((w["peak_rss_mb"] for w in workers.values()), default=0.0)}


def _result(ray, ref, name: str, died: tuple):
    """ray.get of one task: a WaiterError raised inside stays itself, a dead worker (``died``) is
    re-raised for ``_as_completed`` to retry, any other failure is one ClusterError line."""
    try:
        return ray.get(ref)
    except died:
        raise
    except ray.exceptions.RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, WaiterError):
            raise cause from None
        raise ClusterError(f"{name} failed in its worker: {type(cause).__name__}: {cause}") from None
    except ray.exceptions.RayError as exc:
        first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise ClusterError(f"{name}: {type(exc).__name__}: {first}") from None


# --- training --------------------------------------------------------------------------------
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

    from .rl import config_from_hyperparams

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
    from .rl import train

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
            for i, result, attempt in _as_completed(ray, submit, len(jobs),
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


# --- the CLI's side ----------------------------------------------------------------------------
def cluster_from_args(args) -> ClusterConfig | None:
    """``--ray [ADDRESS]`` and ``--ray-cpus N`` as a ClusterConfig (None without --ray)."""
    if getattr(args, "ray", None) is None:
        if getattr(args, "ray_cpus", None) is not None:
            raise ClusterError("--ray-cpus sizes a local Ray: add --ray")
        return None
    if args.ray != "local" and args.ray_cpus is not None:
        raise ClusterError(f"--ray-cpus sizes a local Ray; the cluster at {args.ray} has the CPUs its nodes gave it")
    cluster = ClusterConfig(address=None if args.ray == "local" else args.ray, num_cpus=args.ray_cpus)
    require_ray("--ray")  # fail before any work, as ray_session would after it
    if cluster.address is not None:
        _check_reachable(cluster.address, cluster.connect_timeout_s)
    return cluster


def cmd_train_many(args, train_config) -> int:
    """`waiter train --seeds ... [--ray [ADDRESS]] [--grid FILE]`."""
    from .rl import require_rl

    require_rl("training")
    seeds = parse_seeds(args.seeds) if args.seeds else (train_config(args).seed,)
    if args.grid is not None:
        if args.hyperparams is not None:
            raise ClusterError("--grid and --hyperparams both name the hyperparameters: give one")
        overrides = {"algo": args.algo, "total_steps": args.steps, "n_envs": args.envs,
                     "failure_penalty": args.failure_penalty, "scenario": str(args.scenario),
                     "checkpoint_every": args.checkpoint_every, "eval_every": args.eval_every,
                     "eval_episodes": args.eval_episodes}
        configs = grid_configs(args.grid, **overrides)
    else:
        configs = {"": train_config(args)}
    if args.grid is not None and args.ray is None:  # Tune on a local Ray
        cluster = ClusterConfig(num_cpus=args.ray_cpus)
    else:
        cluster = cluster_from_args(args)
    if cluster is not None:
        if args.pin_workers:
            raise ClusterError("--pin-workers cannot be used on Ray: its trainings share the machine's CPUs")
        require_ray("waiter train --grid" if args.grid is not None else "waiter train --ray",
                    tune=args.grid is not None)
    summary = train_seeds(configs, seeds, args.out, cluster, tune=args.grid is not None)
    for line in summary_markdown(summary).splitlines():
        print(line)
    print(f"wrote {summary['files']['json']}, {summary['files']['md']} and one folder per run under {args.out}")
    return 0


def report_retries(executor: dict, stream=sys.stderr) -> None:
    """One stderr line per episode or run that ran again after its worker died (the CLI calls this)."""
    for name in executor.get("retried", []):
        print(f"warning: {name} was run again after its Ray worker died", file=stream)
