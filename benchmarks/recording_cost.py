"""What recording costs a run: the same scenario without a recorder, with MCAP only (``--no-rrd``)
and with MCAP + Rerun, side by side, interleaved so that drift affects every mode alike.

Two measurements:

* ``run()``: wall time of one ``vtol_mj.run`` call (setup, closed loop, summary, waiting for the
  log writer to finish both files) in a warm process — the writer's start-up overlaps only the
  run's setup, the strictest case;
* ``vtol-mj run``: wall time of the command a user types, a fresh process each time (the CLI
  starts the writer before it reads the scenario). Its no-recording mode is the same command with the
  recorder replaced by the base ``Recorder``, which records nothing (and starts no writer).

Both print, per mode, the closed loop's real-time factor (the summary's ``real_time_factor``: simulated time over
the loop's wall time) at the median with its range: the loop as fast as it runs with each recording beside it.

Run: python benchmarks/recording_cost.py [SCENARIO] [--repeat K]
"""

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import vtol_mj
from vtol_mj.io.writer import McapRecorder

#: ``vtol-mj run`` with the recorder replaced by one that records nothing.
UNRECORDED_CLI = """
import sys
import vtol_mj.io.writer
from vtol_mj.sim.trace import Recorder

class Unrecorded(Recorder):
    error = None
    def __init__(self, directory, rrd=True): self.directory = directory
    def open(self, directory): self.directory = directory
    def close(self): pass

vtol_mj.io.writer.McapRecorder = Unrecorded
from vtol_mj.cli import main
sys.exit(main())
"""


def in_process(scenario, recorder_factory) -> tuple[float, float]:
    """Wall time of one ``vtol_mj.run`` call and its closed loop's real-time factor."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        result = vtol_mj.run(scenario, recorder=recorder_factory(Path(tmp)))
        return time.perf_counter() - t0, result.summary.real_time_factor


def end_to_end(scenario_path: str, mode: str) -> tuple[float, float]:
    """Wall time of one ``vtol-mj run`` process and its closed loop's real-time factor (its ``--json`` summary)."""
    with tempfile.TemporaryDirectory() as tmp:
        args = ["run", scenario_path, "--out", tmp, "--json"] + (["--no-rrd"] if mode == "mcap" else [])
        cmd = (
            [sys.executable, "-c", UNRECORDED_CLI, *args]
            if mode == "none"
            else [sys.executable, "-m", "vtol_mj.cli", *args]
        )
        t0 = time.perf_counter()
        done = subprocess.run(cmd, check=False, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        try:
            summary = json.loads(done.stdout)
        except ValueError:  # a failed run measures nothing: say why and stop
            sys.exit(f"recording_cost: {' '.join(args)} ({mode}) failed with {done.returncode}: {done.stderr.strip()}")
        return wall, summary["real_time_factor"]


def report(title: str, rounds: dict[str, list[tuple[float, float]]]) -> None:
    """Median wall time per mode, the overhead as the median (and quartiles) over rounds of the round's own ratio
    to its no-recording run (robust to this VM's drift between rounds), and the loop's real-time factor."""
    print(f"{title}\n  {'mode':18s} {'median wall [s]':>16s} {'overhead':>9s}  {'quartiles':>15s}  "
          f"{'real-time factor: median (range)':>32s}")  # fmt: skip
    for mode, label in (("none", "no recording"), ("mcap", "MCAP (--no-rrd)"), ("rrd", "MCAP + RRD")):
        walls, rtfs = [w for w, _ in rounds[mode]], [r for _, r in rounds[mode]]
        ratios = [100 * (t / t0 - 1) for t, (t0, _) in zip(walls, rounds["none"])]
        q1, _, q3 = statistics.quantiles(ratios, n=4) if len(ratios) > 1 else ratios * 3
        print(
            f"  {label:18s} {statistics.median(walls):16.3f} {statistics.median(ratios):8.1f}%  "
            f"{q1:6.1f}% ..{q3:5.1f}%  {statistics.median(rtfs):17.1f} ({min(rtfs):.1f}-{max(rtfs):.1f})"
        )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenario", nargs="?", default=str(Path(__file__).parents[1] / "scenarios" / "paper.toml"))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    try:
        sc = vtol_mj.load_scenario(args.scenario)
    except vtol_mj.ScenarioError as err:
        sys.exit(f"recording_cost: {err}")
    vtol_mj.run(sc, duration=1.0)  # warm the DFL build cache
    factories = {
        "none": lambda d: None,
        "mcap": lambda d: McapRecorder(d, rrd=False),
        "rrd": lambda d: McapRecorder(d, rrd=True),
    }
    warm: dict[str, list[tuple[float, float]]] = {mode: [] for mode in factories}
    cold: dict[str, list[tuple[float, float]]] = {mode: [] for mode in factories}
    for _ in range(args.repeat):  # each round runs every mode once, so drift affects all alike
        for mode, factory in factories.items():
            warm[mode].append(in_process(sc, factory))
    report(f"run() in a warm process, {args.repeat} rounds", warm)
    for _ in range(args.repeat):
        for mode in factories:
            cold[mode].append(end_to_end(args.scenario, mode))
    report(f"vtol-mj run (a fresh process each), {args.repeat} rounds", cold)


if __name__ == "__main__":
    main()
