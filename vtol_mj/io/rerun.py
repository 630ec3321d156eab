"""The Rerun recording of a run (``run.rrd``): the blueprint, and the recording built from the begin
record and the trace — by the writer process during a run, by ``vtol-mj replay`` afterwards."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.trace import Trace
from .blueprint import Curve, Plot, blueprint, encounter
from .channels import obstacle_motion

#: Colour of the vehicle's collision geometry.
VEHICLE_RGBA = [64, 77, 89, 230]


def log_shapes(rec, entity: str, shapes: list[dict[str, Any]]) -> list[str]:
    """The vehicle's collision geoms (body frame) as static Rerun primitives: boxes (and meshes, by
    their bounding box), spheres and ellipsoids, cylinders as flat ellipsoids, capsules. Returns the
    entity paths logged."""
    import rerun as rr

    def xyzw(q):
        return [q[1], q[2], q[3], q[0]]

    boxes, ellipsoids, capsules = [], [], []
    for g in shapes:
        size, pos, quat = g["size"], g["pos"], g["quat"]
        kind = g["type"]
        if kind == "box":
            boxes.append((pos, size, quat))
        elif kind == "mesh":
            aabb = g["aabb"]
            rot = rotation_matrix(quat)
            boxes.append((list(np.asarray(pos) + rot @ np.asarray(aabb[:3])), aabb[3:], quat))
        elif kind == "sphere":
            ellipsoids.append((pos, [size[0]] * 3, quat))
        elif kind == "ellipsoid":
            ellipsoids.append((pos, size, quat))
        elif kind == "cylinder":
            ellipsoids.append((pos, [size[0], size[0], size[1]], quat))
        elif kind == "capsule":
            start = np.asarray(pos) - rotation_matrix(quat) @ [0.0, 0.0, size[1]]
            capsules.append((start.tolist(), size[0], 2.0 * size[1], quat))
    logged = []
    if boxes:
        logged.append(f"/{entity}/boxes")
        rec.log(f"{entity}/boxes", rr.Boxes3D(centers=[b[0] for b in boxes], half_sizes=[b[1] for b in boxes],
                quaternions=[xyzw(b[2]) for b in boxes], colors=VEHICLE_RGBA, fill_mode="solid"),
                static=True)  # fmt: skip
    if ellipsoids:
        logged.append(f"/{entity}/ellipsoids")
        rec.log(f"{entity}/ellipsoids", rr.Ellipsoids3D(centers=[e[0] for e in ellipsoids],
                half_sizes=[e[1] for e in ellipsoids], quaternions=[xyzw(e[2]) for e in ellipsoids],
                colors=[150, 150, 165, 200], fill_mode="solid"), static=True)  # fmt: skip
    if capsules:
        logged.append(f"/{entity}/capsules")
        rec.log(f"{entity}/capsules", rr.Capsules3D(translations=[c[0] for c in capsules],
                radii=[c[1] for c in capsules], lengths=[c[2] for c in capsules],
                quaternions=[xyzw(c[3]) for c in capsules], colors=[40, 40, 40]), static=True)  # fmt: skip
    return logged


def rotation_matrix(q) -> np.ndarray:
    r"""Rotation matrix of a quaternion (w, x, y, z), normalized first:

    .. math:: R = I + 2 w [v]_\times + 2 [v]_\times^2, \quad v = (x, y, z)

    (NumPy only: the log writer imports neither CasADi, whose :func:`~vtol_mj.model.readout.rotation_of_quaternion`
    this is, nor SciPy, whose rotations cost it 0.4 s of CPU to import, measured)."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    v = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + 2.0 * w * v + 2.0 * v @ v


#: Colours of the timing view's series: solve (blue), the whole step (orange), the sample period (red).
TIMING_COLORS = {"solve_ms": [31, 119, 180], "step_ms": [255, 127, 14], "sample_period_ms": [214, 39, 40]}


