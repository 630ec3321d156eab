"""The geometric clearance, recomputed independently of the harness's metric: every pose logged on
``/vehicle/pose`` (read with the mcap library itself) is set as the free joint's ``qpos`` of a model of the
vehicle file alone, with the obstacle added as a sphere geom, and ``mj_geomDistance`` is taken from every
colliding vehicle geom to it. Its minimum must be the summary's ``min_geometric_clearance`` — for every
preset and for Menagerie-style files whose body sits away from its file's origin, and one rotated there."""

import xml.etree.ElementTree as ET
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import BASE_SCENARIO
from dm_control import mjcf
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

import vtol_mj
from vtol_mj.io.channels import POSE
from vtol_mj.io.reader import summary_from_log
from vtol_mj.io.writer import McapRecorder
from vtol_mj.sim.scenario import from_dict
from vtol_mj.sim.vehicles import PRESETS, load

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
#: The paper's task (4 s: past the closest approach) and a smaller one for the 27 g vehicle.
PAPER_TASK = {**BASE_SCENARIO, "duration": 4.0}
SMALL_TASK = {**PAPER_TASK, "start": {"position": [1.4, 1.4, 0]},
              "obstacles": [{"center": [0.7, 0.7, 0], "radius": 0.2}]}  # fmt: skip


def _menagerie_rotated() -> str:
    """menagerie_style.xml with its body moved and turned in the file (the pose a viewer first shows it at)."""
    text = (DATA / "menagerie_style.xml").read_text()
    return text.replace('<body name="quad" pos="0 0 0.05"', '<body name="quad" pos="0.3 -0.2 0.4" euler="4 -3 35"')


#: name -> (MJCF text, the task).
VEHICLES = {
    "paper": (PRESETS["paper"].path.read_text(), PAPER_TASK),
    "realistic": (None, PAPER_TASK),  # quadrotor.xml with its airframe written in by the loader
    "x4": (PRESETS["x4"].path.read_text(), PAPER_TASK),
    "menagerie_style": ((DATA / "menagerie_style.xml").read_text(), PAPER_TASK),
    "menagerie_rotated": (_menagerie_rotated(), PAPER_TASK),
    "crazyflie_style": ((DATA / "crazyflie_style.xml").read_text(), SMALL_TASK),
}


def _standalone(text: str | None, center, radius: float) -> mujoco.MjModel:
    """The vehicle file alone, with one sphere geom added to its worldbody (``None``: the ``realistic``
    preset's file as its loader writes it, through dm_control)."""
    if text is None:
        model = load(PRESETS["realistic"])[0]
        model.worldbody.add("geom", name="the_obstacle", type="sphere", size=[radius], pos=list(center))
        return mjcf.Physics.from_mjcf_model(model).model.ptr
    root = ET.fromstring(text)
    ET.SubElement(root.find("worldbody"), "geom", name="the_obstacle", type="sphere", size=str(radius),
                  pos=" ".join(map(str, center)), contype="1", conaffinity="1")  # fmt: skip
    return mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))


def _logged_poses(path: Path) -> np.ndarray:
    """``/vehicle/pose`` as (m, 7) rows ``[x, y, z, qw, qx, qy, qz]``."""
    rows = []
    with open(path, "rb") as f:
        for _, _, _, pose in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(topics=[POSE]):
            p, q = pose.pose.position, pose.pose.orientation
            rows.append([p.x, p.y, p.z, q.w, q.x, q.y, q.z])
    return np.array(rows)


def _recomputed(m: mujoco.MjModel, poses: np.ndarray) -> float:
    d = mujoco.MjData(m)
    free = next(j for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE)
    qa = m.jnt_qposadr[free]
    sphere = m.geom("the_obstacle").id
    geoms = [g for g in range(m.ngeom) if m.geom_bodyid[g] != 0 and m.geom_contype[g] | m.geom_conaffinity[g]]
    assert geoms
    best = np.inf
    for pose in poses:
        d.qpos[qa : qa + 7] = pose
        mujoco.mj_kinematics(m, d)
        best = min(best, *(mujoco.mj_geomDistance(m, d, g, sphere, 10.0, None) for g in geoms))
    return best


