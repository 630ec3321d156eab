"""An example of flying your own controller in vtol-mj (the protocol: ``vtol_mj.control.protocol``).

The MPC's own terminal LQR on the linear-equivalent chains, aimed at a waypoint beside the first
obstacle that blocks the straight way to the goal, then at the goal: ``v = clip(-K (z - z_target))``.
No horizon and no optimization — a baseline a few lines long that still flies through the harness
with the same clearance metrics, logs, report, bench and sweep as the built-in controllers.

Named in a scenario as ``controller.solver = "waypoint_lqr:WaypointLqr"`` (this file sits beside
the scenario); see ``scenarios/paper-waypoint.toml``.
"""

import numpy as np

from vtol_mj import Context, Observation

#: Extra distance [m] kept beyond the constrained (inflated) sphere.
MARGIN = 1.5


class WaypointLqr:
    output = "v"  # the chains' input: the DFL law turns it into thrust and torques

    def __init__(self, context: Context):
        self.problem = context.problem

    def target(self, obs: Observation) -> np.ndarray:
        """The goal's ``z_ref``, or a waypoint beside and past the first sphere on the straight way to it."""
        p, goal = obs.z[[0, 4, 8]], obs.goal
        way = goal - p
        length = np.linalg.norm(way)
        centers, radii = obs.constrained.centers, obs.constrained.radii
        if centers.ndim == 3:  # moving obstacles: stage-wise (N+1, o, 3); stage 0 is now
            centers, radii = centers[0], radii[0]
        for c, r in zip(centers, radii):
            s = np.dot(c - p, way) / max(length**2, 1e-12)  # where c projects onto the way, 0..1
            if 0.0 < s < 1.0 and np.linalg.norm(p + s * way - c) < r + MARGIN:
                side = np.cross([0.0, 0.0, 1.0], way)  # pass anticlockwise, seen from above
                side = side / max(np.linalg.norm(side), 1e-12)
                z = obs.z_ref.copy()
                z[[0, 4, 8]] = c + (r + MARGIN) * (side + way / length)  # beside and past the sphere
                return z
        return obs.z_ref

    def __call__(self, obs: Observation) -> np.ndarray:
        return self.problem.terminal_law(obs.z, self.target(obs))  # v = clip(-K (z - z_target), v_min, v_max)
