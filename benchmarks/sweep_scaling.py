"""How a sweep scales with workers: the same campaign (noisy runs of a scenario) run by
``vtol-mj sweep`` on 1 and on K workers, one after the other, wall time of the whole command and
the ratio; the rows must agree (timing fields aside).

Run: python benchmarks/sweep_scaling.py [SCENARIO] [--seeds A:B] [--duration S] [--workers K]
"""

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from vtol_mj.sim.metrics import is_timing


def sweep(scenario: str, seeds: str, duration: float, workers: int, out: Path) -> tuple[float, list[dict]]:
    cmd = [
        sys.executable,
        "-m",
        "vtol_mj.cli",
        "sweep",
        scenario,
        "--grid",
        "noise_var=0.05",
        "--grid",
        f"duration={duration}",
        "--seeds",
        seeds,
        "--workers",
        str(workers),
        "--out",
        str(out),
    ]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    wall = time.perf_counter() - t0
    if done.returncode not in (0, 1):  # 1: the sweep ran, some runs did not reach the goal
        sys.exit((done.stderr.strip().splitlines() or [f"vtol-mj sweep exited {done.returncode}"])[-1])
    rows = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    rows = sorted(({k: v for k, v in r.items() if not is_timing(k)} for r in rows), key=lambda r: r["task"])
    return wall, rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(Path(__file__).parents[1] / "scenarios" / "paper.toml"))
    ap.add_argument("--seeds", default="0:24")
    ap.add_argument("--duration", type=float, default=5.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        one, rows_one = sweep(args.scenario, args.seeds, args.duration, 1, Path(tmp) / "one")
        many, rows_many = sweep(args.scenario, args.seeds, args.duration, args.workers, Path(tmp) / "many")
    print(f"{len(rows_one)} runs of {args.duration:g} s (noise 0.05, seeds {args.seeds}):")
    print(f"  1 worker   {one:7.1f} s")
    print(f"  {args.workers} workers  {many:7.1f} s   speed-up {one / many:.2f}x")
    print(f"  rows identical (timings aside): {rows_one == rows_many}")


if __name__ == "__main__":
    main()
