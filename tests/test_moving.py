"""Moving obstacles (issue 26): the scenario fields, the motion's math, the plant's mocap spheres at physics rate,
the clearance against where they really are, the observation a controller gets, the recording and the limits."""

import json
import math
import pickle
import textwrap
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import BASE_SCENARIO

import vtol_mj
from vtol_mj.control.obstacles import ObstacleForecast, estimate_velocity
from vtol_mj.model.motion import Motion, Obstacles, constant_velocity_forecast, known_forecast, stagewise
from vtol_mj.sim.build import build
from vtol_mj.sim.runner import run
from vtol_mj.sim.scenario import ScenarioError, from_dict, load_scenario

#: A hovering vehicle (start = goal) and a sphere moving past just above it at 1 m/s.
HOVER = {"name": "pass", "duration": 6.0, "start": {"position": [0, 0, 0]}, "goal": {"position": [0, 0, 0]}}


def _hover(**obstacle):
    return from_dict({**HOVER, "obstacles": [{"radius": 0.5, **obstacle}]})


#: A vehicle held where it is (hover thrust, a PD on attitude and height) that ignores the obstacles: the built-in
#: controllers see a moving sphere coming and dodge it, and these tests are of the plant's geometry.
HOLD = """
import numpy as np

class Hold:
    output = "u"

    def __init__(self, context):
        self.m, self.to_ctrl = context.vehicle.mass, context.vehicle.to_ctrl

    def __call__(self, obs):
        x = obs.x
        thrust = self.m * (9.81 - 4.0 * x[2] - 3.0 * x[8])
        return self.to_ctrl(np.array([thrust, *(-(20.0 * x[3:6] + 5.0 * x[9:12]))]))
"""


def _held(folder: Path, **obstacle):
    """:func:`_hover` with the vehicle held by :data:`HOLD` (its module written into ``folder``)."""
    (folder / "hold_still.py").write_text(HOLD)
    data = {**HOVER, "obstacles": [{"radius": 0.5, **obstacle}], "controller": {"solver": "hold_still:Hold"}}
    return from_dict(data, source_dir=str(folder))


def _with_obstacle(**obstacle):
    return {**BASE_SCENARIO, "obstacles": [{"radius": 1.0, **obstacle}]}


# -- the scenario ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "obstacle, expected",
    [
        (
            {"center": [3.5, 3.5, 0], "path": [[0, 1, 1, 1]]},
            "obstacles.0: give center (and optionally velocity) or path",
        ),
        ({"path": [[0, 1, 1, 1]], "velocity": [1, 0, 0]}, "obstacles.0: give center"),
        ({}, "obstacles.0: give center (and optionally velocity) or path"),
        ({"path": [[0, 1, 1, 1], [0, 2, 2, 2]]}, "path times must increase strictly: knot 1 at t = 0 s"),
        ({"path": [[1, 1, 1, 1], [0.5, 2, 2, 2]]}, "knot 1 at t = 0.5 s follows t = 1 s"),
        ({"path": []}, "obstacles.0.path"),
        ({"path": [[0, 1, 1]]}, "obstacles.0.path.0"),
        ({"path": [[float("nan"), 1, 1, 1]]}, "obstacles.0.path.0.0"),
        ({"path": [[0, 1, 1, 2e6]]}, "obstacles.0.path.0.3"),
        ({"center": [3.5, 3.5, 0], "velocity": [1, float("inf"), 0]}, "obstacles.0.velocity.1"),
        ({"center": [3.5, 3.5, 0], "velocity": [1e6, 0, 0]}, "obstacles.0.velocity: the obstacle leaves the arena"),
        ({"center": [7, 7, 0], "velocity": [1, 0, 0]}, "start.position lies inside obstacles.0 at t = 0"),
        ({"path": [[0, 7.2, 7, 0], [5, 0, 0, 5]]}, "start.position lies inside obstacles.0 at t = 0"),
        ({"path": [[0, 3, 3, 0], [2, 0.5, 0, 0]]}, "goal.position lies inside obstacles.0 at the run's end"),
    ],
)
def test_bad_motions_are_one_line(obstacle, expected):
    with pytest.raises(ScenarioError) as info:
        from_dict(_with_obstacle(**obstacle), "f.toml")
    message = str(info.value)
    assert message.startswith("f.toml: ") and "\n" not in message and expected in message, message


def test_bad_obstacle_model_is_named():
    with pytest.raises(ScenarioError, match="controller.obstacle_model"):
        from_dict({**BASE_SCENARIO, "controller": {"obstacle_model": "oracle"}})