def plots(begin: dict[str, Any], trace: Trace, radii: np.ndarray) -> list[list[Plot]]:
    """The time series of a run, in the blueprint's rows: clearance per obstacle (centre at every
    physics step, against where the obstacle is then; geometric at the samples); the wrench MuJoCo applies
    (thrust, torque); safety margin and slack per obstacle; solve and step time with the sample period."""
    b, tr = begin, trace
    phys, samples = tr.t_physics, tr.t
    com = tr.com_position
    clearance, safety = [], []
    for j in range(len(radii)):
        clearance += [
            Curve(f"clearance/center/obstacle_{j}", f"centre, obstacle {j}", phys,
                  np.linalg.norm(com - tr.obstacle_position[:, j], axis=1) - radii[j]),
            Curve(f"clearance/geometric/obstacle_{j}", f"geometric, obstacle {j}", samples,
                  tr.geometric_clearance[:, j]),
        ]  # fmt: skip
        safety += [
            Curve(f"safety/margin/obstacle_{j}", f"margin, obstacle {j}", samples, tr.margin[:, j]),
            Curve(f"safety/slack/obstacle_{j}", f"slack, obstacle {j}", samples, tr.slack[:, j]),
        ]
    lo, hi = np.array(b["ctrl_range"], dtype=float).T
    wrench = np.clip(tr.ctrl, lo, hi) @ np.array(b["allocation"], dtype=float).T  # as MuJoCo applies it
    period = 1e3 * float(b["timestep"]) * int(b["substeps"])
    timing = [
        Curve("timing/solve_ms", "MPC solve", samples, 1e3 * tr.solve_time, TIMING_COLORS["solve_ms"]),
        Curve("timing/step_ms", "controller step", samples, 1e3 * tr.step_time, TIMING_COLORS["step_ms"]),
        Curve("timing/sample_period_ms", "sample period (deadline)", samples, np.full(len(samples), period),
              TIMING_COLORS["sample_period_ms"]),
    ]  # fmt: skip
    rows = [
        [Plot("/clearance", "clearance [m]", clearance)],
        [
            Plot("/controls/thrust", "thrust [N]", [Curve("controls/thrust/total", "thrust", phys, wrench[:, 0])]),
            Plot("/controls/torque", "torque [N m]",
                 [Curve(f"controls/torque/{a}", f"tau_{a}", phys, wrench[:, 1 + i]) for i, a in enumerate("xyz")]),
        ],
        [Plot("/safety", "safety margin [m^2] and slack [m]", safety)],
        [Plot("/timing", "solve and step time [ms]", timing)],
    ]  # fmt: skip
    return [row for row in rows if all(p.curves for p in row)]  # without obstacles: no clearance, no safety


