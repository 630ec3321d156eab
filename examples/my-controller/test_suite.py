"""The suite as pytest tests (the vtol_check fixture of vtol-mj's pytest plugin), beside `vtol-mj check`:

pytest examples/my-controller                    # compare against suite.golden.json
pytest examples/my-controller --vtol-record      # re-record the goldens, old and new printed
"""

from pathlib import Path

import pytest

from vtol_mj.pytest_plugin import suite_cases

SUITE = Path(__file__).resolve().parent / "suite.toml"


@pytest.mark.parametrize("case", suite_cases(SUITE))
def test_clearance(vtol_check, case):
    vtol_check(SUITE, case, trust_code=True)  # the controller beside the scenarios is this repository's own code
