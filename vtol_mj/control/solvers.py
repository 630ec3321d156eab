"""The numerical libraries as the controllers use them, set up in one place: OSQP for the QPs (the real-time
iteration with ``qp_solver = "osqp"``, the CBF-QP filter), IPOPT through CasADi for the NLPs (the exact QCQP,
the NMPC with ``nlp_solver = "ipopt"``). DAQP is set up by :mod:`vtol_mj.control.qp`, fatrop by
:mod:`vtol_mj.control.nmpc`.

Both libraries catch SIGINT themselves during a solve; a Ctrl-C that lands there is handed back
to Python as a :class:`KeyboardInterrupt`, so the run stops as it would anywhere else.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import osqp
from osqp.interface import SolverStatus

#: The statuses of a usable QP solution (OSQP's words; DAQP's exit flags are mapped onto them).
QP_SOLVED = ("solved", "solved inaccurate")
#: IPOPT's statuses of a usable solution.
IPOPT_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class QpResult:
    """A QP solve, whichever library: the solution ``x`` (the QP's variables), the library's ``status``
    (:data:`QP_SOLVED` if usable) and its ``iterations``."""

    x: np.ndarray
    status: str
    iterations: int


def osqp_setup(P, q, A, l, u, *, eps: float, max_iter: int, **settings: Any) -> osqp.OSQP:
    """An OSQP problem, set up once (afterwards only its values are updated, warm started).

    ``eps_abs = eps_rel = eps``. No polishing: OSQP 1.x prints "Polishing not needed" at every
    solve with an empty active set, whatever ``verbose`` says (osqp/osqp#785), and the exact check
    of a plan catches an inaccurate one. ``settings``: further OSQP settings.
    """
    solver = osqp.OSQP()
    solver.setup(P, q, A, l, u, verbose=False, eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=False,
                 warm_starting=True, **settings)  # fmt: skip
    return solver


def osqp_solve(solver: osqp.OSQP) -> QpResult:
    """Solve; OSQP's own SIGINT listener's catch becomes a KeyboardInterrupt."""
    res = solver.solve(raise_error=False)
    if res.info.status_val == SolverStatus.OSQP_SIGINT:
        raise KeyboardInterrupt("SIGINT")
    return QpResult(res.x, res.info.status, int(res.info.iter))


def ipopt_solver(name: str, nlp: dict, *, tol: float, max_iter: int, **options: Any) -> ca.Function:
    """A CasADi ``nlpsol`` on IPOPT, quiet, warm-started from the given primal and dual point.

    ``warm_start_init_point`` with bound pushes of 1e-6 and ``mu_init = 1e-6``: a solve started
    from the previous solution shifted by one sample takes 2-5 iterations instead of 7-11 cold.
    ``options``: further IPOPT options (without the ``ipopt.`` prefix), overriding these.
    """
    ipopt: dict[str, Any] = {"print_level": 0, "sb": "yes", "tol": tol, "max_iter": max_iter,
                             "warm_start_init_point": "yes", "warm_start_bound_push": 1e-6,
                             "warm_start_mult_bound_push": 1e-6, "warm_start_slack_bound_push": 1e-6,
                             "mu_init": 1e-6, **options}  # fmt: skip
    return ca.nlpsol(name, "ipopt", nlp, {"print_time": False, "ipopt": ipopt})


def ipopt_stats(solver: ca.Function) -> dict[str, Any]:
    """The last solve's statistics; CasADi's stop of IPOPT on SIGINT becomes a KeyboardInterrupt."""
    stats = solver.stats()
    if stats["return_status"] == "User_Requested_Stop":
        raise KeyboardInterrupt("SIGINT")
    return stats
