"""The vehicle as the controller knows it: mass, inertia, centre of mass and actuation.

Nothing here is typed in: :func:`vtol_mj.sim.identify.identify` reads every field from the
compiled MuJoCo model of the vehicle flown (a preset of ``models/`` or a user's MJCF), and
``tests/test_vehicle.py`` checks the model built from it against MuJoCo's own dynamics.

The controller's input is the wrench about the centre of mass ``w = [T, tau_x, tau_y, tau_z]``
(thrust [N] along body z, torques [N m] in body axes). The actuators' controls ``c`` (one per
MuJoCo actuator: a rotor's thrust, or one channel of a wrench set) make it through the
allocation matrix ``B`` (4, n_actuators)::

    w = B c,        c = B^+ w    (B^+ the Moore-Penrose inverse; B^-1 for four actuators)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

#: Standard gravity [m/s^2]; the only copy in the package (MuJoCo's default too).
GRAVITY = 9.81

Matrix = tuple[tuple[float, ...], ...]


@dataclass(frozen=True)
class Vehicle:
    """Rigid-body parameters and actuation of one quadrotor, in the free body's frame.

    Attributes
    ----------
    name : str
        The preset's name, or the MJCF file's.
    mass : float
        Total mass m [kg] (every body of the vehicle).
    inertia : tuple (3, 3)
        Inertia tensor ``J`` about the centre of mass in body axes [kg m^2]; off-diagonal terms
        where the principal axes are not the body axes.
    com : tuple (3,)
        Centre of mass in the body frame (the frame MuJoCo's free joint moves) [m].
    allocation : tuple (4, n)
        ``B``: the wrench about the centre of mass per unit control of each actuator.
    ctrl_range : tuple (n, 2)
        Each actuator's control range as MuJoCo clamps it.
    actuators : tuple of str
        The actuators' names, in MuJoCo's order (the columns of ``B``).
    source : str
        Where the numbers come from.
    """

    name: str
    mass: float
    inertia: Matrix
    com: tuple[float, float, float]
    allocation: Matrix
    ctrl_range: Matrix
    actuators: tuple[str, ...]
    source: str

    @cached_property
    def J(self) -> np.ndarray:
        """Inertia tensor about the centre of mass, body axes (3, 3)."""
        return np.array(self.inertia, dtype=float)

    @cached_property
    def B(self) -> np.ndarray:
        """Allocation matrix (4, n): controls to ``[T, tau_x, tau_y, tau_z]`` about the centre of mass."""
        return np.array(self.allocation, dtype=float)

    @cached_property
    def B_pinv(self) -> np.ndarray:
        """``B^+`` (n, 4): the wrench to the controls (``B^-1`` when square)."""
        B = self.B
        return np.linalg.inv(B) if B.shape[0] == B.shape[1] else np.linalg.pinv(B)

    @cached_property
    def ranges(self) -> np.ndarray:
        """Control ranges (n, 2)."""
        return np.array(self.ctrl_range, dtype=float)

    @property
    def n_actuators(self) -> int:
        return len(self.actuators)

    @property
    def hover_thrust(self) -> float:
        """Thrust that balances gravity, ``m g`` [N]."""
        return self.mass * GRAVITY

    @property
    def hover_ctrl(self) -> np.ndarray:
        """The controls of hover: ``B^+ [m g, 0, 0, 0]`` (n,)."""
        return self.to_ctrl(np.array([self.hover_thrust, 0.0, 0.0, 0.0]))

    def wrench(self, ctrl: np.ndarray) -> np.ndarray:
        """``w = B c`` for controls (..., n): (..., 4)."""
        return np.asarray(ctrl) @ self.B.T

    def to_ctrl(self, wrench: np.ndarray) -> np.ndarray:
        """``c = B^+ w`` for wrenches (..., 4): (..., n)."""
        return np.asarray(wrench) @ self.B_pinv.T
