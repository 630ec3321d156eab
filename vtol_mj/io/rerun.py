"""The Rerun recording of a run (``run.rrd``): the blueprint, and the recording built from the begin
record and the trace — by the writer process during a run, by ``vtol-mj replay`` afterwards."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from ..model.readout import com_positions
from ..sim.trace import Trace

#: Colour of the vehicle's collision geometry.
VEHICLE_RGBA = [64, 77, 89, 230]


def log_shapes(rec, entity: str, shapes: list[dict[str, Any]]) -> None:
    """The vehicle's collision geoms (body frame) as static Rerun primitives: boxes (and meshes, by
    their bounding box), spheres and ellipsoids, cylinders as flat ellipsoids, capsules."""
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
    if boxes:
        rec.log(f"{entity}/boxes", rr.Boxes3D(centers=[b[0] for b in boxes], half_sizes=[b[1] for b in boxes],
                quaternions=[xyzw(b[2]) for b in boxes], colors=VEHICLE_RGBA, fill_mode="solid"),
                static=True)  # fmt: skip
    if ellipsoids:
        rec.log(f"{entity}/ellipsoids", rr.Ellipsoids3D(centers=[e[0] for e in ellipsoids],
                half_sizes=[e[1] for e in ellipsoids], quaternions=[xyzw(e[2]) for e in ellipsoids],
                colors=[150, 150, 165, 200], fill_mode="solid"), static=True)  # fmt: skip
    if capsules:
        rec.log(f"{entity}/capsules", rr.Capsules3D(translations=[c[0] for c in capsules],
                radii=[c[1] for c in capsules], lengths=[c[2] for c in capsules],
                quaternions=[xyzw(c[3]) for c in capsules], colors=[40, 40, 40]), static=True)  # fmt: skip


def rotation_matrix(q) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


#: Colours of the timing view's series: solve (blue), the whole step (orange), the sample period (red).
TIMING_COLORS = {"solve_ms": [31, 119, 180], "step_ms": [255, 127, 14], "sample_period_ms": [214, 39, 40]}


def eye(begin: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The 3D eye that frames the task: looking at the middle of the box around start, goal and every
    obstacle, from the side of the start-goal line (so the path runs across the view), 30 degrees
    above it, far enough back that the box fits a 60-degree view with a margin (at 0.85 of this distance
    the start and goal leave the frame of the 3D panel, measured in the web viewer). Returns (position, target)."""
    start, goal = np.asarray(begin["start_pose"][:3], float), np.asarray(begin["goal"], float)
    centers = np.asarray(begin["obstacle_centers"], float).reshape(-1, 3)
    radii = np.asarray(begin["obstacle_radii"], float)
    lo = np.min([start, goal, *(centers - radii[:, None])], axis=0) - 0.5
    hi = np.max([start, goal, *(centers + radii[:, None])], axis=0) + 0.5
    target = (lo + hi) / 2
    path = goal - start
    across = np.array([-path[1], path[0], 0.0]) if np.hypot(path[0], path[1]) > 1e-9 else np.array([0.0, -1.0, 0.0])
    across /= np.linalg.norm(across)
    elevation = np.radians(30.0)
    direction = np.cos(elevation) * across + np.sin(elevation) * np.array([0.0, 0.0, 1.0])
    distance = 1.15 * np.linalg.norm(hi - lo) / 2 / np.tan(np.radians(30.0))
    return target + distance * direction, target


