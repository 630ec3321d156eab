"""The built-in controllers' vocabulary: their method names, the libraries each runs on, their settings and
defaults, and the kinds of plan replacement (kept light: no solver imports, so that validating a scenario or
reading a log stays fast).

A method is named for what it computes; the numerical library is a separate setting, as acados separates
``nlp_solver_type = SQP_RTI`` from ``qp_solver``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from enum import StrEnum


class Method(StrEnum):
    """The built-in methods (``controller.solver``).

    ``rti``: the fast path — a real-time iteration of convexified QPs (sequential convexification of the
    safety rows, a bounded number of QPs per sample on ``qp_solver``), each plan checked exactly;
    ``qcqp``: the exact QCQP (the paper's problem, on IPOPT); ``cbf-qp``: the high-order CBF-QP safety filter
    on the chains (a baseline, its QP on OSQP); ``nmpc``: the NMPC with the discrete CBF on the rigid body (a
    baseline, on ``nlp_solver``)."""

    RTI = "rti"
    QCQP = "qcqp"
    CBF_QP = "cbf-qp"
    NMPC = "nmpc"


#: Old method names, still read with a one-line note: they named a library, not the method.
RENAMED = {"osqp": Method.RTI, "ipopt": Method.QCQP}
#: The QP libraries of the real-time iteration (``controller.qp_solver``).
QP_SOLVERS = ("daqp", "osqp")
#: The NLP libraries of the NMPC baseline (``controller.nlp_solver``).
NLP_SOLVERS = ("fatrop", "ipopt")
#: The NMPC baseline's NLP library unless a scenario names one.
NLP_SOLVER = "fatrop"
#: The mark in a plan's status that the fast path stopped iterating at its wall-time budget.
TIME_BUDGET = "(time budget)"


def method_name(name: str) -> str:
    """``name`` with an old method name replaced by its new one (a one-line :class:`FutureWarning` then)."""
    new = RENAMED.get(name)
    if new is None:
        return name
    warnings.warn(f'controller.solver = "{name}" is read as "{new}", its new name (the method, apart from its '
                  f"library: {_library_note(new)})", FutureWarning, stacklevel=2)  # fmt: skip
    return new.value


def _library_note(method: Method) -> str:
    return "controller.qp_solver sets the QP library" if method is Method.RTI else "it runs on IPOPT"


def libraries(solver: str, qp_solver: str, nlp_solver: str, exact_fallback: bool) -> tuple[str | None, str | None]:
    """``(QP library, NLP library)`` that method ``solver`` runs on (None: none; a user's controller: unknown)."""
    if solver == Method.RTI:
        return qp_solver, "ipopt" if exact_fallback else None
    if solver == Method.QCQP:
        return None, "ipopt"
    if solver == Method.CBF_QP:
        return "osqp", None
    if solver == Method.NMPC:
        return None, nlp_solver
    return None, None


@dataclass(frozen=True)
class FastPath:
    """The fast path's settings (a scenario's ``[controller]`` section gives them; these are the defaults of
    both).

    ``qp_solver``: the QP library of each convexification (``daqp``, a dual active-set method, or
    ``osqp``, ADMM); ``scp_iterations``: the cap on convexification iterations per sample — the
    real-time iteration's bounded work, the plan converging over successive samples from the
    shifted one; ``time_budget`` [s]: no further iteration is started when it would end past this
    wall time from the sample's start (its cost estimated by the mean of the iterations so far; off by
    default, inf: a cut depends on the machine's speed, and so would the flown path — the cap and the
    QP iteration limits bound the work deterministically);
    ``exact_fallback``: a plan that fails the exact check is re-solved on IPOPT inside the loop
    (tens of ms); off (the default), it is rejected and the fallback chain replaces it (its own plan
    if the path passes the chain's check, else the shifted, LQR or hover plan).
    """

    qp_solver: str = "daqp"
    scp_iterations: int = 3
    exact_fallback: bool = False
    time_budget: float = math.inf


class Fallback(StrEnum):
    """What replaced a solver's plan (``Plan.fallback``; :data:`NONE` when nothing did): the checked path's exact
    solve (:class:`~vtol_mj.control.checked.CheckedMpc`), or a link of
    :class:`~vtol_mj.control.fallback.FallbackChain`."""

    NONE = ""
    EXACT = "exact"
    OWN = "own"
    SHIFTED = "shifted"
    REPLAN = "replan"
    LQR = "lqr"
    HOVER = "hover"


class Rejection(StrEnum):
    """Why the fallback chain replaced a plan (``Plan.rejected``; :data:`NONE` when it did not): the solver
    failed (its status says how; a non-finite input too), its plan needed more slack than
    ``controller.max_slack``, or a user's controller raised or returned what is not its input (``Plan.error``
    says which)."""

    NONE = ""
    FAILED_SOLVE = "failed solve"
    TOO_MUCH_SLACK = "too much slack"
    CONTROLLER_ERROR = "controller error"
