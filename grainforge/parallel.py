"""One way to map a function over independent per-grain tasks: in order, in worker processes, with a
progress bar. Used by the stages whose work splits by grain (describe, bodies, refine); results come
back in task order, so a result never depends on the number of workers."""

from __future__ import annotations

import os

__all__ = ["available_cpus", "one_blas_thread", "pmap", "one_process"]

#: `one_process` in force: `pmap` starts no pool (a Dask worker, one of as many as the cores, runs its tasks alone)
_ONE_PROCESS = [False]


def one_process():
    """A context in which `pmap` runs every task in this process: for work that is itself one of many run side
    by side (a block of a blocked generation on a Dask worker), where a pool of its own would take the cores the
    other workers run on.

    Returns
    -------
    contextlib.AbstractContextManager
    """
    import contextlib

    @contextlib.contextmanager
    def ctx():
        was = _ONE_PROCESS[0]
        _ONE_PROCESS[0] = True
        try:
            yield
        finally:
            _ONE_PROCESS[0] = was

    return ctx()


def available_cpus() -> int:
    """The CPUs this process may run on (its affinity mask; the CPU count where there is none).

    Returns
    -------
    int
    """
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def one_blas_thread():
    """A context in which the BLAS libraries numpy and scipy loaded run on one thread (threadpoolctl).

    For small dense work done many times, such as L-BFGS-B on a clump's few hundred variables: there a second
    OpenBLAS thread gives nothing, and while another process holds a core it spins against it (one grain's
    clump, 30 spheres: 0.44 s with one thread; with OpenBLAS' two, 0.65 s beside a busy loop and 1.15 s
    beside a LIGGGHTS run, `docs/benchmarks.md`).

    Returns
    -------
    threadpoolctl.threadpool_limits
        A context manager; the libraries' thread counts are restored when it exits.
    """
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1, user_api="blas")


#: light tasks (a grain's descriptors, its waist) below this many run in this process: a pool's start
#: costs more than it saves
LIGHT_TASKS_PARALLEL_FROM = 100


def _worker_signals():
    """In a worker: Ctrl-C goes to the parent (which ends the pool), SIGTERM and SIGHUP end the worker."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_DFL)


def pmap(
    fn,
    tasks,
    *,
    workers: int | None = None,
    progress: bool = False,
    desc: str = "",
    unit: str = "grain",
    max_workers: int = 8,
    parallel_from: int = 2,
    client=None,
):
    """``[fn(t) for t in tasks]`` in ``workers`` processes (None: the CPUs available, at most ``max_workers``,
    and one when there are fewer than ``parallel_from`` tasks), or on a Dask ``client``'s workers.

    ``fn`` must be a module-level function and the tasks picklable. Returns a list in task order.

    Parameters
    ----------
    fn : callable
        A picklable function of one task.
    tasks : sequence
        Its arguments.
    workers : int, optional
        Processes (default: the CPUs available); the result does not depend on it.
    progress : bool
        A progress bar.
    desc, unit : str
        The progress bar's label and unit.
    max_workers : int
        Processes at most when ``workers`` is None.
    parallel_from : int
        Fewer tasks than this run in this process.
    client : distributed.Client, optional
        Run the tasks on its cluster instead (in batches, results in task order); ``workers`` is then ignored.

    Returns
    -------
    list
    """
    import multiprocessing

    tasks = list(tasks)
    if client is not None and len(tasks) >= parallel_from:
        return _on_client(client, fn, tasks, progress, desc, unit)
    if workers is None:
        # a daemonic process (a multiprocessing.Pool worker, say) may not start processes of its own
        serial = multiprocessing.current_process().daemon or len(tasks) < parallel_from
        workers = 1 if serial else min(max_workers, available_cpus())
    if multiprocessing.current_process().daemon or _ONE_PROCESS[0]:
        workers = 1  # a pool's worker cannot start a pool of its own
    workers = max(1, min(int(workers), len(tasks)))
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), desc=desc, unit=unit)
    out = []
    try:
        if workers == 1:
            results = map(fn, tasks)
            for r in results:
                out.append(r)
                if bar is not None:
                    bar.update()
        else:
            # a pool that is terminated, not waited for, when this process stops (an error, Ctrl-C, SIGTERM
            # through the CLI): no worker outlives the run
            pool = multiprocessing.get_context("fork").Pool(workers, initializer=_worker_signals)
            try:
                for r in pool.imap(fn, tasks, chunksize=max(1, len(tasks) // (8 * workers))):
                    out.append(r)
                    if bar is not None:
                        bar.update()
                pool.close()
            except BaseException:
                pool.terminate()
                raise
            finally:
                pool.join()
    finally:
        if bar is not None:
            bar.close()
    return out


def _on_client(client, fn, tasks, progress: bool, desc: str, unit: str) -> list:
    """`pmap` on a Dask client: the tasks in batches (a few per worker), results in task order."""
    from distributed import as_completed

    n_workers = max(1, len(client.scheduler_info().get("workers", {})))
    size = max(1, len(tasks) // (8 * n_workers))
    batches = [tasks[i : i + size] for i in range(0, len(tasks), size)]
    futures = client.map(_batch, [fn] * len(batches), batches, pure=False)
    index = {f.key: i for i, f in enumerate(futures)}
    out = [None] * len(batches)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(tasks), desc=desc, unit=unit)
    try:
        for fut in as_completed(futures):
            i = index[fut.key]
            out[i] = fut.result()
            if bar is not None:
                bar.update(len(batches[i]))
    finally:
        if bar is not None:
            bar.close()
        for fut in futures:
            fut.cancel()
    return [r for batch in out for r in batch]


def _batch(fn, tasks):
    return [fn(t) for t in tasks]
