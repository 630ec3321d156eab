"""vtol-mj: MuJoCo validation harness for MPC-CBF with dynamic feedback linearization."""

__version__ = "0.1.0"

from .runner import RunResult, run  # noqa: E402
from .scenario import Scenario, ScenarioError, load_scenario  # noqa: E402

__all__ = ["RunResult", "Scenario", "ScenarioError", "load_scenario", "run", "__version__"]