def test_motions_of_the_fields():
    sc = from_dict(_with_obstacle(center=[3.5, 3.5, 0], velocity=[0.5, 0, 0]))
    assert sc.moving and sc.controller.obstacle_model == "known"
    assert np.allclose(sc.motion.centres(2.0), [[4.5, 3.5, 0]])
    sc = from_dict(_with_obstacle(path=[[-1, 3, 3, 0], [1, 4, 4, 0]]))
    assert sc.moving and np.allclose(sc.spheres.centers, [[3.5, 3.5, 0]])  # the centre at t = 0 (times may be < 0)
    assert not from_dict(_with_obstacle(center=[3.5, 3.5, 0], velocity=[0, 0, 0])).moving
    # a moving sphere on the goal at t = 0 may fly (the vehicle is not there yet); a standing one may not
    on_goal = from_dict(_with_obstacle(center=[0.5, 0, 0], velocity=[0.5, 0.5, 0]))
    assert math.dist(on_goal.goal.position, on_goal.spheres.centers[0]) < 1.0
    with pytest.raises(ScenarioError, match="goal.position lies inside obstacles.0"):
        from_dict(_with_obstacle(center=[0.5, 0, 0]))
    assert not from_dict(_with_obstacle(path=[[4, 3.5, 3.5, 0], [5, 3.5, 3.5, 0]])).moving
    # The configuration (what a log keeps) validates again as the same scenario.
    again = from_dict(json.loads(json.dumps(sc.config())))
    assert again.motion.motions[0].times.tolist() == [-1.0, 1.0]


def test_a_one_point_path_is_the_static_obstacle_bit_for_bit():
    """A path of one point is held there for ever: a static obstacle, flown exactly as ``center`` is."""
    static = run(from_dict({**BASE_SCENARIO, "duration": 2.0}))
    one = run(from_dict({**BASE_SCENARIO, "duration": 2.0, "obstacles": [{"path": [[3, 3.5, 3.5, 0]], "radius": 1.0}]}))
    assert not one.scenario.moving
    assert np.array_equal(static.trace.pose, one.trace.pose) and np.array_equal(static.trace.ctrl, one.trace.ctrl)
    assert one.summary.min_geometric_clearance == static.summary.min_geometric_clearance
    assert one.summary.warnings == [] == static.summary.warnings


# -- the motion's math ------------------------------------------------------------------------------------
def test_a_path_is_piecewise_linear_and_held_at_its_ends():
    m = Motion.path([[1, 0, 0, 0], [3, 2, 0, 0], [4, 2, 1, 0]])
    t = np.array([[-5.0, 1.0, 2.0], [3.5, 4.0, 9.0]])
    assert m.centre(t).shape == (2, 3, 3)
    assert np.allclose(m.centre(t)[..., :2], [[[0, 0], [0, 0], [1, 0]], [[2, 0.5], [2, 1], [2, 1]]])
    assert np.allclose(m.velocity_at(t)[..., :2], [[[0, 0], [1, 0], [1, 0]], [[0, 1], [0, 0], [0, 0]]])
    assert m.max_speed() == pytest.approx(1.0)
    # The velocity is the centre's derivative (central differences inside the segments).
    s = np.array([1.5, 3.2, 3.9])
    assert np.allclose((m.centre(s + 1e-6) - m.centre(s - 1e-6)) / 2e-6, m.velocity_at(s), atol=1e-6)
    cv = Motion.constant_velocity([1, 2, 3], [0.5, -1, 0])
    assert np.allclose(cv.centre(np.array([0.0, 2.0])), [[1, 2, 3], [2, 0, 3]])
    assert np.allclose(cv.velocity_at(7.0), [0.5, -1, 0])


def test_forecasts_over_the_horizon():
    obs = Obstacles((Motion.constant_velocity([0, 0, 0], [1, 0, 0]), Motion.static([5, 5, 5])), np.array([1.0, 2.0]))
    known = known_forecast(obs, 1.0, 0.1, 20)
    assert known.shape == (21, 2, 3)
    assert np.allclose(known[:, 0, 0], 1.0 + 0.1 * np.arange(21)) and np.allclose(known[:, 1], [5, 5, 5])
    cv = constant_velocity_forecast(obs.centres(1.0), obs.velocities(1.0), 0.1, 20)
    assert np.allclose(cv, known, atol=1e-12)
    s = stagewise(known, np.array([1.5, 2.5]))
    assert s.centers.shape == (21, 2, 3) and s.radii.shape == (21, 2) and np.all(s.radii == [1.5, 2.5])


