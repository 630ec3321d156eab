import numpy as np
import pytest

from vtol_mj.model.dfl import DFL
from vtol_mj.sim.build import vehicle_for_preset
from vtol_mj.sim.vehicles import PRESETS


@pytest.fixture(scope="session", params=sorted(PRESETS))
def vehicle(request):
    """Each preset's vehicle as identified from its compiled model."""
    return vehicle_for_preset(request.param)


@pytest.fixture(scope="session")
def dfls():
    return {name: DFL(vehicle_for_preset(name)) for name in PRESETS}


def random_xbar(rng: np.random.Generator, vehicle, n: int) -> np.ndarray:
    """Random extended states away from the singularities (thrust > 0, |phi|, |theta| < 1.2)."""
    xb = np.zeros((n, 14))
    xb[:, 0:3] = rng.uniform(-5, 5, (n, 3))
    xb[:, 3:5] = rng.uniform(-1.2, 1.2, (n, 2))
    xb[:, 5] = rng.uniform(-np.pi, np.pi, n)
    xb[:, 6:9] = rng.normal(0, 2, (n, 3))
    xb[:, 9] = vehicle.hover_thrust * rng.uniform(0.3, 2.5, n)
    xb[:, 10] = rng.normal(0, 5, n)
    xb[:, 11:14] = rng.normal(0, 1.5, (n, 3))
    return xb


#: A minimal valid scenario (the paper's geometry, 5 s) as a dict, for tests that vary one field.
BASE_SCENARIO = {
    "name": "t",
    "duration": 5.0,
    "start": {"position": [7, 7, 0]},
    "goal": {"position": [0, 0, 0]},
    "obstacles": [{"center": [3.5, 3.5, 0], "radius": 1.0}],
}
