"""A user's own controller, guarded in CI by ``vtol-mj check`` (this folder's README).

The MPC's terminal LQR aimed at the goal, its target moved to a detour point beside any constrained sphere
that lies on the straight way there: ``v = clip(-K (z - z_target))``. The protocol: ``vtol_mj.control.protocol``.
"""

import numpy as np

from vtol_mj import Context, Observation

#: Distance [m] kept beyond the constrained (inflated) sphere at the detour point.
MARGIN = 1.2


class DetourLqr:
    output = "v"  # the chains' input (snap of x, y, z; yaw acceleration), turned into thrust by the DFL law

    def __init__(self, context: Context):
        self.problem = context.problem

    def __call__(self, obs: Observation) -> np.ndarray:
        p, target = obs.z[[0, 4, 8]], obs.z_ref.copy()
        way = obs.goal - p
        span = float(np.dot(way, way))
        now = obs.constrained.at(0)  # the spheres as they are now (moving or tightened ones: stage-wise over the plan)
        for c, r in zip(now.centers, now.radii):
            s = float(np.dot(c - p, way)) / max(span, 1e-12)  # where the centre projects onto the way, 0..1
            if 0.0 < s < 1.0 and np.linalg.norm(p + s * way - c) < r + MARGIN:
                left = np.cross([0.0, 0.0, 1.0], way)
                left /= max(float(np.linalg.norm(left)), 1e-12)
                target[[0, 4, 8]] = c + (r + MARGIN) * (left + way / np.sqrt(max(span, 1e-12)))
                break
        return self.problem.terminal_law(obs.z, target)
