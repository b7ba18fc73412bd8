"""Bench episodes as Ray tasks, run again when their worker dies, with the driver's own work in
threads beside them."""
from __future__ import annotations

import contextlib
import os
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from waiter_env.atomic import atomic_path

from .session import ClusterConfig, as_completed, peak_rss_mb, ray_session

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


def bench_episode_task(episode_task, config, nominal, variant, method: str, policies: dict):
    """One bench episode in a Ray worker: ``episode_task(config, nominal, variant, method)`` gives
    (Episode, what the worker built), to which the worker's pid, node and peak memory are added."""
    import ray

    episode, built = episode_task(_local_policies(config, policies), nominal, variant, method)
    return episode, {"pid": os.getpid(), "node": ray.get_runtime_context().get_node_id(), "rss_mb": peak_rss_mb(),
                     **built}


def _episode_name(variant, method: str) -> str:
    return f"{method} on {variant.family} draw {variant.index}"


def run_bench_episodes(episode_task, config, nominal, specs: list, cluster: ClusterConfig, prepare=(), spare=(),
                       finish=None):
    """The bench's episodes ``specs`` [(Variant, method)] as Ray tasks, each
    ``episode_task(config, nominal, variant, method)`` -> (Episode, what the worker built; a
    module-level function, which Ray sends by name), in the order of ``specs``, and what
    happened: retries, workers, their peak memory; ``finish(episodes, executor)`` of them if given, else the pair.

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
            episodes, infos, retried, wall = _run_tasks(ray, episode_task, config, nominal, specs, cluster,
                                                        start_spare, cpus)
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


def _run_tasks(ray, episode_task, config, nominal, specs: list, cluster: ClusterConfig, on_spare, cpus: float):
    """Each episode a task: (episodes, infos, the names of those run again, wall s). ``on_spare()``
    is called whenever fewer episodes are left than the cluster has ``cpus``."""
    start = time.perf_counter()
    task = ray.remote(num_cpus=1, max_retries=0)(bench_episode_task)
    config_ref, nominal_ref, policies = ray.put(config), ray.put(nominal), ray.put(_policy_files(config))
    episodes, infos, retried = [None] * len(specs), [None] * len(specs), []
    left = len(specs)
    with tqdm(total=len(specs), desc="bench (ray)", unit="episode", disable=not config.progress) as bar:
        for i, (episode, info), attempt in as_completed(
                ray, lambda i: task.remote(episode_task, config_ref, nominal_ref, *specs[i], policies), len(specs),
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