@pytest.mark.parametrize("name", sorted(VEHICLES))
def test_the_summarys_geometric_clearance_is_the_vehicle_files_own(tmp_path, name):
    text, task = VEHICLES[name]
    if text is None:
        sc = from_dict({**task, "vehicle": {"preset": name}})
    else:
        (tmp_path / "vehicle.xml").write_text(text)
        sc = from_dict({**task, "vehicle": {"mjcf": "vehicle.xml"}}, source_dir=str(tmp_path))
    (tmp_path / "run").mkdir()
    s = vtol_mj.run(sc, recorder=McapRecorder(tmp_path / "run", rrd=False)).summary
    poses = _logged_poses(tmp_path / "run" / "run.mcap")
    assert len(poses) == s.physics_steps
    (obstacle,) = task["obstacles"]
    expected = _recomputed(_standalone(text, obstacle["center"], obstacle["radius"]), poses)
    # 0.1 mm: the same poses in two models whose geom poses agree to roundoff; mj_geomDistance between ellipsoids
    # is iterative, and MuJoCo 3.2's (libccd) gave 5e-5 m apart here, its later versions 1e-9 (the defect was 1e-3
    # to 4e-2 m).
    assert s.min_geometric_clearance == pytest.approx(expected, abs=1e-4)
    assert s.min_geometric_clearance <= s.min_center_clearance
    assert expected < 1.0  # the flight passed near the obstacle: the comparison means something
    # replay --summary measures it from the log alike
    from vtol_mj.io.reader import read_log

    assert summary_from_log(read_log(tmp_path / "run" / "run.mcap")).min_geometric_clearance == pytest.approx(
        s.min_geometric_clearance, abs=1e-9
    )


def test_the_logged_pose_is_the_bodys_frame_with_the_centre_of_mass_at_the_start(tmp_path):
    """A Crazyflie-style body 0.1 m above its file's origin, centre of mass at the body origin: the logged
    pose starts at the start position (the free joint's frame 0.1 m below it did before)."""
    text, task = VEHICLES["crazyflie_style"]
    (tmp_path / "vehicle.xml").write_text(text)
    sc = from_dict({**task, "duration": 0.1, "vehicle": {"mjcf": "vehicle.xml"}}, source_dir=str(tmp_path))
    (tmp_path / "run").mkdir()
    vtol_mj.run(sc, recorder=McapRecorder(tmp_path / "run", rrd=False))
    first = _logged_poses(tmp_path / "run" / "run.mcap")[0]
    np.testing.assert_allclose(first[:3], task["start"]["position"], atol=1e-4)


def test_the_clearances_to_every_obstacle_at_one_pose_are_each_obstacles_own():
    """``Plant.geometric_clearances`` (the run's per-sample clearance row and the falsifier's signal: one kinematics
    pass for all obstacles) equals ``geometric_clearance`` obstacle by obstacle, exactly, for static spheres and for
    moving ones placed elsewhere; a call leaves nothing behind for the next (the scratch data is reposed)."""
    from vtol_mj.sim.build import build
    from vtol_mj.sim.scenario import load_scenario

    rng = np.random.default_rng(3)
    plant = build(load_scenario("multi"), None).plant
    for _ in range(20):
        pose = np.concatenate([rng.uniform(0.0, 6.0, 3), (q := rng.standard_normal(4)) / np.linalg.norm(q)])
        row = plant.geometric_clearances(pose)
        assert row.shape == (3,) and np.all(np.isfinite(row))
        assert row.tolist() == [plant.geometric_clearance(pose, j) for j in range(3)]
    moving = build(load_scenario("moving-crossing"), None).plant
    assert len(moving.moving)
    pose = moving.pose().copy()
    (fresh,) = moving.geometric_clearances(pose)
    for _ in range(10):
        at = moving.scene.spheres.centers + rng.uniform(-2.0, 2.0, moving.scene.spheres.centers.shape)
        row = moving.geometric_clearances(pose, at)
        assert row.tolist() == [moving.geometric_clearance(pose, j, at) for j in range(len(at))]
        # without centres, the scene's: not where the call before put the moving sphere
        assert moving.geometric_clearances(pose).tolist() == [fresh] != row.tolist()
