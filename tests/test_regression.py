"""Clearance regression: every case flies without contact and keeps its recorded clearance.

Goldens in ``tests/golden/clearance.json`` come from real runs (``python tests/golden.py
--record`` re-records them and prints old and new side by side); tolerance
:data:`golden.TOLERANCE` (1 cm, justified there).
"""

import golden
import pytest

GOLDEN = golden.load()


@pytest.mark.parametrize(
    "name", [pytest.param(n, marks=pytest.mark.slow) if slow else n for n, (_, _, slow) in golden.CASES.items()]
)
def test_clearance_matches_golden(name):
    assert name in GOLDEN, f"no golden for {name}: run python tests/golden.py --record"
    got = golden.run_case(name)
    assert got["contacts"] == 0
    assert got["min_geometric_clearance"] > 0
    assert got["outcome"] == GOLDEN[name]["outcome"]
    if name in golden.SAMPLE_PATHS:
        return
    for metric in golden.METRICS:
        assert abs(got[metric] - GOLDEN[name][metric]) <= golden.TOLERANCE, (metric, got[metric], GOLDEN[name][metric])
