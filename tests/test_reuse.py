"""A campaign's runs reuse what does not depend on the seed (:func:`vtol_mj.sim.build.scene_for`): a run on a reused
scene flies bit for bit the run on a freshly composed one, whatever the runs before it did to their own plants."""

import math
from pathlib import Path

import numpy as np

import vtol_mj
from vtol_mj.sim import build
from vtol_mj.sim.metrics import is_timing
from vtol_mj.sim.scenario import from_dict, load_scenario, set_field
from vtol_mj.sim.trace import TIMING_ARRAYS

ROOT = Path(__file__).resolve().parents[1]


def _with(sc, **fields):
    """``sc`` with the dotted fields set."""
    data = sc.model_dump(mode="python")
    for dotted, value in fields.items():
        set_field(data, dotted.replace("__", "."), value)
    return from_dict(data, "test", sc.source_text, sc.source_dir)


def _flown(sc):
    """A run's summary (timing left out) and every trace array but the timings."""
    result = vtol_mj.run(sc)
    summary = {k: v for k, v in result.summary.as_dict().items() if not is_timing(k)}
    arrays = {k: v for k, v in vars(result.trace).items() if k not in TIMING_ARRAYS}
    return summary, arrays


def _same(a, b):
    (sa, ta), (sb, tb) = a, b
    assert sa == sb
    for name, value in ta.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f":
            assert np.array_equal(value, tb[name], equal_nan=True), name
        else:
            assert list(np.ravel(value)) == list(np.ravel(tb[name])), name


def test_a_reused_scene_flies_the_fresh_scenes_run_bit_for_bit(monkeypatch):
    composed = []
    compose = build.compose
    monkeypatch.setattr(build, "compose", lambda *a, **k: composed.append(1) or compose(*a, **k))
    monkeypatch.setattr(build, "_scenes", {})
    base = load_scenario(ROOT / "scenarios" / "paper-robust.toml")
    # No wall-time budget: a sample cut short by a loaded machine would change the path.
    sc = _with(base, duration=1.5, controller__time_budget=math.inf)
    fresh = _flown(sc)
    # A run between them that changes its own plant (20 % heavier, 30 % more inertia) and flies another seed.
    other = _with(sc, noise__seed=5, disturbance__mass_error_percent=20.0, disturbance__inertia_error_percent=30.0)
    _flown(other)
    reused = _flown(sc)
    assert len(composed) == 1  # the later runs reused the first one's scene
    _same(fresh, reused)


def test_a_user_vehicle_file_is_composed_anew(monkeypatch):
    """A vehicle file may change between two runs of one process: its scene is never kept."""
    composed = []
    compose = build.compose
    monkeypatch.setattr(build, "compose", lambda *a, **k: composed.append(1) or compose(*a, **k))
    sc = _with(load_scenario(ROOT / "scenarios" / "paper.toml"), vehicle__preset=None,
               vehicle__mjcf=str(ROOT / "tests" / "data" / "menagerie_style.xml"))  # fmt: skip
    build.scene_for(sc)
    build.scene_for(sc)
    assert len(composed) == 2
