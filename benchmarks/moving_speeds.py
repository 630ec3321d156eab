"""Moving obstacles against their speed: each bundled moving scenario (crossing, head-on, overtaking) flown at
a range of obstacle speeds by MPC-CBF, MPC-ED and the CBF-QP (and MPC-CBF knowing only the observed centres,
``obstacle_model = "constant-velocity"``), side by side in one run on the sweep's executor; per scenario and
method the minimum geometric clearance at each speed, the lowest speed at which it collides, and whether the
summary warned that the collision was certain (no acceleration within the vehicle's agility avoids it).

The speed scales the scenario's motion and keeps its timing: the crossing and the head-on sphere pass the
paper's obstacle centre (3.5, 3.5, 0) at t = 2.6 s (the paper run's minimum-clearance time) at every speed, and
the overtaking sphere's path keeps its knots, its times divided by the speed ratio (it passes the start at
1.41 s x 3 / speed).

Run: python benchmarks/moving_speeds.py [--speeds 0.5,1,2,3,4,6,8] [--workers 2] [--duration 20] --out FILE.json
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

from vtol_mj.sim.scenario import load_scenario
from vtol_mj.studies import sweep

#: The meeting point and time of the crossing and head-on spheres: the paper's obstacle centre, at the paper
#: run's minimum-clearance time.
MEET, T_MEET = np.array([3.5, 3.5, 0.0]), 2.6
#: The row fields kept.
FIELDS = ("outcome", "contacts", "min_geometric_clearance", "min_center_clearance", "time_to_goal", "fallbacks",
          "warnings")  # fmt: skip
#: The methods: label, the overrides.
METHODS = (
    ("MPC-CBF", {"controller.safety": "cbf", "controller.solver": "rti"}),
    ("MPC-CBF (cv)", {"controller.safety": "cbf", "controller.solver": "rti",
                      "controller.obstacle_model": "constant-velocity"}),
    ("MPC-ED", {"controller.safety": "ed", "controller.solver": "rti"}),
    ("CBF-QP", {"controller.safety": "cbf", "controller.solver": "cbf-qp"}),
)  # fmt: skip


def motion_at(base, speed: float) -> dict:
    """The overrides that fly ``base``'s obstacle at ``speed`` [m/s] with its timing kept."""
    ob = base.obstacles[0]
    if ob.velocity is not None:
        direction = np.array(ob.velocity) / np.linalg.norm(ob.velocity)
        v = speed * direction
        return {
            "obstacles.0.center": [float(x) for x in MEET - T_MEET * v],
            "obstacles.0.velocity": [float(x) for x in v],
        }
    knots = np.array(ob.path, dtype=float)
    length = np.linalg.norm(np.diff(knots[:, 1:], axis=0), axis=1)
    scale = float(length.sum() / (knots[-1, 0] - knots[0, 0])) / speed  # the path's own speed over this one
    knots[:, 0] *= scale
    return {"obstacles.0.path": knots.tolist()}


def collided(row: dict) -> bool:
    """A run that collided: outcome ``collided`` or any contact step."""
    return row.get("outcome") == "collided" or (row.get("contacts") or 0) > 0


def certain(row: dict) -> str:
    """`` (T s)``: the time from which the run's summary warned that the collision was certain, or ``""``."""
    found = re.search(r"certain from t = ([0-9.]+) s", " ".join(json.loads(row.get("warnings") or "[]")))
    return f" ({float(found.group(1)):.2f} s)" if found else ""


def keep(rows: dict[str, dict]):
    """A sweep's ``on_row`` that keeps each row under its task id in ``rows``."""

    def on_row(row: dict) -> None:
        rows[row["task"]] = row

    return on_row


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--speeds", default="0.5,1,2,3,4,6,8")
    ap.add_argument("--scenarios", default="moving-crossing,moving-head-on,moving-overtaking")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    speeds = [float(s) for s in args.speeds.split(",")]
    rows: list[dict] = []
    t0 = time.perf_counter()
    for name in args.scenarios.split(","):
        base = load_scenario(name)
        runs = [(label, s, {**overrides, **motion_at(base, s), "duration": args.duration})
                for label, overrides in METHODS for s in speeds]  # fmt: skip
        got: dict[str, dict] = {}
        tasks = [(config, base.noise.seed) for _, _, config in runs]
        sweep.execute(tasks, base, workers=args.workers, dask=None, log_dir=None, on_row=keep(got))
        for (label, speed, config), (_, seed) in zip(runs, tasks):
            r = got[sweep.task_id(config, seed)]
            rows.append({"scenario": name, "method": label, "speed": speed, "collided": collided(r),
                         **{k: r.get(k) for k in FIELDS}})  # fmt: skip
        print(f"{name}: {len(got)} runs in {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    Path(args.out).write_text(json.dumps({"speeds": speeds, "rows": rows, "wall_s": wall}, indent=1) + "\n")
    print(f"| scenario | method | {' | '.join(f'{s:g} m/s' for s in speeds)} | first collides at |")
    print(f"| --- | --- | {' | '.join('---' for _ in speeds)} | --- |")
    for name in args.scenarios.split(","):
        for label, _ in METHODS:
            mine = [r for r in rows if r["scenario"] == name and r["method"] == label]
            cells = [f"{r['min_geometric_clearance']:.3f}" + (" x" if r["collided"] else "") + certain(r) for r in mine]
            first = next((f"{r['speed']:g} m/s" for r in mine if r["collided"]), "-")
            print(f"| `{name}` | {label} | {' | '.join(cells)} | {first} |")
    print(f"({len(rows)} runs in {wall:.0f} s; x: collided; (t s): from t on no acceleration within the vehicle's "
          f"derived agility avoided the collision, the summary's warning)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
