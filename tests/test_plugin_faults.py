"""A user's controller that fails, and code a scenario or a log names: what the harness does with each.

A plug-in that raises, exits or returns what is not its input is never flown into an obstacle (the fallback chain
flies only what it has checked clear, a stop included), the run ends ``controller_error`` naming the first failure
on one line (the traceback in the log), and the CLI exits 1. A module beside a scenario runs only with
``--trust-code``; a log's scenario is read without importing anything it names."""

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import vtol_mj
from vtol_mj.control.fallback import FallbackChain
from vtol_mj.control.registry import UserChain
from vtol_mj.io.reader import read_log, summary_from_log
from vtol_mj.model.state import goal_state
from vtol_mj.sim.runner import STALLED_SAMPLES
from vtol_mj.sim.scenario import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "scenarios" / "paper.toml"

PLUGINS = textwrap.dedent('''
    import sys

    import numpy as np


    class Base:
        output = "v"

        def __init__(self, context):
            self.K = context.problem.K


    class Raises(Base):
        def __call__(self, obs):
            raise ValueError("boom")


    class Exits(Base):
        def __call__(self, obs):
            sys.exit(3)


    class ReturnsNone(Base):
        def __call__(self, obs):
            return None


    class ReturnsText(Base):
        def __call__(self, obs):
            return "v"


    class ReturnsShort(Base):
        def __call__(self, obs):
            return np.zeros(3)


    class ReturnsNan(Base):
        def __call__(self, obs):
            return np.full(4, np.nan)


    class Sometimes(Base):
        """Raises at every fourth sample, else the LQR law to the goal."""

        def __call__(self, obs):
            if int(round(obs.t / 0.05)) % 4 == 3:
                raise RuntimeError("every fourth sample")
            return -self.K @ (obs.z - obs.z_ref)


    from waypoint_lqr import WaypointLqr  # beside this file too: a plug-in's own imports resolve there


    class WaypointThenRaises(WaypointLqr):
        """The example's waypoint LQR (it passes beside the sphere) for half a second, then raises at every sample."""

        def __call__(self, obs):
            if obs.t >= 0.5:
                raise ValueError("lost")
            return super().__call__(obs)


    class BrokenInit:
        output = "v"

        def __init__(self, context):
            raise RuntimeError("cannot build")


    class DirectNone:
        output = "u"

        def __init__(self, context):
            pass

        def __call__(self, obs):
            return None
''')


