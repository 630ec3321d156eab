"""How the bench times, as benchmarking tools do (pyperf, hyperfine, Google Benchmark): every item once untimed
first (the warm-up), then the items in interleaved repetitions (A B C A B C ...: a drift of the machine hits
every item alike), a figure as the median across the repetitions with its spread beside it and as the best
(least) of them, a ratio taken within each repetition and as the ratio of the bests; the process optionally
pinned to one CPU, the machine's load noted."""

from __future__ import annotations

import os
import statistics
from collections.abc import Sequence
from typing import TypeVar

T = TypeVar("T")

#: The repetition number of the untimed warm-up runs (:func:`interleaved`).
WARMUP = -1
#: The bench's timed repetitions by default (``--repeat``), with ``--quick`` (True) and without.
REPEAT = {True: 5, False: 3}


def interleaved(items: Sequence[T], repeat: int, warmup: bool = True) -> list[tuple[int, T]]:
    """The run order as ``(repetition, item)``: each item once as :data:`WARMUP` (with ``warmup``), then
    ``repeat`` repetitions, each of every item in the given order (A B C A B C, not A A B B C C)."""
    first = [(WARMUP, item) for item in items] if warmup else []
    return first + [(r, item) for r in range(repeat) for item in items]


def spread(values: Sequence[float]) -> float | None:
    """The relative spread of ``values`` about their median ``m``: ``max_r |x_r - m| / m`` (0: they agree;
    0.1: every one within +-10 % of the median); None for no values or a median of 0."""
    if not values:
        return None
    m = statistics.median(values)
    return max(abs(x - m) for x in values) / abs(m) if m else None


def across(values: Sequence[float | None]) -> tuple[float | None, float | None]:
    """The median across repetitions and its :func:`spread` (None, None where any repetition has no value)."""
    if not values or any(v is None for v in values):
        return None, None
    known = [float(v) for v in values if v is not None]
    return statistics.median(known), spread(known)


def best(values: Sequence[float | None]) -> float | None:
    """The least of the repetitions' values (None where any has none): the repeatable cost of an item. A
    repetition is slowed by what else the machine does, never sped up (Python's ``timeit``: "higher values are
    typically not caused by variability in Python's speed, but by other processes interfering"), so on a
    machine whose speed moves within a repetition the least holds still where the median does not."""
    if not values or any(v is None for v in values):
        return None
    return min(float(v) for v in values if v is not None)


def ratios(numerators: Sequence[float | None], denominators: Sequence[float | None]) -> list[float | None]:
    """``a_r / b_r`` per repetition ``r`` (None where either is missing or ``b_r`` is 0)."""
    return [a / b if a is not None and b else None for a, b in zip(numerators, denominators, strict=True)]


def pin(cpu: int) -> list[int]:
    """Pin this process (and the processes it starts) to ``cpu``; the CPUs the kernel then allows it.

    Raises ValueError (one line) if ``cpu`` is not one this process may run on, or the system cannot pin.
    """
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError("--pin: this system cannot pin a process to a CPU (no sched_setaffinity)")
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise ValueError(f"--pin: CPU {cpu} is not one this process may run on ({', '.join(map(str, allowed))})")
    os.sched_setaffinity(0, {cpu})
    return sorted(os.sched_getaffinity(0))


def affinity() -> list[int] | None:
    """The CPUs this process may run on (None where the system does not say)."""
    return sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None


def load() -> list[float] | None:
    """The machine's load average over 1, 5 and 15 minutes (None where the system does not say)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None
