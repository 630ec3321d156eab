"""Bit-reproducibility: a run's numbers depend on the scenario, the seed and the package versions only."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vtol_mj.sim.metrics import is_timing

PAPER = Path(__file__).resolve().parents[1] / "scenarios" / "paper.toml"


def _summary(tmp_path: Path, name: str, **env: str) -> dict:
    # No wall-time budget: a sample cut short by a loaded machine would change the path.
    scenario = tmp_path / "paper.toml"
    scenario.write_text(PAPER.read_text().replace("[controller]\n", "[controller]\ntime_budget = inf\n"))
    cmd = [
        sys.executable,
        "-m",
        "vtol_mj.cli",
        "run",
        str(scenario),
        "--noise-var",
        "0.05",
        "--seed",
        "4",
        "--duration",
        "6",
        "--json",
        "--no-rrd",
        "--out",
        str(tmp_path / name),
    ]
    base = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    p = subprocess.run(cmd, capture_output=True, text=True, env={**base, **env, "MPLBACKEND": "Agg"}, timeout=600)
    assert p.returncode in (0, 1), p.stderr
    s = json.loads(p.stdout)
    return {k: v for k, v in s.items() if not is_timing(k)}


def test_every_loaded_blas_is_held_at_one_thread():
    """What the run below relies on, checked fast: every OpenBLAS the process has loaded (NumPy's, SciPy's
    and CasADi's builds, as /proc/self/maps lists them) is one that threadpoolctl finds and holds at one
    thread. threadpoolctl before 3.5 did not know NumPy 2's prefixed ``libscipy_openblas64_``, and no version
    knows CasADi's ``libcasadi-tp-openblas`` (two threads here) without :class:`CasadiOpenBLAS`."""
    import casadi
    import numpy  # noqa: F401
    from threadpoolctl import threadpool_info

    from vtol_mj.sim.threads import single_threaded

    with single_threaded():
        casadi.nlpsol("probe", "ipopt", {"x": casadi.SX.sym("x"), "f": 0})  # the plugin links CasADi's OpenBLAS
        maps = Path("/proc/self/maps").read_text().splitlines()
        held = {os.path.realpath(i["filepath"]): i["num_threads"] for i in threadpool_info()}
    loaded = {os.path.realpath(line.split()[-1]) for line in maps if "openblas" in line.rsplit("/", 1)[-1].lower()}
    assert any("casadi" in path for path in loaded) and all(held.get(path) == 1 for path in loaded), (loaded, held)


@pytest.mark.slow
def test_a_noisy_run_does_not_depend_on_thread_environment_variables(tmp_path):
    """The same noisy run with the thread pools' environment unset, at one thread and at four: identical
    summaries (every float to the bit), since the run holds every pool at one thread, setup included."""
    ref = _summary(tmp_path, "default")
    assert ref["fallbacks"] > 0 and ref["slack_steps"] > 0  # a run whose path the chain and slack shape
    assert _summary(tmp_path, "omp1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1") == ref
    assert _summary(tmp_path, "blas4", OPENBLAS_NUM_THREADS="4", OMP_NUM_THREADS="4") == ref
