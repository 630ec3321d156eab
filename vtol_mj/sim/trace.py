"""A run's trace (every array it produced) and the recorder interface it streams to.

Kept free of MuJoCo, CasADi and solver imports so that log readers and the log-writer
process stay light.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..control.options import Fallback, Rejection

if TYPE_CHECKING:
    from .metrics import Summary


@dataclass
class Trace:
    """Everything a run produced, as arrays; rebuilt from an MCAP log by :mod:`vtol_mj.io.reader`.

    Control rate, one row per MPC sample (``n``), at the sample's start: ``t``, ``xbar``
    (n, 14) true extended state, ``z`` (n, 14) what the MPC read, ``v`` (n, 4), ``u`` (n, 4: the
    wrench ``[T, tau]`` about the centre of mass commanded over the sample's first physics step),
    ``center_clearance`` and ``geometric_clearance`` (n, n_obs), ``margin`` (n, n_obs: exact
    first-stage safety margin of the plan), ``slack`` (n, n_obs: largest over the horizon),
    ``violation`` (n), ``prediction_error`` (n: ``|z_pred(k|k-1) - Phi(xbar_k)|_inf``, NaN at k = 0),
    ``ok``, ``used_slack``, ``budget_cut`` (n: the solver stopped at its wall-time budget), ``fallback``
    (n strings: "" or what replaced the solver's plan, :data:`FALLBACK_KINDS`), ``rejected`` (n: "" or why,
    :data:`REJECTIONS`), ``error`` (n: "" or what a user's controller raised or returned instead of its
    output, one line), ``traceback`` (n: that error's traceback where it is first seen, else ""), ``terminal_cbf``
    (n: Theorem 1's terminal CBF condition held at the plan's terminal state), ``status``, ``iterations``,
    ``qp_iterations``, ``solve_time``, ``qp_time`` (the part of ``solve_time`` in QP solves; NaN where not
    measured), ``step_time`` (the controller's compute: reading the state, its solve, the DFL law) and
    ``physics_time`` (the sample's physics steps, the DFL law excluded) [s], ``plan_position`` (n, N+1, 3):
    the MPC's predicted path, ``constrained_radius`` (n, n_obs: the radius each obstacle was constrained at in the
    sample, at its stage 0: the real radius, the inflation and any chance margin of the covariance tightening).
    Physics rate, one row per step (``m``), after the step: ``t_physics``, ``pose`` (m, 7: the vehicle
    body frame's origin and quaternion w x y z, the free joint's ``qpos``; :attr:`com_position` is the
    centre of mass's), ``ctrl`` (m, n_actuators: the controls written, before
    MuJoCo clamps them), ``contacts`` (m: vehicle-obstacle contacts), ``obstacle_position`` (m, n_obs, 3: each
    obstacle's centre at the step's end, the pose's time; a static obstacle's is its centre).
    ``start_pose`` (7,) is the pose before the first step; ``com`` (3,) the centre of mass in the body frame.
    """

    t: np.ndarray
    xbar: np.ndarray
    z: np.ndarray
    v: np.ndarray
    u: np.ndarray
    center_clearance: np.ndarray
    geometric_clearance: np.ndarray
    margin: np.ndarray
    slack: np.ndarray
    violation: np.ndarray
    prediction_error: np.ndarray
    ok: np.ndarray
    used_slack: np.ndarray
    budget_cut: np.ndarray
    fallback: np.ndarray
    rejected: np.ndarray
    error: list
    traceback: list
    terminal_cbf: np.ndarray
    status: list
    iterations: np.ndarray
    qp_iterations: np.ndarray
    solve_time: np.ndarray
    qp_time: np.ndarray
    step_time: np.ndarray
    physics_time: np.ndarray
    plan_position: np.ndarray
    constrained_radius: np.ndarray
    t_physics: np.ndarray
    pose: np.ndarray
    ctrl: np.ndarray
    contacts: np.ndarray
    obstacle_position: np.ndarray
    start_pose: np.ndarray
    com: np.ndarray

    @classmethod
    def empty(
        cls,
        n: int,
        m: int,
        n_obs: int,
        horizon: int,
        start_pose: np.ndarray,
        com: Any,
        n_ctrl: int = 4,
        centres: np.ndarray | None = None,
    ) -> Trace:
        """An unfilled trace; ``obstacle_position`` holds ``centres`` (n_obs, 3: the static centres) at every step."""

        def f(*shape):
            return np.full(shape, np.nan)

        return cls(
            t=f(n),
            xbar=f(n, 14),
            z=f(n, 14),
            v=f(n, 4),
            u=f(n, 4),
            center_clearance=f(n, n_obs),
            geometric_clearance=f(n, n_obs),
            margin=f(n, n_obs),
            slack=f(n, n_obs),
            violation=f(n),
            prediction_error=f(n),
            ok=np.zeros(n, bool),
            used_slack=np.zeros(n, bool),
            budget_cut=np.zeros(n, bool),
            fallback=np.full(n, "", dtype="<U8"),
            rejected=np.full(n, "", dtype="<U16"),
            error=[""] * n,
            traceback=[""] * n,
            terminal_cbf=np.zeros(n, bool),
            status=[""] * n,
            iterations=np.zeros(n, int),
            qp_iterations=np.zeros(n, int),
            solve_time=f(n),
            qp_time=f(n),
            step_time=f(n),
            physics_time=f(n),
            plan_position=f(n, horizon + 1, 3),
            constrained_radius=f(n, n_obs),
            t_physics=f(m),
            pose=f(m, 7),
            ctrl=f(m, n_ctrl),
            contacts=np.zeros(m, int),
            obstacle_position=np.broadcast_to(
                np.zeros((n_obs, 3)) if centres is None else np.asarray(centres, dtype=float), (m, n_obs, 3)
            ).copy(),
            start_pose=np.asarray(start_pose),
            com=np.asarray(com, dtype=float),
        )

    def truncated(self, n: int, m: int) -> Trace:
        """The first ``n`` samples and ``m`` physics steps."""
        out = {}
        for name, val in vars(self).items():
            if name in ("start_pose", "com"):
                out[name] = val
            else:
                out[name] = val[:m] if name in PHYSICS_ARRAYS else val[:n]
        return Trace(**out)

    @property
    def position(self) -> np.ndarray:
        return self.pose[:, :3]

    @property
    def quaternion(self) -> np.ndarray:
        return self.pose[:, 3:]

    @property
    def com_position(self) -> np.ndarray:
        """The centre of mass's position at every physics step (m, 3): ``p + R(q) com``."""
        from ..model.readout import com_positions  # CasADi's module: not loaded for readers that never ask

        return com_positions(self.pose, self.com)


#: The trace's physics-rate arrays (one row per physics step).
PHYSICS_ARRAYS = ("t_physics", "pose", "ctrl", "contacts", "obstacle_position")
#: The trace's arrays that measure the machine, not the run (wall times per sample [s]).
TIMING_ARRAYS = ("solve_time", "qp_time", "step_time", "physics_time")
#: What can replace a solver's plan, as the trace and the log hold it (vtol_mj.control.options.Fallback).
FALLBACK_KINDS = tuple(kind.value for kind in Fallback if kind)
#: Why the fallback chain replaced a plan (vtol_mj.control.options.Rejection).
REJECTIONS = tuple(why.value for why in Rejection if why)


class Recorder:
    """Where a run streams its trace; this base records nothing (the API's default)."""

    def begin(self, info: dict[str, Any]) -> None:
        """Called once before the first sample with the run's description."""

    def sample(self, trace: Trace, k: int, steps: slice) -> None:
        """Called after sample ``k`` and its physics steps ``steps`` are filled in ``trace``."""

    def end(self, summary: Summary) -> None:
        """Called once with the summary, however the run ended."""