def test_the_velocity_estimate_is_the_least_squares_slope():
    t = np.array([0.0, 0.05, 0.1, 0.15])
    c = np.array([1.0, 2.0, -1.0]) + t[:, None] * np.array([0.3, -2.0, 0.5])
    assert np.allclose(estimate_velocity(t, c[:, None]), [[0.3, -2.0, 0.5]], atol=1e-12)
    assert np.all(estimate_velocity(t[:1], c[:1, None]) == 0.0)
    noisy = c + np.array([[0.01, 0, 0], [-0.01, 0, 0], [0.01, 0, 0], [-0.01, 0, 0]])
    fit = np.polyfit(t, noisy[:, 0], 1)[0]  # numpy's own least-squares line
    assert estimate_velocity(t, noisy[:, None])[0, 0] == pytest.approx(fit, rel=1e-12)


# -- the plant ---------------------------------------------------------------------------------------------
def _point_to_geom(m: mujoco.MjModel, d: mujoco.MjData, g: int, point: np.ndarray) -> float:
    """The distance from a point outside geom ``g`` (box, cylinder, capsule) to it, from its frame alone."""
    q = d.geom_xmat[g].reshape(3, 3).T @ (point - d.geom_xpos[g])
    size, kind = m.geom_size[g], m.geom_type[g]
    if kind == mujoco.mjtGeom.mjGEOM_BOX:
        return float(np.linalg.norm(np.maximum(np.abs(q) - size, 0.0)))
    if kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return float(np.hypot(max(np.hypot(q[0], q[1]) - size[0], 0.0), max(abs(q[2]) - size[1], 0.0)))
    if kind == mujoco.mjtGeom.mjGEOM_CAPSULE:
        return float(np.linalg.norm(q - [0.0, 0.0, np.clip(q[2], -size[1], size[1])]) - size[0])
    raise AssertionError(f"geom type {kind}")


def test_a_moving_sphere_past_a_hovering_vehicle_is_measured_where_it_is(tmp_path):
    """A sphere at 1 m/s just above a hovering vehicle: at every physics step, the mocap body is where the motion
    has it, and the recomputed clearance (mj_geomDistance against the recorded centres) is the analytic
    ``min over the vehicle's geoms of |c(t) - geom| - r``; the Python loop flies the same bits."""
    sc = _held(tmp_path, center=[-3.0, 0.0, 0.6], velocity=[1.0, 0.0, 0.0])
    r = run(sc, trust_code=True)
    py = run(sc, compiled=False, trust_code=True)
    for name in ("pose", "ctrl", "contacts", "t_physics", "obstacle_position", "geometric_clearance"):
        assert np.array_equal(getattr(r.trace, name), getattr(py.trace, name)), name
    assert r.summary.min_geometric_clearance == py.summary.min_geometric_clearance
    tr = r.trace
    analytic_centres = np.array([-3.0, 0.0, 0.6]) + tr.t_physics[:, None] * [1.0, 0.0, 0.0]
    assert np.allclose(tr.obstacle_position[:, 0], analytic_centres, atol=1e-12)
    setup = build(sc, trust_code=True)
    plant, m = setup.plant, setup.plant.m
    d = mujoco.MjData(m)
    qa = int(m.jnt_qposadr[plant.free_joint])
    steps = range(0, len(tr.pose), 7)
    measured, analytic = [], []
    for i in steps:
        measured.append(plant.geometric_clearance(tr.pose[i], 0, tr.obstacle_position[i]))
        d.qpos[qa : qa + 7] = tr.pose[i]
        mujoco.mj_kinematics(m, d)
        dist = min(_point_to_geom(m, d, int(g), analytic_centres[i]) for g in plant.scene.vehicle_geoms)
        analytic.append(dist - 0.5)
    assert np.allclose(measured, analytic, atol=1e-4)  # MuJoCo 3.2's distances differ from later ones by 5e-5
    assert min(analytic) == pytest.approx(r.summary.min_geometric_clearance, abs=2e-3)  # (every 7th step here)
    assert 0.0 < r.summary.min_geometric_clearance < 0.1 and r.summary.contacts == 0
    assert r.summary.min_geometric_clearance < 0.5 * np.min(tr.geometric_clearance[:20])  # it came and went


