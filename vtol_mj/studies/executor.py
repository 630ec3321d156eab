"""One executor for every study: tasks on a local process pool, or on a Dask cluster.

Results come back in completion order through ``on_result(index, result)``. Workers print to
stderr only (their stdout is joined to it), leave SIGINT
to the parent (which stops the study cleanly), take SIGTERM's default action, and on Linux are
sent SIGTERM when the parent dies (``PR_SET_PDEATHSIG``), so no worker outlives its study.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any

#: prctl option: the signal the kernel sends this process when its parent thread exits (Linux).
_PR_SET_PDEATHSIG = 1


def _worker_init() -> None:
    os.dup2(2, 1)  # what solver libraries print from C goes to stderr: the parent's stdout is its report
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass


def execute(
    fn: Callable[..., Any],
    tasks: Sequence[tuple],
    *,
    workers: int,
    dask: str | None = None,
    on_result: Callable[[int, Any], None],
    stop: Callable[[], bool] = lambda: False,
) -> bool:
    """Run ``fn(*task)`` for every task; ``on_result(i, result)`` as each finishes.

    ``dask``: ``None`` (a process pool of ``workers``), ``"local"`` (a Dask ``LocalCluster`` of
    ``workers`` single-threaded processes) or a scheduler address. Returns False if ``stop()``
    turned true: pending tasks are cancelled, the running ones finish and their results are kept.
    """
    if dask is not None:
        return _execute_dask(fn, tasks, dask, workers, on_result, stop)
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    pool = ProcessPoolExecutor(max_workers=workers, initializer=_worker_init)
    try:
        index = {pool.submit(fn, *t): i for i, t in enumerate(tasks)}
        pending = set(index)
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for f in done:
                on_result(index[f], f.result())
            if stop():
                for f in pending:
                    f.cancel()
                wait(pending)
                for f in pending:
                    if not f.cancelled():
                        on_result(index[f], f.result())
                return False
        return True
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _execute_dask(fn, tasks, address: str, workers: int, on_result, stop) -> bool:
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if address == "local":
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        client = Client(address)
    try:
        futures = [client.submit(fn, *t, pure=False) for t in tasks]
        index = {f.key: i for i, f in enumerate(futures)}
        for f in as_completed(futures):
            on_result(index[f.key], f.result())
            if stop():
                client.cancel(futures)
                return False
        return True
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
