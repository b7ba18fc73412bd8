"""The Ray session: ``ClusterConfig``, connecting to a head or starting a local Ray, and the
workers' memory."""
from __future__ import annotations

import contextlib
import os
import socket
from dataclasses import dataclass
from pathlib import Path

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


def check_reachable(address: str, timeout_s: float) -> None:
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
            check_reachable(cluster.address, cluster.connect_timeout_s)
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


def as_completed(ray, submit, count: int, name, cluster: ClusterConfig):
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
            result = task_result(ray, ref, name(i), died)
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


def task_result(ray, ref, name: str, died: tuple):
    """ray.get of one task: a WaiterError raised inside stays itself, a dead worker (``died``) is
    re-raised for ``as_completed`` to retry, any other failure is one ClusterError line."""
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
