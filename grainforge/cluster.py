"""The Dask cluster a scene's ``[parallel]`` table names: a LocalCluster of this machine's cores (the default), an
existing scheduler, or a Slurm or PBS cluster through dask-jobqueue. Started only when a stage has work for it, and
ended (every worker it started with it) when the stage ends, fails or is interrupted."""

from __future__ import annotations

import contextlib
import logging

from .errors import InputError, SceneError
from .parallel import available_cpus

log = logging.getLogger(__name__)

__all__ = ["PARALLEL_KEYS", "check_parallel", "dask_client", "worker_count"]

#: the ``[parallel]`` keys and their defaults
PARALLEL_KEYS = {
    "workers": "auto",  # "auto": this machine's cores; or a number
    "scheduler": None,  # "tcp://host:8786": an existing cluster (workers is then the cluster's)
    "jobqueue": None,  # "slurm" or "pbs": a dask-jobqueue cluster of `jobs` jobs
    "jobs": 1,
    "cores": 1,  # per job
    "memory": "4GB",  # per job
    "queue": None,
    "walltime": "01:00:00",
    "block": "auto",  # the block size (z, y, x), "auto", or "none" (one piece, no cluster)
}


def check_parallel(table, where: str = "") -> dict:
    """The ``[parallel]`` table with its defaults, checked.

    Parameters
    ----------
    table : dict
        The scene's ``[parallel]`` table (may be empty).
    where : str
        A prefix for the messages (the scene file).

    Returns
    -------
    dict
        Every key of `PARALLEL_KEYS`.
    """
    if not isinstance(table, dict):
        raise SceneError(f"{where}[parallel] must be a table of keys, got {table!r}")
    for key in table:
        if key not in PARALLEL_KEYS:
            raise SceneError(f"{where}unknown key {key!r} in [parallel]; allowed: {', '.join(PARALLEL_KEYS)}")
    p = {**PARALLEL_KEYS, **table}
    w = p["workers"]
    if not (w == "auto" or (isinstance(w, int) and not isinstance(w, bool) and w >= 1)):
        raise SceneError(f"{where}[parallel] workers = {w!r}: must be 'auto' or a whole number of at least 1")
    if p["scheduler"] is not None and not (isinstance(p["scheduler"], str) and "://" in p["scheduler"]):
        raise SceneError(f"{where}[parallel] scheduler = {p['scheduler']!r}: give an address like 'tcp://host:8786'")
    if p["jobqueue"] not in (None, "slurm", "pbs"):
        raise SceneError(f"{where}[parallel] jobqueue = {p['jobqueue']!r}: must be 'slurm' or 'pbs'")
    if p["scheduler"] is not None and p["jobqueue"] is not None:
        raise SceneError(f"{where}[parallel]: give scheduler or jobqueue, not both")
    for key in ("jobs", "cores"):
        if not (isinstance(p[key], int) and not isinstance(p[key], bool) and p[key] >= 1):
            raise SceneError(f"{where}[parallel] {key} = {p[key]!r}: must be a whole number of at least 1")
    b = p["block"]
    if not (b in ("auto", "none") or (isinstance(b, list) and all(isinstance(v, int) and v > 0 for v in b))):
        raise SceneError(f"{where}[parallel] block = {b!r}: must be 'auto', 'none' or positive sizes [z, y, x]")
    return p


def worker_count(parallel: dict) -> int:
    """The workers a LocalCluster of ``parallel`` would start (``workers``, or this machine's cores).

    Parameters
    ----------
    parallel : dict
        `check_parallel`'s table.

    Returns
    -------
    int
    """
    return available_cpus() if parallel["workers"] == "auto" else int(parallel["workers"])


@contextlib.contextmanager
def dask_client(parallel: dict):
    """A dask.distributed Client for ``parallel``; None (run in this process) for one local worker.

    Parameters
    ----------
    parallel : dict
        `check_parallel`'s table.

    Yields
    ------
    distributed.Client or None
        Closed on exit, and with it the cluster and every worker it started.
    """
    if parallel["scheduler"] is None and parallel["jobqueue"] is None and worker_count(parallel) == 1:
        yield None
        return
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise InputError(
            "[parallel] needs dask.distributed: pip install distributed (or set [parallel] workers = 1)"
        ) from None
    with contextlib.ExitStack() as stack:
        # Dask's own INFO lines (workers starting, keys cancelled) are noise in a grainforge run; its warnings stay
        quiet = logging.getLogger("distributed")
        stack.callback(quiet.setLevel, quiet.level)
        quiet.setLevel(logging.WARNING)
        if parallel["scheduler"] is not None:
            try:
                client = stack.enter_context(Client(parallel["scheduler"], timeout="20s"))
            except OSError as exc:
                raise InputError(
                    f"[parallel] scheduler {parallel['scheduler']}: no Dask scheduler answers there ({exc}); start "
                    f"one (dask scheduler) or leave the key out for this machine's cores"
                ) from None
        elif parallel["jobqueue"] is not None:
            try:
                import dask_jobqueue
            except ImportError:
                raise InputError("[parallel] jobqueue needs dask-jobqueue: pip install dask-jobqueue") from None
            kind = {"slurm": dask_jobqueue.SLURMCluster, "pbs": dask_jobqueue.PBSCluster}[parallel["jobqueue"]]
            cluster = stack.enter_context(
                kind(
                    cores=parallel["cores"], processes=parallel["cores"], memory=parallel["memory"],
                    queue=parallel["queue"], walltime=parallel["walltime"],
                )
            )  # fmt: skip
            cluster.scale(jobs=parallel["jobs"])
            client = stack.enter_context(Client(cluster))
        else:
            import dask

            # Dask starts its workers with MALLOC_TRIM_THRESHOLD_ set, which turns off glibc's dynamic mmap threshold:
            # every large temporary array is then a fresh mapping, and a block takes half as long again
            environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", {}))
            environ.pop("MALLOC_TRIM_THRESHOLD_", None)
            stack.enter_context(dask.config.set({"distributed.nanny.pre-spawn-environ": environ}))
            cluster = stack.enter_context(
                LocalCluster(
                    n_workers=worker_count(parallel), threads_per_worker=1, processes=True,
                    dashboard_address=":0", silence_logs=logging.CRITICAL,
                )
            )  # fmt: skip
            client = stack.enter_context(Client(cluster))
        log.info("Dask: %d workers, dashboard %s", len(client.scheduler_info()["workers"]), client.dashboard_link)
        yield client
