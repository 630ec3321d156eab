"""What recording costs a run: the same scenario run without a recorder, with MCAP only
(``--no-rrd``) and with MCAP + Rerun, side by side; wall time of the whole ``run`` call
(closed loop + summary + waiting for the log writer to finish both files).

Run: python benchmarks/recording_cost.py [SCENARIO] [--repeat K]
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import vtol_mj
from vtol_mj.recording import McapRecorder


def timed(scenario, recorder_factory) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        recorder = recorder_factory(Path(tmp))
        t0 = time.perf_counter()
        vtol_mj.run(scenario, recorder=recorder)
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(Path(__file__).parents[1] / "scenarios" / "paper.toml"))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    sc = vtol_mj.load_scenario(args.scenario)
    vtol_mj.run(sc, duration=1.0)  # warm the DFL build cache
    modes = {
        "no recording": lambda d: None,
        "MCAP (--no-rrd)": lambda d: McapRecorder(d, rrd=False),
        "MCAP + RRD": lambda d: McapRecorder(d, rrd=True),
    }
    times = {name: [] for name in modes}
    for _ in range(args.repeat):  # interleaved, so drift affects every mode alike
        for name, factory in modes.items():
            times[name].append(timed(sc, factory))
    base = statistics.median(times["no recording"])
    print(f"{'mode':18s} {'median wall [s]':>16s} {'overhead':>9s}")
    for name, ts in times.items():
        med = statistics.median(ts)
        print(f"{name:18s} {med:16.3f} {100 * (med / base - 1):8.1f}%")


if __name__ == "__main__":
    main()