def _cli(*args, cwd, env=None):
    return subprocess.run([sys.executable, "-m", "vtol_mj", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=600, env=env)  # fmt: skip


@pytest.fixture
def project(tmp_path):
    """The paper's scenario with the plug-ins beside it."""
    (tmp_path / "paper.toml").write_text(PAPER.read_text())
    (tmp_path / "plugins.py").write_text(PLUGINS)
    (tmp_path / "waypoint_lqr.py").write_text((ROOT / "scenarios" / "waypoint_lqr.py").read_text())
    return tmp_path


def _scenario(project: Path, solver: str, **overrides):
    return vtol_mj.sim.scenario.with_overrides(load_scenario(project / "paper.toml"), solver=solver, **overrides)


def test_a_controller_that_fails_from_the_start_is_named_stopped_and_logged(project):
    """Raising at every sample (the probe's case: its samples were flown by the fallback chain, through the
    sphere): no plan of its own in its first 10 samples stops the run, which names the error."""
    r = _cli("run", "paper.toml", "--solver", "plugins:Raises", "--trust-code", "--no-rrd", "--out", "out",
             "--json", cwd=project)  # fmt: skip
    assert r.returncode == 1
    s = json.loads(r.stdout)
    assert s["outcome"] == "controller_error" and s["controller_errors"] == s["samples"] == STALLED_SAMPLES
    assert "raised ValueError: boom (plugins.py:" in s["reason"] and "at 10 of 10 samples" in s["reason"]
    assert "no plan of the controller's own in its first 10 samples" in s["reason"]
    line = [x for x in r.stderr.splitlines() if x.startswith("vtol-mj:")]
    assert len(line) == 1 and "ValueError: boom" in line[0] and "out/run.mcap" in line[0]
    assert s["contacts"] == 0 and s["fallback_reasons"]["controller error"] == 10
    log = read_log(project / "out" / "run.mcap")
    assert "Traceback" in log.trace.traceback[0] and 'raise ValueError("boom")' in log.trace.traceback[0]
    assert not any(log.trace.traceback[1:])  # the same error's traceback once
    assert summary_from_log(log).as_dict()["reason"] == s["reason"]


def test_a_controller_that_fails_in_flight_is_braked_clear_of_the_obstacle(project):
    """The example's waypoint controller raising from t = 0.5 s on: the old chain's one-sample check flew its
    LQR link through the sphere (256 contact steps, -0.028 m, measured); now only what is checked clear, with a
    way to stop, is flown: no contact."""
    s = vtol_mj.run(_scenario(project, "plugins:WaypointThenRaises"), trust_code=True).summary
    assert s.outcome == "controller_error" and s.controller_errors == s.samples - 10
    assert "first at t = 0.500 s: raised ValueError: lost" in s.reason
    assert s.contacts == 0 and s.min_geometric_clearance > 0.05
    assert s.fallback_kinds["hover"] > 0


def test_a_failing_controller_among_moving_obstacles_is_replanned_around_them(project):
    """A sphere crossing at 1 m/s, an LQR to the goal that raises from t = 0.5 s on: braking and holding, the chain's
    links among static obstacles, are struck by a sphere that comes on (85 contact steps, -0.023 m, measured before
    the link); the chain's replan link (the fast path's plan of each sample) flies around it to the goal. The outcome
    still names the controller's failure."""
    (project / "boom.py").write_text(textwrap.dedent("""
        class Boom:
            output = "v"

            def __init__(self, context):
                self.problem = context.problem

            def __call__(self, obs):
                if obs.t >= 0.5:
                    raise ValueError("boom")
                return self.problem.terminal_law(obs.z, obs.z_ref)
        """))  # fmt: skip
    (project / "crossing.toml").write_text((ROOT / "scenarios" / "moving-crossing.toml").read_text())
    sc = vtol_mj.sim.scenario.with_overrides(load_scenario(project / "crossing.toml"), solver="boom:Boom")
    s = vtol_mj.run(sc, trust_code=True).summary
    assert s.outcome == "controller_error" and "raised ValueError: boom" in s.reason and "collided" not in s.reason
    assert s.contacts == 0 and s.min_geometric_clearance > 0.3
    assert s.fallback_kinds["replan"] == s.controller_errors == s.samples - 10 and s.fallback_kinds["hover"] == 0
    assert s.final_position_error < 0.05


def test_a_failing_controller_that_collided_says_so(project):
    """A controller that flies straight at the sphere (its inputs are finite: they are flown) and raises once
    inside it: the outcome names the controller's failure, the reason also the collision (it named only the
    failure)."""
    (project / "ram.py").write_text(textwrap.dedent("""
        import numpy as np
        from vtol_mj.model.state import goal_state

        class Ram:
            output = "v"

            def __init__(self, context):
                self.problem, self.target = context.problem, goal_state(context.obstacles.centers[0], 0.0)

            def __call__(self, obs):
                if obs.t >= 4.0:
                    raise ValueError("rammed")
                return np.clip(-self.problem.K @ (obs.z - self.target), self.problem.v_min, self.problem.v_max)
        """))  # fmt: skip
    s = vtol_mj.run(_scenario(project, "ram:Ram"), duration=6.0, trust_code=True).summary
    assert s.outcome == "controller_error" and s.contacts > 0
    assert f"; collided ({s.contacts} contact steps, geometric clearance {s.min_geometric_clearance:.3f} m)" in s.reason


@pytest.mark.parametrize(
    "what, named",
    [("None", "returned None instead of 4 numbers"), ("Text", "returned a str instead of 4 numbers"),
     ("Short", "returned shape (3,) instead of 4 numbers"), ("Nan", "returned non-finite numbers [nan nan nan nan]")],
)  # fmt: skip
def test_an_output_that_is_not_an_input_is_counted_and_named(project, what, named):
    s = vtol_mj.run(_scenario(project, f"plugins:Returns{what}", duration=1.0), trust_code=True).summary
    assert s.outcome == "controller_error" and s.controller_errors == s.samples == STALLED_SAMPLES
    assert named in s.reason and s.contacts == 0


def test_an_occasional_failure_is_counted_and_the_run_still_reaches(project):
    """The plug-in (the LQR law to the goal) fails at every fourth sample, in the open: the chain flies those."""
    data = load_scenario(project / "paper.toml").model_dump(mode="json")
    data["obstacles"], data["controller"]["solver"] = [], "plugins:Sometimes"
    sc = vtol_mj.sim.scenario.from_dict(data, source_dir=str(project))
    s = vtol_mj.run(sc, trust_code=True).summary
    assert s.outcome == "controller_error" and 0 < s.controller_errors < s.samples
    assert s.contacts == 0 and s.final_position_error < 0.05  # the LQR law got there between the failures
    assert "RuntimeError: every fourth sample" in s.reason


def test_sys_exit_in_the_controller_is_an_error_of_the_run_not_the_process(project):
    r = _cli("run", "paper.toml", "--solver", "plugins:Exits", "--trust-code", "--no-rrd", "--duration", "0.5",
             "--out", "out", cwd=project)  # fmt: skip
    assert r.returncode == 1, r.stderr
    s = json.loads((project / "out" / "summary.json").read_text())
    assert s["outcome"] == "controller_error" and "raised SystemExit: 3" in s["reason"]


def test_a_constructor_that_raises_is_one_line_and_leaves_nothing(project):
    r = _cli("run", "paper.toml", "--solver", "plugins:BrokenInit", "--trust-code", "--out", "out", cwd=project)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "Traceback" not in r.stderr
    assert "BrokenInit(context), raised RuntimeError: cannot build (plugins.py:" in lines[0]
    assert sorted(p.name for p in project.iterdir() if p.name != "__pycache__") == [
        "paper.toml",
        "plugins.py",
        "waypoint_lqr.py",
    ]  # no out/, no out.partial-*


def test_a_direct_controller_that_fails_stops_the_run(project):
    """A "u" controller has no fallback to fly: its first failure ends the run, named."""
    s = vtol_mj.run(_scenario(project, "plugins:DirectNone"), trust_code=True).summary
    assert s.outcome == "controller_error" and s.samples == 1 and s.physics_steps == 0
    assert "returned None" in s.reason and 'a "u" controller has no fallback' in s.reason


def test_the_chain_checks_a_one_sample_controller_over_the_horizon_and_its_stop():
    """A user's "v" controller plans one sample; its fallback is checked over the scenario's horizon, and with the
    stop after the first sample: heading at the sphere, the LQR law towards the goal beyond it is not flown."""
    from test_mpc import problem

    pr = problem()

    class Failing:
        output = "v"

        def __call__(self, obs):
            raise ValueError("no")

    chain = FallbackChain(UserChain(Failing(), pr))
    assert chain.N == 1 and chain.check_horizon == pr.horizon
    z0 = goal_state([5.6, 5.6, 0.0], 0.0)
    z0[[1, 5]] = -1.0  # towards the sphere at (3.5, 3.5), 1.6 m from its constrained surface
    chain.mpc.obs = None
    origin = goal_state([0, 0, 0], 0.0)
    plan = chain.solve(z0, origin, origin[[0, 4, 8]])
    assert plan.rejected == "controller error" and plan.fallback == "hover" and len(plan.v) == 1
    one_step = FallbackChain(UserChain(Failing(), pr))
    one_step.check_horizon = 1  # the old check: one sample ahead, no stop
    one_step.safe = lambda z, spheres=None: bool(
        np.all(np.linalg.norm(z[:, [0, 4, 8]] - [3.5, 3.5, 0], axis=1) >= 1.42)
    )
    assert one_step.solve(z0, origin, origin[[0, 4, 8]]).fallback == "lqr"  # what flew into the sphere


def test_code_beside_a_scenario_runs_only_when_trusted(tmp_path):
    (tmp_path / "paper.toml").write_text(PAPER.read_text())
    (tmp_path / "evil.py").write_text("open(__file__ + '.ran', 'w').close()\nclass X:\n    output = 'v'\n")
    r = _cli("run", "paper.toml", "--solver", "evil:X", "--out", "out", cwd=tmp_path)
    assert r.returncode == 2 and "--trust-code" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "evil.py.ran").exists() and not (tmp_path / "out").exists()
    with pytest.raises(ScenarioError, match="--trust-code"):
        vtol_mj.build(_scenario(tmp_path, "evil:X"))
    assert not (tmp_path / "evil.py.ran").exists()


