"""vtol-mj: MuJoCo validation harness for MPC-CBF with dynamic feedback linearization."""

__version__ = "0.1.0"

__all__ = ["RunResult", "Scenario", "ScenarioError", "load_scenario", "run", "__version__"]

_LAZY = {"RunResult": "runner", "run": "runner", "Scenario": "scenario", "ScenarioError": "scenario",
         "load_scenario": "scenario"}


def __getattr__(name):
    """Import the heavy modules (MuJoCo, CasADi, OSQP) only when the API is used."""
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
