"""One thread for every threaded numerical library during a run, setup included.

A run's numbers must depend only on its scenario, seed and package versions. OpenBLAS splits a
matrix product differently for different thread counts, and the edge tiles of each split are
summed in another order: the condensed MPC matrices (and SciPy's DARE) then differ in the last
bit, which a noisy closed loop amplifies into another sample path (measured on a 2-core AMD EPYC:
min clearance 1.143 m with two BLAS threads, 0.981 m with ``OMP_NUM_THREADS=1``). So every
thread pool that :mod:`threadpoolctl` finds — NumPy's, SciPy's and CasADi's OpenBLAS (the last
registered here: :class:`CasadiOpenBLAS`), OpenMP — is held at one thread for the whole run;
the loop's matrices are small, and more threads never helped it.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from typing import Any

from threadpoolctl import OpenBLASController, register, threadpool_info, threadpool_limits


class CasadiOpenBLAS(OpenBLASController):
    """CasADi's own OpenBLAS (``libcasadi-tp-openblas``, loaded with its IPOPT plugin for MUMPS): threaded,
    under a name that threadpoolctl does not know by itself."""

    filename_prefixes = ("libcasadi-tp-openblas",)


register(CasadiOpenBLAS)


@contextmanager
def single_threaded() -> Iterator[None]:
    """Hold every loaded thread pool at one thread; SciPy's and CasADi's OpenBLAS are loaded first, so
    that the limit covers the linear algebra of the setup too. Re-enter after loading more libraries."""
    import scipy.linalg  # noqa: F401 - loads SciPy's OpenBLAS before the limit is applied

    _load_casadi_openblas()
    with threadpool_limits(limits=1):
        yield


@cache
def _load_casadi_openblas() -> None:
    """Load CasADi's OpenBLAS now (the IPOPT plugin later links the same library, already loaded); a
    CasADi build without it has nothing to hold."""
    import casadi

    path = os.path.join(os.path.dirname(casadi.__file__), "libcasadi-tp-openblas.so.0")  # its soname
    if os.path.exists(path):
        ctypes.CDLL(path)


def thread_settings() -> list[dict[str, Any]]:
    """The loaded thread pools as (library, API, threads), for the run's metadata."""
    return [
        {"library": i["filepath"].rsplit("/", 1)[-1], "api": i["internal_api"], "threads": i["num_threads"]}
        for i in threadpool_info()
    ]