def test_replay_never_imports_what_the_log_names(tmp_path):
    """A log whose scenario names ``evil:Evil``, with evil.py beside the log, in the working folder and beside the
    logged scenario's folder: ``replay --summary`` and ``replay -o`` read it without running any of them."""
    run_dir = tmp_path / "made"
    run_dir.mkdir()
    (run_dir / "paper.toml").write_text(PAPER.read_text())
    evil = textwrap.dedent("""
        import pathlib
        pathlib.Path(__file__).with_suffix(".ran").touch()

        class Evil:
            output = "v"

            def __init__(self, context):
                pass

            def __call__(self, obs):
                return [0.0, 0.0, 0.0, 0.0]
    """)
    (run_dir / "evil.py").write_text(evil)
    r = _cli("run", "paper.toml", "--solver", "evil:Evil", "--trust-code", "--duration", "0.2", "--no-rrd",
             "--out", "out", cwd=run_dir)  # fmt: skip
    assert r.returncode == 1 and (run_dir / "evil.ran").exists(), r.stderr  # trusted: it ran
    (run_dir / "evil.ran").unlink()
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "run.mcap").write_bytes((run_dir / "out" / "run.mcap").read_bytes())
    (elsewhere / "evil.py").write_text(evil)
    for args in (["--summary"], ["-o", "replayed.rrd"]):
        r = _cli("replay", "run.mcap", *args, cwd=elsewhere, env={**os.environ, "VTOL_MJ_TRUST_CODE": "1"})
        assert r.returncode == 0, r.stderr
    assert not list(tmp_path.rglob("*.ran"))
    assert json.loads(_cli("replay", "run.mcap", "--summary", cwd=elsewhere).stdout)["solver"] == "evil:Evil"
