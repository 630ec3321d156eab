"""Scenario validation: the shipped files load, bad input is one line naming the field."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import BASE_SCENARIO

from vtol_mj.sim.scenario import ScenarioError, from_dict, load_scenario, with_overrides

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))
BASE = BASE_SCENARIO


def _with(path, value):
    data = json.loads(json.dumps(BASE))
    *keys, last = path
    node = data
    for k in keys:
        node = node.setdefault(k, {}) if isinstance(k, str) else node[k]
    if value is _DELETE:
        del node[last]
    else:
        node[last] = value
    return data


_DELETE = object()


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.name)
def test_shipped_scenarios_load(path):
    sc = load_scenario(path)
    assert sc.source_text == path.read_text()
    assert sc.substeps * sc.physics.timestep == pytest.approx(sc.controller.dt)


def test_paper_scenario_is_the_papers_task():
    sc = load_scenario(ROOT / "scenarios" / "paper.toml")
    assert sc.start.position == (7.0, 7.0, 0.0) and sc.goal.position == (0.0, 0.0, 0.0)
    assert sc.controller.safety == "cbf" and sc.controller.dt == 0.05
    assert load_scenario(ROOT / "scenarios" / "paper-ed.toml").controller.safety == "ed"


@pytest.mark.parametrize(
    "path, value, expected",
    [
        (("duration",), -1.0, "duration"),
        (("duration",), float("nan"), "duration"),
        (("controller", "gamma"), 0.0, "controller.gamma"),
        (("controller", "gamma"), 1.5, "controller.gamma"),
        (("controller", "horizon"), 0, "controller.horizon"),
        (("controller", "safety"), "cbff", "controller.safety"),
        (("controller", "dt"), 0.051, "controller.dt"),
        (("noise", "variance"), -0.1, "noise.variance"),
        (("controller", "max_slack"), 0.0, "controller.max_slack"),
        (("controller", "tightening"), "chance", "controller.tightening"),
        (("controller", "tightening"), "covariance", "controller.tightening: 'covariance' tightens by the Kalman"),
        (("controller", "risk"), 0.0, "controller.risk"),
        (("controller", "max_slack"), float("nan"), "controller.max_slack"),
        (("obstacles", 0, "radius"), 0.0, "obstacles.0.radius"),
        (("obstacles", 0, "center"), [1, 2], "obstacles.0.center"),
        (("start", "position"), [3.5, 3.5, 0.2], "start.position lies inside obstacles.0"),
        (("vehicle",), {"preset": "x"}, "vehicle.preset"),
        (("controler",), {}, "did you mean 'controller'"),
        (("controller", "gama"), 0.2, "did you mean 'gamma'"),
        (("start", "position"), _DELETE, "start.position: required"),
    ],
)
def test_bad_fields_are_named(path, value, expected):
    with pytest.raises(ScenarioError, match=None) as info:
        from_dict(_with(path, value), "f.toml")
    message = str(info.value)
    assert message.startswith("f.toml: ") and "\n" not in message
    assert expected in message


def test_overrides_are_validated():
    sc = from_dict(BASE)
    assert with_overrides(sc, gamma=0.3, horizon=10).controller.horizon == 10
    with pytest.raises(ScenarioError, match="controller.gamma"):
        with_overrides(sc, gamma=0.0)


def _cli(*args, cwd):
    return subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", *args], cwd=cwd, capture_output=True, text=True, timeout=300
    )


@pytest.mark.parametrize(
    "text, args",
    [
        (
            "name = 'x'\nduration = 1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [1, 0, 0]\n"
            "[controller]\nhorizon = -3\n",
            [],
        ),
        ("name = 'x'\nduration = \n", []),
        ("name = 'x'\nduration = 1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [1, 0, 0]\n", ["--gamma", "0"]),
        ("name = 'x'\nduration = 1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [1, 0, 0]\n", ["--horizon", "x"]),
        (
            "name = 'x'\nduration = 1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [5, 0, 0]\n"
            "[[obstacles]]\ncenter = [1.1, 0, 0]\nradius = 1.0\n",
            [],
        ),
        (
            "name = 'x'\nduration = 1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [1, 0, 0]\n"
            "[controller]\ntightening = 'covariance'\n",
            [],
        ),
    ],
)
def test_cli_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, text, args):
    (tmp_path / "s.toml").write_text(text)
    r = _cli("run", "s.toml", *args, cwd=tmp_path)
    assert r.returncode == 2
    assert r.stdout == "" and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr
    assert not (tmp_path / "logs").exists()


def test_cli_missing_file(tmp_path):
    r = _cli("run", "missing.toml", cwd=tmp_path)
    assert r.returncode == 2 and "missing.toml: cannot read" in r.stderr
