"""vtol-mj's pytest plugin: a clearance regression suite's cases as a user's own tests.

Installed with the package (the entry point ``vtol_mj`` of the ``pytest11`` group), so every pytest run in an
environment holding vtol-mj loads it; it imports nothing of vtol-mj's until a test asks for it (no MuJoCo, no
CasADi at load) and changes no other test: it adds

* the fixture ``vtol_check``: ``vtol_check(SUITE, CASE, trust_code=False)`` flies one case of a suite file in this
  process, through the same task and the same rules as ``vtol-mj check`` (:mod:`vtol_mj.studies.check`), and
  fails the test with the case's line (the number that failed, its golden, the run's log under the test's
  ``tmp_path``, kept only for a case that failed); it returns the judged :class:`vtol_mj.studies.check.Result`;
* :func:`suite_cases`: a suite's case names for ``pytest.mark.parametrize``, the slow ones marked ``slow``;
* ``--vtol-record``: the cases fly and record their goldens instead of being compared (old against new printed
  at the end); a run that collided, aborted, had a controller error or could not fly is not recorded (the test
  fails, naming why) unless ``--vtol-record-failures`` is given too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

_RECORDED = pytest.StashKey[list]()


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("vtol-mj", "vtol-mj clearance regression (the vtol_check fixture)")
    group.addoption("--vtol-record", action="store_true", dest="vtol_record", default=False,
                    help="record the goldens of the vtol_check cases instead of comparing them")  # fmt: skip
    group.addoption("--vtol-record-failures", action="store_true", dest="vtol_record_failures", default=False,
                    help="with --vtol-record: also record a run that collided, aborted or had a controller "
                         "error")  # fmt: skip


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "slow: long closed-loop runs (deselect with -m 'not slow')")
    config.stash[_RECORDED] = []


def suite_cases(suite: str | Path) -> list[Any]:
    """The cases of the suite file ``suite`` as ``pytest.param`` s (each its name, ``id`` the name, the slow ones
    marked ``slow``), for ``@pytest.mark.parametrize("case", suite_cases(SUITE))``. Reads only the suite file."""
    from .studies.check import load_suite

    return [pytest.param(c.name, id=c.name, marks=[pytest.mark.slow] if c.slow else [])
            for c in load_suite(suite, scenarios=False).cases]  # fmt: skip


@pytest.fixture
def vtol_check(request: pytest.FixtureRequest, tmp_path: Path):
    """``vtol_check(SUITE, CASE, trust_code=False)``: fly the case ``CASE`` of the suite file ``SUITE`` and assert
    it holds (or, with ``--vtol-record``, record its golden). ``trust_code``: import a controller module beside
    the case's scenario (``--trust-code``)."""

    def check(suite: str | Path, case: str, *, trust_code: bool = False):
        from .sim.scenario import ScenarioError
        from .studies import check as ch

        try:
            loaded = ch.load_suite(suite) if not trust_code else _trusted(lambda: ch.load_suite(suite))
            chosen = [c for c in loaded.cases if c.name == case]
            if not chosen:
                raise ScenarioError(f"{suite}: no case {case!r} (cases: {', '.join(c.name for c in loaded.cases)})")
            goldens = ch.load_goldens(loaded.goldens)
        except ScenarioError as err:
            pytest.fail(f"vtol-mj: {err}", pytrace=False)
        (c,) = chosen
        logs = tmp_path / "vtol-mj"
        rows = ch.fly_here(c, logs) if not trust_code else _trusted(lambda: ch.fly_here(c, logs))
        if request.config.getoption("vtol_record"):
            return _record(request.config, ch, loaded, c, rows, logs)
        result = ch.judge(c, rows, goldens.get(c.name))
        result.logs = ch.logs_of(c, rows, logs)
        if not result.passed:
            pytest.fail(result.line(), pytrace=False)
        import shutil

        shutil.rmtree(logs, ignore_errors=True)  # a passing case's log is not kept (as vtol-mj check)
        result.logs = []
        return result

    return check


def _trusted(fn):
    """``fn()`` with ``VTOL_MJ_TRUST_CODE=1`` (as ``--trust-code`` sets it), the environment restored after."""
    from .control.registry import TRUST_ENV

    with pytest.MonkeyPatch.context() as mp:
        mp.setenv(TRUST_ENV, "1")
        return fn()


def _record(config: pytest.Config, ch, suite, case, rows: list[dict[str, Any]], logs: Path):
    why = ch.refusal(case, rows)
    if why and not config.getoption("vtol_record_failures"):
        log = ch.logs_of(case, rows, logs)
        pytest.fail(f"NOT RECORDED {case.name}  {why}: --vtol-record-failures records it"
                    + (f"; log: {log[0]}" if log else ""), pytrace=False)  # fmt: skip
    new = ch.measure(case, rows)
    old = ch.record_one(suite.goldens, case.name, new, [c.name for c in suite.cases])
    config.stash[_RECORDED] += [f"RECORDED {case.name} into {suite.goldens}", *ch.side_by_side(case, old, new)]
    return new


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    lines = config.stash.get(_RECORDED, [])
    if lines:
        terminalreporter.section("vtol-mj goldens recorded (old, new, change)")
        for line in lines:
            terminalreporter.write_line(line)
