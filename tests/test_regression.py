"""Clearance regression: every case of the project's suite flies without contact and keeps its recorded clearance.

The suite is ``tests/golden/clearance.toml`` (its cases, the 1 cm tolerance and why, the noisy sample paths
checked for safety only), its goldens ``tests/golden/clearance.json``; the cases fly through the pytest plugin's
``vtol_check`` fixture, the same code as ``vtol-mj check tests/golden/clearance.toml`` (which ``--record`` s them
again and prints old and new side by side; ``pytest tests/test_regression.py --vtol-record`` does too).
"""

from pathlib import Path

import pytest

from vtol_mj.pytest_plugin import suite_cases

SUITE = Path(__file__).resolve().parent / "golden" / "clearance.toml"


@pytest.mark.parametrize("name", suite_cases(SUITE))
def test_clearance_matches_golden(vtol_check, name):
    vtol_check(SUITE, name)