class RrdFile:
    """A run's Rerun recording (timeline ``sim_time``), headless, in two halves: the constructor
    logs the static scene from the begin record (held in memory), :meth:`finish` the trace, with the
    blueprint fitted to it, into a temporary file that it renames into place (an unfinished recording
    leaves no ``.rrd``). The writer process opens it when the run begins, so only :meth:`finish` is left
    when the run ends."""

    def __init__(self, begin: dict[str, Any], path: str | Path):
        import rerun as rr

        self.begin, self.path = begin, Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        b = begin
        self.rec = rec = rr.RecordingStream("vtol-mj", recording_id=b["recording_id"])
        self.centers, self.radii, inflated = (
            np.array(b[k], dtype=float).reshape(-1, *s)
            for k, s in (("obstacle_centers", (3,)), ("obstacle_radii", ()), ("constrained_radii", ()))
        )
        self.motion, self.inflated = obstacle_motion(b), inflated
        if len(self.radii) and self.motion is None:  # moving spheres are logged at every sample (finish)
            self._solid(self.centers, static=True)
        rec.log("world/goal", rr.Points3D([b["goal"]], radii=0.08, colors=[51, 204, 77], labels=["goal"]), static=True)
        rec.log(
            "world/start",
            rr.Points3D([b.get("start", b["start_pose"][:3])], radii=0.06, colors=[77, 128, 230], labels=["start"]),
            static=True,
        )
        self.shapes = log_shapes(rec, "world/vehicle/body", b.get("vehicle_shapes", []))

    def _solid(self, centers: np.ndarray, static: bool = False) -> None:
        """The obstacles at ``centers`` (o, 3)."""
        import rerun as rr

        solid = rr.Ellipsoids3D(centers=centers, radii=self.radii, colors=[217, 77, 51, 220], fill_mode="solid")
        self.rec.log("world/obstacles", solid, static=static)

    def _constrained(self, centers: np.ndarray, radii: np.ndarray, static: bool = False) -> None:
        """The constrained spheres at ``centers`` (o, 3), of ``radii`` (o,)."""
        import rerun as rr

        constrained = rr.Ellipsoids3D(centers=centers, radii=radii, colors=[217, 77, 51, 90])
        self.rec.log("world/obstacles_constrained", constrained, static=static)

    def finish(self, trace: Trace) -> None:
        """Log the trace as columns under the blueprint fitted to it, close the recording and move it
        into place."""
        import rerun as rr

        rec, tr = self.rec, trace
        rows = plots(self.begin, tr, self.radii)
        tracked = self.shapes[0] if self.shapes else "/world/vehicle"
        framed = None  # moving obstacles are framed where the vehicle passes nearest, not where they start
        if self.motion is not None and len(tr.t_physics):
            framed = encounter(tr.com_position, tr.obstacle_position)
        rec.save(self.tmp, default_blueprint=blueprint(self.begin, rows, tr.xbar[:, :3], tracked, framed))
        poses = np.vstack([tr.start_pose, tr.pose])
        t_phys = np.concatenate([[0.0], tr.t_physics])
        rec.send_columns(
            "world/vehicle",
            indexes=[rr.TimeColumn("sim_time", duration=t_phys)],
            columns=rr.Transform3D.columns(translation=poses[:, :3], quaternion=poses[:, [4, 5, 6, 3]]),
        )
        n = len(tr.t)
        # The constrained spheres: static, or at each sample where the obstacles move or the covariance tightening
        # moved the radii (the sample's stage 0).
        varying = bool(n) and not (tr.constrained_radius == self.inflated).all()
        if len(self.radii) and self.motion is None and not varying:
            self._constrained(self.centers, self.inflated, static=True)
        elif len(self.radii):
            for t, radii in zip(tr.t, tr.constrained_radius):
                rec.set_time("sim_time", duration=float(t))
                centres = self.centers if self.motion is None else self.motion.centres(float(t))
                if self.motion is not None:
                    self._solid(centres)
                self._constrained(centres, radii)
        if n:
            samples = [rr.TimeColumn("sim_time", duration=tr.t)]
            rec.send_columns(
                "world/plan",
                indexes=samples,
                columns=rr.LineStrips3D.columns(
                    strips=list(tr.plan_position), colors=[[51, 153, 255]] * n, radii=[0.02] * n
                ).partition([1] * n),
            )
            trail = tr.xbar[:, :3]  # the centre of mass
            rec.send_columns(
                "world/trail",
                indexes=samples,
                columns=rr.LineStrips3D.columns(
                    strips=[trail[: k + 1] for k in range(n)], colors=[[230, 180, 40]] * n
                ).partition([1] * n),
            )
            for curve in (c for row in rows for plot in row for c in plot.curves):
                rec.log(curve.entity, rr.SeriesLines(names=curve.name, colors=curve.color), static=True)
                rec.send_columns(curve.entity, indexes=[rr.TimeColumn("sim_time", duration=curve.t)],
                                 columns=rr.Scalars.columns(scalars=np.asarray(curve.y, float)))  # fmt: skip
            for i, name in enumerate(self.begin.get("actuators", [])):
                rec.log(f"actuators/{name}", rr.SeriesLines(names=name), static=True)
                rec.send_columns(f"actuators/{name}", indexes=[rr.TimeColumn("sim_time", duration=tr.t_physics)],
                                 columns=rr.Scalars.columns(scalars=tr.ctrl[:, i]))  # fmt: skip
        rec.flush()
        rec.disconnect()
        os.replace(self.tmp, self.path)

    def discard(self) -> None:
        """Close without a recording (the run's log could not be completed)."""
        self.rec.disconnect()
        self.tmp.unlink(missing_ok=True)


def write_rrd(begin: dict[str, Any], trace: Trace, path: str | Path) -> None:
    """Build a run's Rerun recording from its begin record and trace (what ``vtol-mj replay``
    runs; the writer process does the same in two halves, :class:`RrdFile`)."""
    RrdFile(begin, path).finish(trace)
