"""One executor for every study: tasks on a local pool of worker processes, or on a Dask cluster.

Results come back in completion order through ``on_result(index, result)``. A local worker runs one
task at a time, handed to it over its own pipe, so the parent knows which task each worker runs: a
worker that dies (``os._exit``, a segfault, SIGKILL, the OOM killer) costs only the task it was
running, reported through ``on_lost(index, reason)``, and the next task goes to a fresh worker (a
``ProcessPoolExecutor`` cannot tell which task killed it: it fails every pending future). Workers
print to stderr only (their stdout is joined to it), leave SIGINT to the parent (which stops the
study cleanly), take SIGTERM's default action, and on Linux are sent SIGTERM when the parent dies
(``PR_SET_PDEATHSIG``), so no worker outlives its study.
"""

from __future__ import annotations

import contextlib
import ctypes
import logging
import multiprocessing
import os
import signal
import sys
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from typing import Any

#: prctl option: the signal the kernel sends this process when its parent thread exits (Linux).
_PR_SET_PDEATHSIG = 1
#: How often [s] the parent polls ``stop()`` while it waits for results.
_POLL = 0.2


class WorkerDied(RuntimeError):
    """A worker process died running a task of a study that has no ``on_lost`` (one-line message)."""


class RemoteError(Exception):
    """The traceback of an exception raised in a worker (the ``__cause__`` of the one re-raised here)."""


def died(exitcode: int | None) -> str:
    """Why a worker is gone: ``worker process died (exit code 3)`` or ``(signal SIGKILL)``."""
    if exitcode is not None and exitcode < 0:
        try:
            return f"worker process died (signal {signal.Signals(-exitcode).name})"
        except ValueError:
            return f"worker process died (signal {-exitcode})"
    return f"worker process died (exit code {exitcode})"


def _worker_init() -> None:
    os.dup2(2, 1)  # what solver libraries print from C goes to stderr: the parent's stdout is its report
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass


def _serve(conn: Connection, fn: Callable[..., Any]) -> None:
    """A worker: ``fn(*task)`` for each task received on ``conn`` (None: stop), answered with
    ``("ok", result)`` or ``("error", exception, traceback)``. ``SystemExit`` ends the process (a
    death, like ``os._exit``)."""
    import traceback

    _worker_init()
    while True:
        try:
            task = conn.recv()
        except EOFError:  # the parent is gone
            return
        if task is None:
            return
        try:
            reply: tuple = ("ok", fn(*task))
        except Exception as err:
            reply = ("error", err, traceback.format_exc())
        try:
            conn.send(reply)
        except Exception as err:  # a result or an exception that does not pickle
            conn.send(("error", RuntimeError(f"cannot send the task's result back: {err}"), traceback.format_exc()))


def execute(
    fn: Callable[..., Any],
    tasks: Sequence[tuple],
    *,
    workers: int,
    dask: str | None = None,
    on_result: Callable[[int, Any], None],
    on_lost: Callable[[int, str], None] | None = None,
    stop: Callable[[], bool] = lambda: False,
) -> bool:
    """Run ``fn(*task)`` for every task; ``on_result(i, result)`` as each finishes.

    ``dask``: ``None`` (a pool of ``workers`` processes), ``"local"`` (a Dask ``LocalCluster`` of
    ``workers`` single-threaded processes) or a scheduler address. A task whose worker process died
    goes to ``on_lost(i, reason)`` (without ``on_lost``: :class:`WorkerDied`); an exception in ``fn``
    is raised here. Returns False if ``stop()`` turned true before every task ran: no new task
    starts, the running ones finish and their results are kept.
    """
    lost = on_lost or _raise_lost
    if dask is not None:
        return _execute_dask(fn, tasks, dask, workers, on_result, lost, stop)
    return _execute_local(fn, tasks, workers, on_result, lost, stop)


def _raise_lost(i: int, reason: str) -> None:
    raise WorkerDied(f"task {i}: {reason}")


def _execute_local(fn, tasks: Sequence[tuple], workers: int, on_result, on_lost, stop) -> bool:
    """:func:`execute` on local worker processes, started as needed, each running one task at a time."""
    ctx = multiprocessing.get_context()
    todo = deque(range(len(tasks)))
    busy: dict[Connection, tuple[Any, int]] = {}  # a worker's pipe -> (its process, the task it runs)
    idle: list[tuple[Connection, Any]] = []
    stopped = False
    try:
        while True:
            stopped = stopped or stop()
            while todo and not stopped and len(busy) < workers:
                fresh = not idle
                conn, proc = idle.pop() if idle else _start(ctx, fn)
                i = todo.popleft()
                try:
                    conn.send(tasks[i])
                except OSError:  # the worker is gone: an idle one that never had the task, or a fresh one
                    _close(conn, proc)
                    if fresh:  # charged, so that a worker dying at its start cannot respawn without end
                        on_lost(i, died(proc.exitcode))
                    else:
                        todo.appendleft(i)
                    continue
                busy[conn] = (proc, i)
            if not busy:
                return not todo
            ready = set(wait([*busy, *(proc.sentinel for proc, _ in busy.values())], timeout=_POLL))
            for conn, (proc, i) in list(busy.items()):
                if conn not in ready and proc.sentinel not in ready:
                    continue
                try:
                    reply = conn.recv()
                except (EOFError, OSError):  # the pipe closed: the worker is gone
                    del busy[conn]
                    _close(conn, proc)
                    on_lost(i, died(proc.exitcode))
                    continue
                del busy[conn]
                if proc.sentinel in ready:  # it answered, then exited: not given another task
                    _close(conn, proc)
                else:
                    idle.append((conn, proc))
                if reply[0] == "error":
                    raise reply[1] from RemoteError(reply[2])
                on_result(i, reply[1])
    finally:
        for conn, _proc in idle:
            try:
                conn.send(None)
            except OSError:
                pass
        for proc, _ in busy.values():  # an error in the parent: what still runs is not waited for
            proc.terminate()
        for conn, proc in [*idle, *((c, p) for c, (p, _) in busy.items())]:
            _close(conn, proc)


def _start(ctx, fn) -> tuple[Connection, Any]:
    """A new worker process serving ``fn`` and the parent's end of its pipe."""
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_serve, args=(child, fn), name="vtol-mj worker")
    proc.start()
    child.close()  # only the worker holds its end: its death closes the pipe
    return parent, proc


def _close(conn: Connection, proc) -> None:
    """Close the parent's end of a worker's pipe and reap the worker (it has stopped or is stopping)."""
    conn.close()
    proc.join()


@contextlib.contextmanager
def _quiet(name: str):
    """Hold logger ``name`` at CRITICAL while the block runs (its level back after)."""
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.CRITICAL)
    try:
        yield
    finally:
        logger.setLevel(level)


def _execute_dask(fn, tasks, address: str, workers: int, on_result, on_lost, stop) -> bool:
    from dask.distributed import Client, KilledWorker, LocalCluster, as_completed

    # Dask logs its cluster's life at INFO, a lost task at ERROR, to the root logger's handler (which absl
    # installs at dm_control's import): stderr is the study's own, which reports what went wrong itself.
    with _quiet("distributed"):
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
                i = index[f.key]
                try:
                    result = f.result()
                except KilledWorker as err:  # the scheduler tried it on allowed-failures + 1 workers: each died
                    on_lost(i, f"worker process died (on {err.allowed_failures + 1} Dask workers in turn)")
                else:
                    on_result(i, result)
                if stop():
                    client.cancel(futures)
                    return False
            return True
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
