"""The Rerun blueprint's layout math: legends in a corner that no sample lies under, y-ranges with two
labelled ticks, the 3D eye framing the task from the side the path turns to, and the chase view."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vtol_mj.io.blueprint import (
    CHASE_RADII,
    CORNERS,
    FOV,
    HALF_PX,
    LABEL_PX,
    LEGEND_MAX_ROWS,
    WIDE_PX,
    Curve,
    Plot,
    chase_eye,
    encounter,
    eye,
    labelled,
    legend_fit,
    samples_under,
    time_span,
    y_range,
)

T = np.linspace(0.0, 20.0, 401)
SPAN = time_span(20.0)


def _plot(*ys, names=None):
    names = names or [f"series {k}" for k in range(len(ys))]
    return Plot("/p", "p", [Curve(f"p/{k}", n, T, y) for k, (n, y) in enumerate(zip(names, ys))])


def _under_box(plot, corner, lo, hi, size_px):
    return samples_under(plot, corner, (lo, hi), SPAN, size_px)


def test_the_legend_takes_the_first_free_corner():
    falling = _plot(np.exp(-T), 0.5 * np.exp(-T))  # high at the left, low at the right
    assert legend_fit(falling, SPAN)[0] == "RightTop"
    rising = _plot(1 - np.exp(-T), 0.9 * (1 - np.exp(-T)))  # the clearance after the obstacle
    corner, (lo, hi) = legend_fit(rising, SPAN)
    assert corner == "RightBottom" and _under_box(rising, corner, lo, hi, WIDE_PX) == 0
    assert (lo, hi) == labelled(*y_range(rising), WIDE_PX[1])  # a free corner needs no headroom


def test_with_every_corner_taken_the_range_is_raised_above_the_samples():
    top, bottom = np.full_like(T, 2.3), np.zeros_like(T)  # the margin and the slack of the paper's run
    plot = _plot(top, bottom, names=["margin, obstacle 0", "slack, obstacle 0"])
    lo0, hi0 = labelled(*y_range(plot), WIDE_PX[1])
    assert all(_under_box(plot, c, lo0, hi0, WIDE_PX) > 0 for c in CORNERS)
    corner, (lo, hi) = legend_fit(plot, SPAN)
    assert corner == "RightTop" and lo == lo0 and hi > hi0
    assert _under_box(plot, corner, lo, hi, WIDE_PX) == 0 and _two_labelled_ticks(lo, hi, WIDE_PX[1])


def test_a_legend_that_would_squash_the_curves_is_left_out():
    # Two obstacles' clearances, centre and geometric: four rows, and the curves in every corner.
    ys = [np.full_like(T, 3.0), np.full_like(T, 2.6), np.zeros_like(T), np.full_like(T, 0.4)]
    plot = _plot(*ys, names=[f"centre, obstacle {j}" for j in range(4)])
    lo, hi = labelled(*y_range(plot), WIDE_PX[1])
    assert all(_under_box(plot, c, lo, hi, WIDE_PX) > 0 for c in CORNERS)
    assert legend_fit(plot, SPAN) == (None, (lo, hi))


@pytest.mark.parametrize("rows", [1, LEGEND_MAX_ROWS + 1])
def test_one_curve_or_very_many_get_no_legend(rows):
    corner, (lo, hi) = legend_fit(_plot(*(np.sin(T + k) for k in range(rows))), SPAN, HALF_PX)
    assert corner is None and lo < -1 and hi > 1


def test_the_torque_axis_is_widened_until_two_ticks_are_labelled():
    # The paper's torques, -5.1..5.1 N m over 185 px: only "0" was labelled.
    lo, hi = labelled(-5.67, 5.67, 185.0)
    assert lo == -5.67 and hi > 10.0  # widened on one side, to the tick at 10 and a margin beyond it


@settings(max_examples=300, deadline=None)
@given(lo=st.floats(-1e4, 1e4), span=st.floats(1e-6, 1e4), height=st.floats(80.0, 600.0))
@pytest.mark.parametrize("upward", [False, True])
def test_a_labelled_range_holds_the_data_and_two_labelled_ticks(lo, span, height, upward):
    hi = lo + span
    a, b = labelled(lo, hi, height, upward=upward)
    assert a <= lo and b >= hi and _two_labelled_ticks(a, b, height)
    assert not upward or a == lo


def _two_labelled_ticks(lo, hi, height):
    step = 10.0 ** np.ceil(np.log10(LABEL_PX * (hi - lo) / height))  # the finest step far enough apart
    return np.floor(hi / step) - np.ceil(lo / step) >= 1


BEGIN = {
    "start_pose": [7.0, 7.0, 0.0, 1.0, 0.0, 0.0, 0.0],
    "goal": [0.0, 0.0, 0.0],
    "obstacle_centers": [[3.5, 3.5, 0.0]],
    "obstacle_radii": [1.0],
    "bounding_radius": 0.42,
}


def _detour(side):
    """A path from the start to the goal bent around the obstacle to one side of the line."""
    s = np.linspace(0.0, 1.0, 200)[:, None]
    line = (1 - s) * np.array([7.0, 7.0, 0.0])
    return line + side * 2.2 * np.sin(np.pi * s) * np.array([-1.0, 1.0, 0.0]) / np.sqrt(2)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_the_eye_frames_everything_from_the_side_the_path_turns_to(side):
    path = _detour(side)
    position, target = eye(BEGIN, path)
    assert np.dot(position - target, side * np.array([-1.0, 1.0, 0.0])) > 0  # the detour is in front
    axis = (target - position) / np.linalg.norm(target - position)
    c, r = np.array(BEGIN["obstacle_centers"][0]), BEGIN["obstacle_radii"][0]
    points = [*path, BEGIN["goal"], BEGIN["start_pose"][:3], *(c + r * d for d in np.vstack([np.eye(3), -np.eye(3)]))]
    for p in np.asarray(points, float):
        ray = (p - position) / np.linalg.norm(p - position)
        assert np.degrees(np.arccos(np.clip(ray @ axis, -1, 1))) < np.degrees(FOV / 2)


def test_a_moving_obstacle_is_framed_where_the_vehicle_passes_nearest():
    """A sphere that starts 30 m off and sweeps across the detour: framed at its start (as before) the eye backs
    off to hold both; framed at the encounter (its centre at the step nearest the vehicle) it frames the task as
    a sphere standing there would be."""
    path = _detour(1.0)
    t = np.linspace(0.0, 1.0, len(path))[:, None]
    crossing = (np.array([3.5, 3.5, 0.0]) + (0.5 - t) * np.array([60.0, -60.0, 0.0]))[:, None, :]  # (m, 1, 3)
    centre = encounter(path, crossing)
    gaps = np.linalg.norm(path - crossing[:, 0], axis=1)
    np.testing.assert_array_equal(centre[0], crossing[np.argmin(gaps), 0])
    moving = {**BEGIN, "obstacle_centers": crossing[0].tolist()}
    far, _ = eye(moving, path)
    near, target = eye(moving, path, centre)
    standing, standing_target = eye({**BEGIN, "obstacle_centers": centre.tolist()}, path)
    assert np.linalg.norm(far - target) > 3 * np.linalg.norm(near - target)
    np.testing.assert_allclose(near, standing)
    np.testing.assert_allclose(target, standing_target)


def test_the_chase_eye_starts_at_the_vehicle_from_the_task_eyes_side():
    position, target = eye(BEGIN, _detour(1.0))
    chase, look = chase_eye(BEGIN, position, target)
    np.testing.assert_allclose(look, BEGIN["start_pose"][:3])
    assert np.linalg.norm(chase - look) == pytest.approx(CHASE_RADII * BEGIN["bounding_radius"])
    np.testing.assert_allclose((chase - look) / np.linalg.norm(chase - look),
                               (position - target) / np.linalg.norm(position - target), atol=1e-12)  # fmt: skip
