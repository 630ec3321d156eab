"""One executor for every study: tasks on a local pool of worker processes, or on a Dask cluster.

Results come back in completion order through ``on_result(index, result)``. A local worker runs one
task at a time, handed to it over its own pipe with the next one sent ahead (so that it never waits
for the parent between two), and the parent knows which task each worker runs: a worker that dies
(``os._exit``, a segfault, SIGKILL, the OOM killer) costs only the task it was running, reported
through ``on_lost(index, reason)``, and the tasks after it go to a fresh worker (a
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


def _serve(conn: Connection, fn: Callable[..., Any], stopped: Any) -> None:
    """A worker: ``fn(*task)`` for each task received on ``conn`` (None: stop), answered with
    ``("ok", result)`` or ``("error", exception, traceback)``; a task received after the study's
    ``stopped`` event was set is not run: ``("skipped",)``. ``SystemExit`` ends the process (a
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
        if stopped.is_set():
            conn.send(("skipped",))
            continue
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


#: Tasks a local worker holds at once: the one it runs and the next, sent ahead so that it never waits
#: for the parent between two tasks.
IN_FLIGHT = 2


class _Worker:
    """A local worker process, the parent's end of its pipe, and the tasks sent to it in order (the first
    is the one it runs)."""

    def __init__(self, ctx, fn, stopped):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_serve, args=(child, fn, stopped), name="vtol-mj worker")
        self.proc.start()
        child.close()  # only the worker holds its end: its death closes the pipe
        self.tasks: deque[int] = deque()
        self.answered = 0  # tasks it has answered

    def close(self) -> None:
        """Close the parent's end of the pipe and reap the worker (it has stopped or is stopping)."""
        self.conn.close()
        self.proc.join()


def _execute_local(fn, tasks: Sequence[tuple], workers: int, on_result, on_lost, stop) -> bool:
    """:func:`execute` on local worker processes, started as needed, each holding up to :data:`IN_FLIGHT`
    tasks. Once ``stop()`` is true a worker runs no task it had not begun: it answers ``skipped``."""
    ctx = multiprocessing.get_context()
    stopped = ctx.Event()
    todo = deque(range(len(tasks)))
    pool: list[_Worker] = []

    def send(w: _Worker) -> bool:
        """Send the next task to ``w``; False if ``w`` is gone (the task back in ``todo``, or charged to a worker
        that never answered: one dying at its start cannot respawn without end)."""
        i = todo.popleft()
        try:
            w.conn.send(tasks[i])
        except OSError:
            pool.remove(w)
            w.close()
            if w.answered == 0 and not w.tasks:
                on_lost(i, died(w.proc.exitcode))
            else:
                todo.appendleft(i)
                lose(w)
            return False
        w.tasks.append(i)
        return True

    def lose(w: _Worker) -> None:
        """``w`` is gone: the task it ran is lost, those sent after it go back to ``todo``, not run."""
        if w.tasks:
            on_lost(w.tasks.popleft(), died(w.proc.exitcode))
        todo.extendleft(reversed(w.tasks))
        w.tasks.clear()

    try:
        while True:
            if not stopped.is_set() and stop():
                stopped.set()
            while todo and not stopped.is_set():
                # an idle worker first, then a new one, then a second task ahead while enough are left
                idle = [w for w in pool if not w.tasks]
                if idle:
                    send(idle[0])
                elif len(pool) < workers:
                    pool.append(_Worker(ctx, fn, stopped))
                    send(pool[-1])
                else:
                    ahead = [w for w in pool if len(w.tasks) < IN_FLIGHT]
                    if not ahead or len(todo) < len(pool):
                        break
                    send(ahead[0])
            busy = [w for w in pool if w.tasks]
            if not busy:
                return not todo
            ready = set(wait([x for w in busy for x in (w.conn, w.proc.sentinel)], timeout=_POLL))
            for w in busy:
                gone = w.proc.sentinel in ready
                if w.conn not in ready and not gone:
                    continue
                while w.tasks:
                    try:
                        if not w.conn.poll():
                            break
                        reply = w.conn.recv()
                    except (EOFError, OSError):  # the pipe closed: the worker is gone
                        gone = True
                        break
                    i = w.tasks.popleft()
                    w.answered += 1
                    if reply[0] == "skipped":
                        todo.appendleft(i)
                    elif reply[0] == "error":
                        raise reply[1] from RemoteError(reply[2])
                    else:
                        on_result(i, reply[1])
                if gone:  # what it answered is kept; the task it ran is lost
                    pool.remove(w)
                    w.close()
                    lose(w)
    finally:
        for w in pool:
            if w.tasks:  # an error in the parent: what still runs is not waited for
                w.proc.terminate()
            else:
                try:
                    w.conn.send(None)
                except OSError:
                    pass
        for w in pool:
            w.close()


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
