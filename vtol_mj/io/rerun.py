"""The Rerun recording of a run (``run.rrd``): the blueprint, and the recording built from the begin
record and the trace — by the writer process during a run, by ``vtol-mj replay`` afterwards."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..sim.trace import Trace


def blueprint():
    """3D view beside time series of clearance, controls, safety margin and solver time."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="/world", name="3D"),
            rrb.Vertical(
                rrb.TimeSeriesView(origin="/clearance", name="clearance [m]"),
                rrb.TimeSeriesView(origin="/controls", name="controls"),
                rrb.TimeSeriesView(origin="/safety", name="safety margin and slack"),
                rrb.TimeSeriesView(origin="/timing", name="solve and step time [ms]"),
            ),
            column_shares=[3, 2],
        ),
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
        rec.save(self.tmp, default_blueprint=blueprint())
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
        d, rr_ = b["arm_length"], b["rotor_radius"]
        tips = d / math.sqrt(2.0) * np.array([[1, 1, 0], [-1, 1, 0], [-1, -1, 0], [1, -1, 0]])
        rec.log(
            "world/vehicle/arms",
            rr.LineStrips3D([[t, -t] for t in tips[:2]], radii=0.012, colors=[40, 40, 40]),
            static=True,
        )
        rec.log(
            "world/vehicle/rotors",
            rr.Ellipsoids3D(
                centers=tips + [0, 0, 0.02],
                half_sizes=[[rr_, rr_, 0.005]] * 4,
                colors=[150, 150, 165, 160],
                fill_mode="solid",
            ),
            static=True,
        )
        rec.log(
            "world/vehicle/hull",
            rr.Boxes3D(half_sizes=[0.08, 0.06, 0.035], colors=[64, 77, 89], fill_mode="solid"),
            static=True,
        )

    def finish(self, trace: Trace) -> None:
        """Log the trace as columns, close the recording and move it into place."""
        import rerun as rr

        rec, tr, d = self.rec, trace, self.begin["arm_length"]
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
            trail = tr.xbar[:, :3]
            rec.send_columns(
                "world/trail",
                indexes=samples,
                columns=rr.LineStrips3D.columns(
                    strips=[trail[: k + 1] for k in range(n)], colors=[[230, 180, 40]] * n
                ).partition([1] * n),
            )

            def scalars(entity, values, index=samples):
                rec.send_columns(entity, indexes=index, columns=rr.Scalars.columns(scalars=np.asarray(values, float)))

            phys_steps = [rr.TimeColumn("sim_time", duration=tr.t_physics)]
            for j in range(len(self.radii)):
                scalars(
                    f"clearance/center/obstacle_{j}",
                    np.linalg.norm(tr.pose[:, :3] - self.centers[j], axis=1) - self.radii[j],
                    phys_steps,
                )
                scalars(f"clearance/geometric/obstacle_{j}", tr.geometric_clearance[:, j])
                scalars(f"safety/margin/obstacle_{j}", tr.margin[:, j])
                scalars(f"safety/slack/obstacle_{j}", tr.slack[:, j])
            scalars("timing/solve_ms", 1e3 * tr.solve_time)
            scalars("timing/step_ms", 1e3 * tr.step_time)
            scalars("controls/thrust_N", tr.ctrl[:, 0], phys_steps)
            for a, axis in enumerate("xyz"):
                scalars(f"controls/torque_{axis}_Nm", d * tr.ctrl[:, 1 + a], phys_steps)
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
