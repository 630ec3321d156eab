"""Vehicle presets: mass, geometry, inertia and actuator ranges of the quadrotor.

One frozen dataclass per preset; every field carries its unit and its source.
The ``paper`` preset is read from ``models/quadrotor.xml`` (its numbers are written there
only); the scene composer (:mod:`vtol_mj.sim.scene`) writes any preset into the model, and
``tests/test_model.py`` checks the compiled MuJoCo model against the presets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree

import numpy as np

#: Standard gravity [m/s^2]; the only copy in the package (MuJoCo's default too).
GRAVITY = 9.81


@dataclass(frozen=True)
class VehiclePreset:
    """Physical parameters of one quadrotor.

    Inputs follow the paper (Sec. III): ``u1`` is the total thrust [N] along
    body z, and the body torques are ``tau_i = d * u_i`` for i = 2..4, so
    ``u2..u4`` are differential forces [N] acting at arm length ``d``.

    Attributes
    ----------
    name : str
        Preset name used in scenario files (``vehicle.preset``).
    mass : float
        Total mass m [kg].
    arm_length : float
        Distance d from the centre of mass to each rotor [m].
    inertia : tuple of float
        Principal moments of inertia (Ix, Iy, Iz) about the centre of mass [kg m^2].
    thrust_range : tuple of float
        (min, max) total thrust u1 [N].
    torque_input_range : tuple of tuple of float
        (min, max) of u2, u3, u4 [N]; the torque is ``d * u_i`` [N m].
    rotor_radius : float
        Propeller disc radius [m], for the collision geometry.
    source : str
        Where the numbers come from.
    """

    name: str
    mass: float
    arm_length: float
    inertia: tuple[float, float, float]
    thrust_range: tuple[float, float]
    torque_input_range: tuple[tuple[float, float], tuple[float, float], tuple[float, float]]
    rotor_radius: float
    source: str

    @property
    def hover_thrust(self) -> float:
        """Thrust that balances gravity, ``m g`` [N]."""
        return self.mass * GRAVITY

    @property
    def ctrl_range(self) -> np.ndarray:
        """Actuator ranges as a (4, 2) array: thrust, then u2, u3, u4."""
        return np.array([self.thrust_range, *self.torque_input_range], dtype=float)


#: The project's MJCF model; it holds the ``paper`` preset's numbers (the one place they are written).
MODEL_PATH = Path(__file__).resolve().parents[2] / "models" / "quadrotor.xml"
#: Actuator names of the model, in input order: u1 (thrust), u2, u3, u4.
ACTUATORS = ("thrust", "roll", "pitch", "yaw")


def preset_from_mjcf(path: Path, name: str, source: str) -> VehiclePreset:
    """A preset read from the project's MJCF: the base body's ``<inertial>`` (mass, principal
    inertia), the actuators' ``ctrlrange`` and torque gear (the arm length ``d``), the rotor radius
    of the ``rotor`` geom class. ``tests/test_model.py`` checks it against MuJoCo's compiled model."""
    root = ElementTree.parse(path).getroot()
    inertial = root.find(".//body[@name='base']/inertial")
    rotor = root.find(".//default[@class='rotor']/geom")
    actuators = {a.get("name"): a for a in root.iterfind("actuator/general")}
    if inertial is None or rotor is None or set(ACTUATORS) - set(actuators):
        raise ValueError(f"{path}: not the vtol-mj quadrotor model (base inertial, rotor class, actuators)")

    def floats(element, attribute: str) -> list[float]:
        return [float(v) for v in element.get(attribute, "").split()]

    ranges = [floats(actuators[a], "ctrlrange") for a in ACTUATORS]
    return VehiclePreset(
        name=name,
        mass=floats(inertial, "mass")[0],
        arm_length=floats(actuators["roll"], "gear")[3],
        inertia=tuple(floats(inertial, "diaginertia")),  # type: ignore[arg-type]
        thrust_range=tuple(ranges[0]),  # type: ignore[arg-type]
        torque_input_range=tuple(tuple(r) for r in ranges[1:]),  # type: ignore[arg-type]
        rotor_radius=floats(rotor, "size")[0],
        source=source,
    )


# The paper prints no actuator limits: the model's thrust goes up to 4 m g, and its torque inputs are
# wide enough (tau = 0.3 m * 100 N = 30 N m) that the paper's large inertia can still tilt.
PAPER = preset_from_mjcf(
    MODEL_PATH,
    "paper",
    "models/quadrotor.xml: Ali, Hashim, Shen, ACC 2024, Sec. V: m, d and Ix = Iy = Iz as printed; "
    "limits and rotor size are ours (the paper gives none).",
)

REALISTIC = VehiclePreset(
    name="realistic",
    mass=0.7,
    arm_length=0.3,
    # X-frame with four 50 g motor+prop sets at d = 0.3 m: Ix = Iy = 4 m_r (d/sqrt2)^2
    # = 9.0e-3, Iz = 4 m_r d^2 = 1.8e-2, plus about 1e-3 from the hull and battery.
    inertia=(1.0e-2, 1.0e-2, 1.9e-2),
    # Four rotors of 4.5 N each (thrust-to-weight 2.6). Roll/pitch: one rotor pair's
    # full differential, |u| <= 4.5 N. Yaw: drag-to-thrust ratio 0.016 m on all four
    # rotors, |tau_z| <= 0.016 * 2 * 4.5 * 2 = 0.29 N m, u4 = tau_z / d <= 0.96 N.
    thrust_range=(0.0, 18.0),
    torque_input_range=((-4.5, 4.5), (-4.5, 4.5), (-0.96, 0.96)),
    rotor_radius=0.12,
    source="First-principles estimate for a 0.7 kg, 0.3 m-arm X quadrotor with "
    "10-inch propellers (point-mass motors, 4.5 N per rotor, 0.016 m drag ratio).",
)

PRESETS: dict[str, VehiclePreset] = {p.name: p for p in (PAPER, REALISTIC)}