def test_a_moving_sphere_strikes_the_vehicle_in_mujoco(tmp_path):
    """Through the vehicle: MuJoCo's own contacts (the mocap sphere moved before each step) begin the step
    after the recomputed clearance first turns negative (a step's contacts are of its start state)."""
    sc = _held(tmp_path, center=[-2.0, 0.0, 0.3], velocity=[1.0, 0.0, 0.0])
    r = run(sc, trust_code=True)
    tr = r.trace
    assert r.summary.outcome == "collided" and r.summary.contacts > 0
    plant = build(sc, trust_code=True).plant
    first_contact = int(np.argmax(tr.contacts > 0))
    clearance = [plant.geometric_clearance(tr.pose[i], 0, tr.obstacle_position[i]) for i in range(first_contact + 1)]
    first_negative = int(np.argmax(np.array(clearance) < 0))
    assert clearance[first_negative] < 0 and first_contact - first_negative in (0, 1)
    assert tr.t_physics[first_contact] == pytest.approx(2.0 - 0.5 - 0.3, abs=0.25)  # roughly when the spheres meet


def test_a_collision_no_agility_can_avoid_is_a_warning():
    """10 m/s straight at the start from 3 m away: certain within the derived agility, said in the summary;
    1 m/s from there is not."""
    fast = run(_hover(center=[-3.0, 0.0, 0.0], velocity=[10.0, 0.0, 0.0]), duration=1.0)
    assert fast.summary.outcome == "collided"
    (warning,) = fast.summary.warnings
    assert warning.startswith("obstacles.0 (up to 10 m/s) made a collision certain from t = 0.000 s")
    slow = run(_hover(center=[-3.0, 0.0, 0.0], velocity=[1.0, 0.0, 0.0]), duration=1.0)
    assert slow.summary.warnings == []


# -- what a controller observes ----------------------------------------------------------------------------
def test_observe_gives_the_forecast_stage_wise_and_static_scenarios_their_spheres():
    static = build(from_dict(BASE_SCENARIO)).controller
    xb = static.xbar.copy()
    obs = static.observe(xb, 0.3)
    assert obs.obstacles is static.obstacles and obs.constrained is static.problem.spheres
    assert np.all(obs.obstacle_velocities == 0) and np.array_equal(obs.obstacle_positions, static.obstacles.centers)

    sc = from_dict(_with_obstacle(center=[3.5, 3.5, 0], velocity=[-0.5, 0.2, 0]))
    setup = build(sc)
    loop, problem = setup.controller, setup.problem
    obs = loop.observe(xb, 0.3)
    n = problem.horizon
    assert obs.constrained.centers.shape == (n + 1, 1, 3) and obs.constrained.radii.shape == (n + 1, 1)
    assert np.allclose(obs.constrained.centers, known_forecast(sc.motion, 0.3, problem.delta, n))
    assert np.all(obs.constrained.radii == problem.spheres.radii) and np.all(obs.obstacles.radii == 1.0)
    assert np.allclose(obs.obstacle_positions, [[3.35, 3.56, 0]]) and np.allclose(
        obs.obstacle_velocities, [[-0.5, 0.2, 0]]
    )


def test_the_constant_velocity_model_estimates_from_what_it_observed():
    motion = Obstacles((Motion.path([[0, 0, 0, 0], [1, 1, 0, 0], [2, 1, 1, 0]]),), np.array([0.5]))
    f = ObstacleForecast(motion, np.array([0.9]), 0.1, 10, "constant-velocity")
    assert np.all(f.observe(0.0)[1] == 0)  # one observation: no velocity yet
    for t in (0.1, 0.2, 0.3, 0.3):  # (the same time twice adds nothing)
        centres, velocities, obstacles, constrained = f.observe(t)
    assert np.allclose(velocities, [[1, 0, 0]]) and np.allclose(centres, [[0.3, 0, 0]])
    assert np.allclose(constrained.centers[:, 0, 0], 0.3 + 0.1 * np.arange(11)) and np.all(constrained.radii == 0.9)
    for t in (1.0, 1.1):  # past the corner: the estimate lags the truth (the controller is no oracle)
        _, velocities, _, _ = f.observe(t)
    assert 0.0 < velocities[0, 1] < 1.0 and 0.0 < velocities[0, 0] < 1.0
    assert np.allclose(ObstacleForecast(motion, np.array([0.9]), 0.1, 10, "known").observe(1.1)[1], [[0, 1, 0]])
    assert np.all(f.observe(0.0)[1] == 0)  # time went back (a new run): the history starts again


