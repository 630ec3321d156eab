"""The Rerun blueprint of a run: a 3D view framed on the task, a chase view that follows the vehicle,
and time series whose y-ranges and legend corners are chosen from their own data, so that no legend
covers a curve and every axis shows its range.

The layout math is pure functions of the run's begin record and its curves; :func:`blueprint` turns it
into ``rerun.blueprint`` objects. Pixel sizes are those of the web viewer in a 1600 x 1000 window
(``tools/screenshots.py``), measured on its screenshots."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

#: Plot areas (width, height) in pixels of a full-width and a half-width time-series view.
WIDE_PX, HALF_PX = (610.0, 185.0), (285.0, 185.0)
#: The legend box: height per series, width per character of the longest name, its horizontal and
#: vertical padding, and the gap to the plot's corner.
LEGEND_ROW_PX, LEGEND_CHAR_PX, LEGEND_PAD_PX, LEGEND_PAD_Y_PX, LEGEND_GAP_PX = 23.0, 6.2, 34.0, 12.0, 8.0
#: More series than this get no legend (their names show on hover): a taller box would cover the plot.
LEGEND_MAX_ROWS = 8
#: Nor does a legend taller than this fraction of the plot that finds no free corner: raising the range
#: above the samples would leave the curves less than half the plot (two obstacles' clearances, 4 rows).
LEGEND_MAX_HEIGHT = 0.5
#: The corners a legend may take, in order of preference (the minima sit at the bottom, the start's
#: transients at the left).
CORNERS = ("RightTop", "RightBottom", "LeftTop", "LeftBottom")
#: Vertical margin of a y-range, as a fraction of the data's span.
Y_MARGIN = 0.06
#: egui_plot labels a y-step whose grid lines are more than 20 px apart and fades its labels in until 30 px.
LABEL_PX = 30.0
#: The time axes span the run with these margins (fractions of its length): the last tick label fits.
T_MARGIN = (0.02, 0.08)
#: Field of view of the 3D views (Rerun's default), the elevation of the eye above the horizon, and the
#: chase view's distance in bounding radii of the vehicle.
FOV, ELEVATION, CHASE_RADII = np.radians(60.0), np.radians(40.0), 6.0


@dataclass(frozen=True)
class Curve:
    """One named time series: its entity path, legend name, times [s], values and optional colour."""

    entity: str
    name: str
    t: np.ndarray
    y: np.ndarray
    color: list[int] | None = None


@dataclass(frozen=True)
class Plot:
    """A time-series view: the entity subtree it shows, its title and its curves."""

    origin: str
    title: str
    curves: list[Curve]


def time_span(end: float) -> tuple[float, float]:
    """The visible time range of every time-series view: the run with :data:`T_MARGIN`."""
    return -T_MARGIN[0] * end, (1.0 + T_MARGIN[1]) * end


def y_range(plot: Plot) -> tuple[float, float]:
    """The data's range with :data:`Y_MARGIN` on both sides (a flat curve gets a span of its own)."""
    y = np.concatenate([c.y for c in plot.curves]).astype(float)
    y = y[np.isfinite(y)]
    lo, hi = (float(y.min()), float(y.max())) if len(y) else (0.0, 1.0)
    pad = Y_MARGIN * (hi - lo) if hi > lo else max(abs(hi), 1.0) * Y_MARGIN
    return lo - pad, hi + pad


def labelled(lo: float, hi: float, height_px: float, *, upward: bool = False) -> tuple[float, float]:
    """The range widened, where needed, until it holds two labelled ticks. The viewer (egui_plot) draws
    grid lines at powers of ten and labels a step only when its lines are more than
    :data:`LABEL_PX` apart; a range of -5.7..5.7 over 185 px labels only 0 (a step of 1 is 16 px, and
    10 lies outside). It is widened on the side that needs less (``upward``: always the top), to the
    next labelled tick, with :data:`Y_MARGIN` beyond it."""
    for _ in range(4):
        step = 10.0 ** np.ceil(np.log10(LABEL_PX * (hi - lo) / height_px))
        first, last = np.ceil(lo / step), np.floor(hi / step)
        if last - first >= 1:
            break
        below, above = (first - 1) * step, (last + 1) * step  # the next ticks outside
        if upward or above - hi <= lo - below:
            hi = float(above + Y_MARGIN * (above - lo))
        else:
            lo = float(below - Y_MARGIN * (hi - below))
    return lo, hi


