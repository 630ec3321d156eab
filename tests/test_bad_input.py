"""Property-based bad input: random malformed scenarios and CLI arguments never give a traceback.

In process, every mutation of a valid scenario either validates or raises ``ScenarioError`` with
one line naming the file and a field; through the CLI, malformed files and arguments exit 2 with
one line on stderr and leave nothing under ``logs/``.
"""

import json
import math
import subprocess
import sys

import pytest
from conftest import BASE_SCENARIO
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vtol_mj.sim.scenario import Scenario, ScenarioError, from_dict

BASE = {
    **BASE_SCENARIO,
    "controller": {"gamma": 0.1, "horizon": 20, "dt": 0.05, "safety": "cbf", "solver": "rti"},
    "noise": {"variance": 0.0, "seed": 0},
    "physics": {"timestep": 0.002},
}
PATHS = [
    ("name",),
    ("duration",),
    ("start", "position"),
    ("start", "yaw"),
    ("goal", "position"),
    ("goal", "tolerance"),
    ("obstacles",),
    ("obstacles", 0, "center"),
    ("obstacles", 0, "radius"),
    ("controller", "gamma"),
    ("controller", "horizon"),
    ("controller", "dt"),
    ("controller", "safety"),
    ("controller", "solver"),
    ("controller", "q_chain"),
    ("controller", "acc_max"),
    ("noise", "variance"),
    ("noise", "seed"),
    ("physics", "timestep"),
    ("vehicle", "preset"),
    ("controller",),
    ("typo_key",),
    ("controller", "gama"),
]
VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**6), 10**6),
    st.text(max_size=8),
    st.floats(allow_nan=True, allow_infinity=True),
    st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), max_size=5),
    st.dictionaries(st.text(max_size=5), st.integers(), max_size=2),
)


def _mutated(path, value):
    data = json.loads(json.dumps(BASE))
    node = data
    for k in path[:-1]:
        node = node.setdefault(k, {}) if isinstance(k, str) else node[k]
    node[path[-1]] = value
    return data


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(st.sampled_from(PATHS), VALUES), min_size=1, max_size=3))
def test_any_mutation_validates_or_names_a_field(mutations):
    data = json.loads(json.dumps(BASE))
    for path, value in mutations:
        try:
            data = _mutated(path, value) if data == BASE else _apply(data, path, value)
        except (TypeError, IndexError, KeyError, AttributeError):
            continue  # the path no longer exists after an earlier mutation
    try:
        sc = from_dict(data, "m.toml")
    except ScenarioError as err:
        msg = str(err)
        assert msg.startswith("m.toml: ") and "\n" not in msg and len(msg) < 400
        return
    assert isinstance(sc, Scenario)
    assert math.isfinite(sc.duration) and sc.duration > 0 and 0 < sc.controller.gamma <= 1
    assert all(o.radius > 0 for o in sc.obstacles) and sc.controller.horizon >= 1 and sc.noise.variance >= 0


def _apply(data, path, value):
    node = data
    for k in path[:-1]:
        node = node.setdefault(k, {}) if isinstance(k, str) else node[k]
    node[path[-1]] = value
    return data


TOML_NOISE = st.text(
    alphabet=st.sampled_from(list("[]{}=\"'.,#\n -_0123456789abcdefnamedurationstartgoal")), max_size=80
)
ARGS = st.lists(
    st.sampled_from(
        [
            "--gamma",
            "--horizon",
            "--safety",
            "--solver",
            "--noise-var",
            "--seed",
            "--duration",
            "-1",
            "0",
            "nan",
            "inf",
            "x",
            "1e309",
            "cbf",
            "qcqp",
            "--bogus",
        ]
    ),
    max_size=4,
)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(text=TOML_NOISE, args=ARGS)
def test_cli_never_tracebacks_on_malformed_files_and_arguments(tmp_path_factory, text, args):
    d = tmp_path_factory.mktemp("bad")
    (d / "s.toml").write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "vtol_mj.cli", "run", "s.toml", *args, "--duration", "0.2"],
        cwd=d,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert "Traceback" not in r.stderr
    if r.returncode == 2:
        assert len(r.stderr.strip().splitlines()) == 1 and not (d / "logs").exists()
    else:  # the noise happened to be a valid scenario: it ran
        assert r.returncode in (0, 1)


def test_an_unknown_key_names_the_closest_and_keeps_the_line_short():
    # the controller section has 30 keys: the message names the close one and counts what it does not list
    data = {"name": "x", "duration": 1.0, "start": {"position": [0, 0, 0]}, "goal": {"position": [1, 0, 0]}}
    with pytest.raises(ScenarioError) as info:
        from_dict({**data, "controller": {"gamam": 0.1}}, "m.toml")
    message = str(info.value)
    assert message.startswith("m.toml: controller.gamam: unknown key; did you mean 'gamma'? (allowed: safety, solver,")
    assert message.endswith(" more)") and len(message) < 300, message