def test_a_users_controller_receives_the_moving_obstacles(tmp_path):
    (tmp_path / "seer.py").write_text(
        textwrap.dedent("""
        import pickle
        from pathlib import Path

        import numpy as np

        SEEN = Path(__file__).with_name("seen.pkl")

        class Seer:
            output = "v"

            def __init__(self, context):
                self.delta, self.horizon = context.problem.delta, context.problem.horizon

            def __call__(self, obs):
                with SEEN.open("ab") as f:
                    pickle.dump((obs.t, obs.constrained.centers, obs.constrained.radii, obs.obstacle_positions,
                                 obs.obstacle_velocities), f)
                return np.zeros(4)
        """)
    )
    data = {**HOVER, "duration": 0.5, "obstacles": [{"center": [-3, 0, 0], "velocity": [1, 0, 0], "radius": 0.5}],
            "controller": {"solver": "seer:Seer", "obstacle_model": "constant-velocity"}}  # fmt: skip
    sc = from_dict(data, source_dir=str(tmp_path))
    r = vtol_mj.run(sc, trust_code=True)
    assert r.summary.samples == 10
    seen = []
    with (tmp_path / "seen.pkl").open("rb") as f:
        while f.peek(1):
            seen.append(pickle.load(f))
    assert len(seen) == 10
    t, centres, radii, positions, velocities = seen[-1]
    n = sc.controller.horizon
    assert centres.shape == (n + 1, 1, 3) and radii.shape == (n + 1, 1)
    assert np.allclose(positions, [[-3 + t, 0, 0]]) and np.allclose(velocities, [[1, 0, 0]])
    assert np.allclose(centres[:, 0, 0], -3 + t + sc.controller.dt * np.arange(n + 1))
    assert np.all(seen[0][4] == 0)  # the first sample: one observation, no estimate yet


# -- the recording -----------------------------------------------------------------------------------------
def test_a_moving_obstacle_log_replays_with_its_positions(tmp_path):
    from vtol_mj.io.reader import read_log, summary_from_log
    from vtol_mj.io.writer import McapRecorder

    sc = _hover(center=[-3.0, 0.0, 0.6], velocity=[1.0, 0.0, 0.0])
    sc = from_dict({**sc.config(), "duration": 1.5})
    path = tmp_path / "run.mcap"
    r = run(sc, recorder=McapRecorder(tmp_path))
    log = read_log(path)
    assert np.array_equal(log.trace.obstacle_position, r.trace.obstacle_position)
    again = summary_from_log(log)
    assert again.min_geometric_clearance == r.summary.min_geometric_clearance
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(tmp_path / "run.rrd").store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    n = r.summary.samples
    assert rows["/world/obstacles"] == rows["/world/obstacles_constrained"] == rows["/world/plan"] == n  # moving
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        scenes = [m for _, ch, m in make_reader(f).iter_messages() if ch.topic == "/scene/obstacles"]
    assert len(scenes) == r.summary.samples  # t = 0 and every later sample


def test_the_bundled_moving_scenarios_load():
    for name in ("moving-crossing", "moving-head-on", "moving-overtaking"):
        sc = load_scenario(name)
        assert sc.moving, name


def test_the_falsification_signal_is_the_clearance_against_the_moving_sphere():
    """``always (clearance > 0)`` of ``vtol-mj falsify`` is the summary's minimum against the moving geometry."""
    from vtol_mj.sim.plant import Plant
    from vtol_mj.sim.trace import Recorder
    from vtol_mj.studies.spec import parse_spec, signals

    class Grab(Recorder):
        def begin(self, info):
            self.scene = info["scene"]

    sc = load_scenario("moving-crossing").model_copy(update={"duration": 2.5})
    grab = Grab()
    result = run(sc, recorder=grab)
    times, sig = signals(Plant(grab.scene), result.trace, np.array(sc.goal.position))
    assert parse_spec("always (clearance > 0)").robustness(times, sig, 0.002) == result.summary.min_geometric_clearance
    assert parse_spec("always (center_clearance > 0)").robustness(times, sig, 0.002) == pytest.approx(
        result.summary.min_center_clearance, abs=1e-12
    )


@pytest.mark.parametrize(
    "obstacle, expected",
    [
        ("path = [[0, 1, 1, 1], [0, 2, 2, 2]]", "obstacles.0: path times must increase strictly"),
        (
            "center = [0.75, 0, 0]\nvelocity = [1, 0, 0]",
            "start.position: the vehicle's collision geometry intersects obstacles.0 at t = 0",
        ),  # fmt: skip
    ],
)
def test_cli_refuses_a_bad_motion_in_one_line_and_writes_nothing(tmp_path, obstacle, expected):
    import subprocess
    import sys

    (tmp_path / "s.toml").write_text(
        "name = 'x'\nduration = 1\n[start]\nposition = [0, 0, 0]\n[goal]\nposition = [5, 0, 0]\n"
        f"[[obstacles]]\nradius = 0.5\n{obstacle}\n"
    )
    r = subprocess.run([sys.executable, "-m", "vtol_mj.cli", "run", "s.toml"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)  # fmt: skip
    assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("vtol-mj: ") and expected in line, line
    assert not (tmp_path / "logs").exists()