def legend_box(plot: Plot, size_px: tuple[float, float]) -> tuple[float, float]:
    """Width and height of the plot's legend box as fractions of its plot area, with the gap to the corner."""
    width, height = size_px
    longest = max(len(c.name) for c in plot.curves)
    return ((LEGEND_PAD_PX + LEGEND_CHAR_PX * longest + LEGEND_GAP_PX) / width,
            (LEGEND_ROW_PX * len(plot.curves) + LEGEND_PAD_Y_PX + LEGEND_GAP_PX) / height)  # fmt: skip


def samples_under(
    plot: Plot, corner: str, y_lim: tuple[float, float], span: tuple[float, float], size_px: tuple[float, float]
) -> int:
    """How many of the plot's samples lie under a legend in ``corner`` with the y-range ``y_lim``."""
    box_w, box_h = legend_box(plot, size_px)
    hits = 0
    for c in plot.curves:
        u = (c.t - span[0]) / (span[1] - span[0])  # 0 at the left edge, 1 at the right
        v = (np.asarray(c.y, float) - y_lim[0]) / (y_lim[1] - y_lim[0])  # 0 at the bottom (NaN: no sample)
        in_x = u >= 1.0 - box_w if corner.startswith("Right") else u <= box_w
        in_y = v >= 1.0 - box_h if corner.endswith("Top") else v <= box_h
        hits += int(np.count_nonzero(in_x & in_y))
    return hits


def legend_fit(
    plot: Plot, span: tuple[float, float], size_px: tuple[float, float] = WIDE_PX
) -> tuple[str | None, tuple[float, float]]:
    """The legend's corner (``None``: no legend) and the y-range of a plot of ``size_px`` over the time
    ``span``, so that no sample lies under the legend box and the axis has two labelled ticks
    (:func:`labelled`): the first corner of :data:`CORNERS` whose box holds no sample; if every corner
    holds some, the top-right one with the range raised until all samples lie below the box, unless the
    box is taller than :data:`LEGEND_MAX_HEIGHT` of the plot (then no legend). One curve needs no legend
    (the title names it); more than :data:`LEGEND_MAX_ROWS` get none either."""
    lo, hi = labelled(*y_range(plot), size_px[1])
    if not 2 <= len(plot.curves) <= LEGEND_MAX_ROWS:
        return None, (lo, hi)
    for corner in CORNERS:
        if samples_under(plot, corner, (lo, hi), span, size_px) == 0:
            return corner, (lo, hi)
    box_h = legend_box(plot, size_px)[1]
    if box_h > LEGEND_MAX_HEIGHT:  # raised, the curves would keep less than half the plot
        return None, (lo, hi)
    # Raised, so that the samples lie below the box; widened upward only, they stay there.
    return CORNERS[0], labelled(lo, float(lo + (hi - lo) / (1.0 - box_h)), size_px[1], upward=True)


