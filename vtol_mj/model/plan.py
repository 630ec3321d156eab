"""One controller solution, whatever produced it: the plan the loop flies, checks and logs."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .problem import MpcProblem, exact_violation
from .safety import Spheres
from .state import N_X, N_Z, Z_POSITION


@dataclass
class Plan:
    """One solution of any controller: the cascade's MPC backends, the baselines, a user's controller.

    Attributes
    ----------
    v : ndarray (N, 4)
        The input sequence: for the cascade ``v`` of the chains (snap of x, y, z [m/s^4], yaw
        acceleration [rad/s^2]); for a direct controller (``nmpc``) the actuator command
        ``u = [thrust N, u2, u3, u4]``. ``v[0]`` is held over the sample.
    slack, margin : ndarray (N, n_obs)
        Slack on the scaled safety rows [m]; exact safety margins of the plan
        (:func:`~vtol_mj.model.safety.constraint_margin`) [m^2].
    violation : float
        Worst exact violation (>= 0) of the safety margins and the state bounds.
    status : str
        The solver's word; ``ok`` whether it succeeded.
    iterations, qp_iterations : int
        Outer (SCP / NLP) and inner (QP) iterations.
    solve_time : float
        [s].
    qp_time : float
        [s] of ``solve_time`` spent in the QP solves (the fast path's; NaN where not measured).
    z : ndarray (N+1, 14)
        Predicted chain states from the measured ``z_0`` (the cascade; empty for a direct controller).
    x : ndarray (N+1, 12)
        Predicted rigid-body states from the measured ``x_0`` (a direct controller; else empty).
    terminal_slack : float
        Largest slack on the bound and terminal rows.
    softened : bool
        The hard problem failed and a softened one was solved (even if its slack came out 0).
    budget_cut : bool
        The solver stopped iterating at its wall-time budget (the fast path's ``time_budget``).
    fallback : str
        "" for the solver's own plan, else what replaced it
        (:class:`~vtol_mj.control.options.Fallback`: ``exact``, the checked path's exact solve, or a
        link of :class:`~vtol_mj.control.fallback.FallbackChain`).
    rejected : str
        Why the fallback chain replaced the solver's plan (:class:`~vtol_mj.control.options.Rejection`), or "".
    error : str
        A user's controller failed at this sample: what it raised or returned, one line ("" otherwise).
    traceback : str
        That failure's traceback, the first time the same error is seen ("" otherwise).
    """

    v: np.ndarray
    slack: np.ndarray
    margin: np.ndarray
    violation: float
    status: str
    iterations: int
    qp_iterations: int
    solve_time: float
    ok: bool
    z: np.ndarray = field(default_factory=lambda: np.zeros((0, N_Z)))
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, N_X)))
    terminal_slack: float = 0.0
    softened: bool = False
    budget_cut: bool = False
    qp_time: float = math.nan
    fallback: str = ""
    rejected: str = ""
    error: str = ""
    traceback: str = ""

    @property
    def used_slack(self) -> bool:
        """Whether the constraints (safety, bounds or terminal) could only be met with slack."""
        return bool(self.softened or self.slack.max(initial=0.0) > 0.0 or self.terminal_slack > 0.0)

    @property
    def positions(self) -> np.ndarray:
        """The planned path ``p_0..p_N`` (N+1, 3)."""
        return self.z[:, list(Z_POSITION)] if len(self.z) else self.x[:, :3]


def shift(plan: Plan, problem: MpcProblem, z_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Shift a cascade plan by one sample, extending it with the LQR gain (terminal law)."""
    v_last = problem.terminal_law(plan.z[-1], z_ref)
    z = np.vstack([plan.z[1:], problem.A @ plan.z[-1] + problem.B @ v_last])
    v = np.vstack([plan.v[1:], v_last])
    return z, v


def one_step_plan(problem: MpcProblem, z0: np.ndarray, v: np.ndarray, spheres: Spheres | None = None,
                  **fields) -> Plan:  # fmt: skip
    """The plan of a controller that gives one input ``v`` (4,) and no horizon (the CBF-QP filter, a
    user's ``"v"`` controller): ``z = [z_0, A_d z_0 + B_d v]`` with its exact margins (against the sample's
    ``spheres``, stages 0 and 1 if stage-wise; None: ``problem.spheres``)."""
    z = np.vstack([z0, problem.A @ z0 + problem.B @ v])
    margin, violation = exact_violation(problem, z, spheres=spheres)
    return Plan(v[None, :], np.zeros_like(margin), margin, violation, z=z, **fields)


def shift_stages(x: np.ndarray, widths: tuple[int, ...], N: int) -> np.ndarray:
    """Stage-major blocks shifted by one stage, the last repeated (a warm start's multipliers).

    ``x`` holds one block of ``N * w`` entries per ``w`` in ``widths``, each ``(b_0, ..., b_{N-1})``
    with ``b_k`` of ``w`` entries; each becomes ``(b_1, ..., b_{N-1}, b_{N-1})``.
    """
    blocks = [b.reshape(N, -1) for b in np.split(x, np.cumsum([N * w for w in widths])[:-1])]
    return np.concatenate([np.vstack([b[1:], b[-1:]]).ravel() for b in blocks])