def blueprint(begin: dict[str, Any]):
    """The 3D view, framed on the task, beside time series of clearance, thrust and torque (side by side:
    each row is taller with four rows, and the torque axis then shows its ticks), safety margin and slack,
    and timing; legends in the top corners (the minima, the moments the plots exist for, are
    at the bottom); the time panel on ``sim_time`` (a blueprint cannot place its cursor: the screenshot
    script opens the viewer with ``#when=``)."""
    import rerun.blueprint as rrb

    position, target = eye(begin)
    top_right = rrb.PlotLegend(corner=rrb.Corner2D.RightTop)
    # The run's whole time span with a margin of 8 % on the right: the last tick label fits in the plot.
    end = float(begin["samples"]) * int(begin["substeps"]) * float(begin["timestep"])
    span = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=-0.02 * end),
                                                 end=rrb.TimeRangeBoundary.absolute(seconds=1.08 * end)))  # fmt: skip

    def series(origin: str, name: str):
        return rrb.TimeSeriesView(origin=origin, name=name, plot_legend=top_right, axis_x=span)

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(
                origin="/world",
                name="3D",
                eye_controls=rrb.EyeControls3D(position=position, look_target=target, eye_up=[0.0, 0.0, 1.0]),
            ),
            rrb.Vertical(
                series("/clearance", "clearance [m]"),
                rrb.Horizontal(series("/controls/thrust", "thrust [N]"), series("/controls/torque", "torque [N m]")),
                series("/safety", "safety margin [m^2] and slack [m]"),
                series("/timing", "solve and step time [ms]"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True,
    )


class RrdFile:
    """A run's Rerun recording (timeline ``sim_time``), headless, in two halves: the constructor
    logs the blueprint and the static scene from the begin record, :meth:`finish` the trace, then
    renames the file into place (an unfinished recording leaves no ``.rrd``). The writer process
    opens it when the run begins, so only :meth:`finish` is left when the run ends."""

    def __init__(self, begin: dict[str, Any], path: str | Path):
        import rerun as rr

        self.begin, self.path = begin, Path(path)
        self.tmp = self.path.with_name(f".{self.path.name}.tmp")
        b = begin
        self.rec = rec = rr.RecordingStream("vtol-mj", recording_id=b["recording_id"])
        rec.save(self.tmp, default_blueprint=blueprint(b))
        self.centers, self.radii, inflated = (
            np.array(b[k], dtype=float).reshape(-1, *s)
            for k, s in (("obstacle_centers", (3,)), ("obstacle_radii", ()), ("constrained_radii", ()))
        )
        if len(self.radii):
            rec.log(
                "world/obstacles",
                rr.Ellipsoids3D(centers=self.centers, radii=self.radii, colors=[217, 77, 51, 220], fill_mode="solid"),
                static=True,
            )
            rec.log(
                "world/obstacles_constrained",
                rr.Ellipsoids3D(centers=self.centers, radii=inflated, colors=[217, 77, 51, 90]),
                static=True,
            )
        rec.log("world/goal", rr.Points3D([b["goal"]], radii=0.08, colors=[51, 204, 77], labels=["goal"]), static=True)
        rec.log(
            "world/start",
            rr.Points3D([b["start_pose"][:3]], radii=0.06, colors=[77, 128, 230], labels=["start"]),
            static=True,
        )
        log_shapes(rec, "world/vehicle/body", b.get("vehicle_shapes", []))

    def finish(self, trace: Trace) -> None:
        """Log the trace as columns, close the recording and move it into place."""
        import rerun as rr

        rec, tr, b = self.rec, trace, self.begin
        poses = np.vstack([tr.start_pose, tr.pose])
        t_phys = np.concatenate([[0.0], tr.t_physics])
        rec.send_columns(
            "world/vehicle",
            indexes=[rr.TimeColumn("sim_time", duration=t_phys)],
            columns=rr.Transform3D.columns(translation=poses[:, :3], quaternion=poses[:, [4, 5, 6, 3]]),
        )
        n = len(tr.t)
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

            def scalars(entity, values, index=samples, name=None, color=None):
                if name is not None:
                    rec.log(entity, rr.SeriesLines(names=name, colors=color), static=True)
                rec.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=np.asarray(values, float)))

            phys_steps = [rr.TimeColumn("sim_time", duration=tr.t_physics)]
            com = com_positions(tr.pose, b.get("com", (0.0, 0.0, 0.0)))
            for j in range(len(self.radii)):
                distance = np.linalg.norm(com - self.centers[j], axis=1) - self.radii[j]
                scalars(f"clearance/center/obstacle_{j}", distance, phys_steps, f"centre, obstacle {j}")
                scalars(f"clearance/geometric/obstacle_{j}", tr.geometric_clearance[:, j], samples,
                        f"geometric, obstacle {j}")  # fmt: skip
                scalars(f"safety/margin/obstacle_{j}", tr.margin[:, j], samples, f"margin, obstacle {j}")
                scalars(f"safety/slack/obstacle_{j}", tr.slack[:, j], samples, f"slack, obstacle {j}")
            scalars("timing/solve_ms", 1e3 * tr.solve_time, samples, "MPC solve", TIMING_COLORS["solve_ms"])
            scalars("timing/step_ms", 1e3 * tr.step_time, samples, "controller step", TIMING_COLORS["step_ms"])
            period = 1e3 * float(b["timestep"]) * int(b["substeps"])
            ends = [rr.TimeColumn("sim_time", duration=[0.0, float(tr.t_physics[-1]) if len(tr.t_physics) else 0.0])]
            scalars("timing/sample_period_ms", [period, period], ends, "sample period (deadline)",
                    TIMING_COLORS["sample_period_ms"])  # fmt: skip
            lo, hi = np.array(b["ctrl_range"], dtype=float).T
            wrench = np.clip(tr.ctrl, lo, hi) @ np.array(b["allocation"], dtype=float).T  # as MuJoCo applies it
            scalars("controls/thrust/total", wrench[:, 0], phys_steps, "thrust")
            for a, axis in enumerate("xyz"):
                scalars(f"controls/torque/{axis}", wrench[:, 1 + a], phys_steps, f"tau_{axis}")
            for i, name in enumerate(b.get("actuators", [])):
                scalars(f"actuators/{name}", tr.ctrl[:, i], phys_steps, name)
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
