"""Compare MPC-CBF at two values of gamma on the paper's task, through the Python API.

Run: python scenarios/compare_gamma.py [SCENARIO] [GAMMA ...]
"""

import sys
from pathlib import Path

import numpy as np

import vtol_mj


def main() -> None:
    path = Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).with_name("paper.toml")
    gammas = [float(g) for g in sys.argv[2:]] or [0.05, 0.3]
    scenario = vtol_mj.load_scenario(path)
    print(f"{'gamma':>6} {'outcome':>8} {'centre':>8} {'geometric':>10} {'time to goal':>13}  closest at")
    for gamma in gammas:
        result = vtol_mj.run(scenario, gamma=gamma)
        s = result.summary
        closest = int(np.argmin(result.center_clearance.min(axis=1)))
        ttg = "-" if s.time_to_goal is None else f"{s.time_to_goal:.2f} s"
        print(
            f"{gamma:6.2f} {s.outcome.value:>8} {s.min_center_clearance:7.3f}m {s.min_geometric_clearance:9.3f}m "
            f"{ttg:>13}  t = {result.t[closest]:.2f} s, p = {np.round(result.xbar[closest, :3], 2)}"
        )


if __name__ == "__main__":
    main()
