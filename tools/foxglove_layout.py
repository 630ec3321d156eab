"""Write ``docs/foxglove-layout.json``: a Foxglove layout for a vtol-mj ``run.mcap``.

A 3D panel on ``/vehicle/pose`` (the vehicle's pose, an axis), ``/scene/obstacles`` (the spheres at
their real and constrained radii, start and goal) and ``/mpc/plan`` (the MPC's predicted path), framed
on the paper's task; beside it, plots of the control channel ``/vtol/control``: the wrench (thrust,
then the three torques), the centre and geometric clearance, and the solve and step times against
the sample period. Built with the Foxglove SDK's layout API (``pip install foxglove-sdk``), so the
file follows Foxglove's own schema; run ``python tools/foxglove_layout.py`` to write it again.
In Foxglove: open ``run.mcap``, then Layouts > Import from file > ``docs/foxglove-layout.json``.
"""

from __future__ import annotations

import sys
from pathlib import Path

import foxglove.layouts as fl

#: The layout file this script writes.
OUT = Path(__file__).resolve().parents[1] / "docs" / "foxglove-layout.json"
#: The control channel (vtol_mj.io.channels.CONTROL).
CONTROL = "/vtol/control"


def series(path: str, label: str, color: str | None = None) -> fl.PlotSeries:
    return fl.PlotSeries(value=f"{CONTROL}.{path}", label=label, color=color, enabled=True,
                         timestamp_method="receiveTime")  # fmt: skip


def plot(title: str, paths: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    config = fl.PlotConfig(paths=paths, show_legend=True, legend_display="floating",
                           floating_legend_position="top-right", y_axis_label=y_label)  # fmt: skip
    return fl.PlotPanel(title=title, config=config)


def layout() -> fl.Layout:
    three_d = fl.ThreeDeePanel(
        title="vehicle, obstacles, plan",
        config=fl.ThreeDeeConfig(
            follow_tf="world",
            follow_mode="follow-none",
            camera_state=fl.ThreeDeeCameraState(
                distance=16.0, phi=55.0, theta_offset=135.0, target=(3.5, 3.5, 0.0), perspective=True
            ),  # fmt: skip
            topics={
                "/vehicle/pose": fl.BaseRendererPoseTopicSettings(visible=True, type="axis", axis_scale=1.0),
                "/scene/obstacles": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
                "/mpc/plan": fl.BaseRendererSceneUpdateTopicSettings(visible=True),
            },
        ),
    )
    plots = [
        plot("thrust [N]", [series("u[0]", "thrust")], "N"),
        plot("torque [N m]", [series(f"u[{i + 1}]", f"tau_{a}") for i, a in enumerate("xyz")], "N m"),
        plot(
            "clearance [m]",
            [
                series("center_clearance[0]", "centre, obstacle 0"),
                series("geometric_clearance[0]", "geometric, obstacle 0"),
            ],
            "m",
        ),  # fmt: skip
        plot(
            "solve and step time [s]",
            [series("solve_time", "MPC solve", "#1f77b4"), series("step_time", "controller step", "#ff7f0e")],
            "s",
        ),  # fmt: skip
    ]
    column = fl.SplitContainer(direction="column", items=[fl.SplitItem(content=p) for p in plots])
    items = [fl.SplitItem(proportion=3, content=three_d), fl.SplitItem(proportion=2, content=column)]
    return fl.Layout(content=fl.SplitContainer(direction="row", items=items))


def main() -> int:
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(layout().to_json() + "\n")
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