def eye(begin: dict[str, Any], path: np.ndarray, centers: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The 3D eye that frames the task: looking at the middle of the box around start, goal, every
    obstacle and the flown ``path`` (n x 3), :data:`ELEVATION` above the horizon, from the side of the
    start-goal line to which the path turns (so the detour passes in front of the obstacles), far enough
    back that the box fits the field of view with a margin (at 0.85 of this distance the start and goal
    leave the 3D panel's frame, measured in the web viewer). ``centers`` (o, 3): where the obstacles are framed
    (moving ones: where they are when the vehicle passes nearest, :func:`encounter`; default the begin record's
    centres). Returns (position, target)."""
    start, goal = np.asarray(begin.get("start", begin["start_pose"][:3]), float), np.asarray(begin["goal"], float)
    centers = np.asarray(begin["obstacle_centers"] if centers is None else centers, float).reshape(-1, 3)
    radii = np.asarray(begin["obstacle_radii"], float)
    path = np.asarray(path, float).reshape(-1, 3)
    lo = np.min([start, goal, *(centers - radii[:, None]), *path], axis=0) - 0.5
    hi = np.max([start, goal, *(centers + radii[:, None]), *path], axis=0) + 0.5
    target = (lo + hi) / 2
    line = goal - start
    across = np.array([-line[1], line[0], 0.0]) if np.hypot(line[0], line[1]) > 1e-9 else np.array([0.0, -1.0, 0.0])
    across /= np.linalg.norm(across)
    if len(path) and np.mean((path - start) @ across) < 0:
        across = -across
    direction = np.cos(ELEVATION) * across + np.sin(ELEVATION) * np.array([0.0, 0.0, 1.0])
    distance = 1.15 * np.linalg.norm(hi - lo) / 2 / np.tan(FOV / 2)
    return target + distance * direction, target


def encounter(com: np.ndarray, obstacle_position: np.ndarray) -> np.ndarray:
    """Each obstacle's centre (o, 3) at the physics step where the centre of mass ``com`` (m, 3) passes nearest to it
    (``obstacle_position`` (m, o, 3): the centres at every step): where a moving obstacle is framed."""
    nearest = np.argmin(np.linalg.norm(com[:, None, :] - obstacle_position, axis=-1), axis=0)
    return obstacle_position[nearest, np.arange(obstacle_position.shape[1])]


def chase_eye(begin: dict[str, Any], position: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The chase view's eye at the start: from the task eye's direction (``position - target``), at
    :data:`CHASE_RADII` bounding radii from the vehicle. Returns (position, target); the view then
    follows the vehicle."""
    start = np.asarray(begin.get("start", begin["start_pose"][:3]), float)
    direction = (position - target) / np.linalg.norm(position - target)
    return start + CHASE_RADII * float(begin["bounding_radius"]) * direction, start


def blueprint(begin: dict[str, Any], rows: list[list[Plot]], path: np.ndarray, tracked: str,
              centers: np.ndarray | None = None):  # fmt: skip
    """The layout: on the left the task's 3D view above a chase view that follows the entity ``tracked``
    (the viewer follows an entity by its geometry's bounds: one of the vehicle's shapes, not the bare
    transform); on the right the rows of plots (two in a row sit side by side, half wide); the time panel on
    ``sim_time`` (a blueprint cannot place its cursor in Rerun 0.46: the screenshot script sets it); ``centers``: where
    the 3D view frames the obstacles (:func:`eye`)."""
    import rerun.blueprint as rrb

    end = float(begin["samples"]) * int(begin["substeps"]) * float(begin["timestep"])
    span = time_span(end)
    axis_x = rrb.TimeAxis(view_range=rrb.TimeRange(start=rrb.TimeRangeBoundary.absolute(seconds=span[0]),
                                                   end=rrb.TimeRangeBoundary.absolute(seconds=span[1])))  # fmt: skip

    def series(plot: Plot, size_px: tuple[float, float]):
        corner, y_range = legend_fit(plot, span, size_px)
        legend = rrb.PlotLegend(visible=False) if corner is None else rrb.PlotLegend(corner=rrb.Corner2D[corner])
        return rrb.TimeSeriesView(origin=plot.origin, name=plot.title, plot_legend=legend, axis_x=axis_x,
                                  axis_y=rrb.ScalarAxis(range=y_range))  # fmt: skip

    views = [series(row[0], WIDE_PX) if len(row) == 1 else rrb.Horizontal(*(series(p, HALF_PX) for p in row))
             for row in rows]  # fmt: skip
    position, target = eye(begin, path, centers)
    chase_position, chase_target = chase_eye(begin, position, target)
    up = [0.0, 0.0, 1.0]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(origin="/world", name="3D",
                                  eye_controls=rrb.EyeControls3D(position=position, look_target=target, eye_up=up)),
                rrb.Spatial3DView(origin="/world", name="vehicle (follows it)",
                                  eye_controls=rrb.EyeControls3D(position=chase_position, look_target=chase_target,
                                                                 eye_up=up, tracking_entity=tracked)),
                row_shares=[3, 2],
            ),
            rrb.Vertical(*views),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="sim_time"),
        collapse_panels=True,
    )  # fmt: skip
