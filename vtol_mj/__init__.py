"""vtol-mj: MuJoCo validation harness for MPC-CBF with dynamic feedback linearization.

Layers, each importing only from the ones above it in this list:

* :mod:`vtol_mj.model` — the math, pure: vehicle, state layouts, rigid-body dynamics, DFL,
  safety (``H``, the CBF and ED conditions), the MPC problem, the plan;
* :mod:`vtol_mj.control` — the controllers: the MPC backends, the checked fast path, the
  fallback chain, the baselines, the cascade, and the protocol for a user's controller;
* :mod:`vtol_mj.sim` — MuJoCo: scenario, scene, plant, the physics-rate loop, metrics, the run;
* :mod:`vtol_mj.io` — logs: MCAP channels, writer, reader, Rerun;
* :mod:`vtol_mj.studies` — report, bench, sweep, on one executor; :mod:`vtol_mj.cli` on top.
"""

__version__ = "0.1.0"

__all__ = [
    "Context",
    "Controller",
    "Observation",
    "Outcome",
    "RunResult",
    "Scenario",
    "ScenarioError",
    "Summary",
    "__version__",
    "build",
    "load_scenario",
    "run",
]

_LAZY = {
    "RunResult": "sim.runner",
    "run": "sim.runner",
    "build": "sim.build",
    "Scenario": "sim.scenario",
    "ScenarioError": "sim.scenario",
    "load_scenario": "sim.scenario",
    "Summary": "sim.metrics",
    "Outcome": "sim.metrics",
    "Observation": "control.protocol",
    "Context": "control.protocol",
    "Controller": "control.protocol",
}


def __getattr__(name):
    """Import the heavy modules (MuJoCo, CasADi, the QP libraries) only when the API is used."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
