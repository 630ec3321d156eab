"""Clearance regression goldens: the case matrix, and the command that re-records them.

    python tests/golden.py --record      # re-run every case, print old and new side by side, write

Goldens are minimum clearances from real runs (MuJoCo, every physics step). The tests in
``tests/test_regression.py`` compare fresh runs against them within :data:`TOLERANCE`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
GOLDEN = Path(__file__).resolve().parent / "golden" / "clearance.json"
#: |clearance - golden| allowed [m]. A run is deterministic for a given build; across CPUs and
#: library builds, floating point moves the QP solvers' iterates (stopping at 1e-6) and IPOPT's
#: Newton steps by far less than a millimetre of path. 1 cm stays far below the effects the
#: suite must catch: gamma 0.1 -> 0.3 costs 0.35 m of clearance, dropping inflation 0.4 m.
TOLERANCE = 0.01
METRICS = ("min_center_clearance", "min_geometric_clearance")
#: Cases that are one sample path of a noisy closed loop. Such a path is chaotic: a last-bit change
#: anywhere (another CPU's SIMD kernels, a BLAS build) sends it elsewhere — measured: 1e-13 in the LQR
#: gain moved seed 1's clearance by 2.2 cm, OSQP's eps 1e-6 -> 1e-7 moved seed 0's by 0.9 m. Their
#: golden values are recorded for information and their safety (no contact, positive clearance, the
#: outcome) is checked; the clearance *distribution* under noise is a campaign's to measure.
SAMPLE_PATHS = ("paper-cbf-noise-s1-rti", "paper-robust-s1-rti")

#: case name -> (scenario file, overrides, slow)
CASES: dict[str, tuple[str, dict, bool]] = {
    "paper-cbf-rti": ("paper.toml", {}, False),
    "paper-cbf-qcqp": ("paper.toml", {"solver": "qcqp"}, True),
    "paper-ed-rti": ("paper-ed.toml", {}, False),
    "paper-ed-qcqp": ("paper-ed.toml", {"solver": "qcqp"}, True),
    "paper-cbf-N10-g0.05-rti": ("paper.toml", {"horizon": 10, "gamma": 0.05}, False),
    "paper-cbf-noise-s1-rti": ("paper.toml", {"noise_var": 0.05, "seed": 1}, True),
    "paper-robust-s1-rti": ("paper-robust.toml", {"seed": 1}, True),
    "offset-cbf-rti": ("offset.toml", {}, False),
    "multi-cbf-rti": ("multi.toml", {}, False),
    "multi-ed-rti": ("multi.toml", {"safety": "ed"}, False),
    "realistic-cbf-rti": ("realistic.toml", {}, False),
    "paper-cbf-qp": ("paper.toml", {"solver": "cbf-qp"}, False),
    "paper-cbf-nmpc": ("paper.toml", {"solver": "nmpc"}, False),
}


def run_case(name: str) -> dict:
    import vtol_mj

    path, overrides, _ = CASES[name]
    s = vtol_mj.run(vtol_mj.load_scenario(ROOT / "scenarios" / path), **overrides).summary.as_dict()
    return {k: s[k] for k in ("outcome", "contacts", *METRICS)}


def load() -> dict:
    return json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--record", action="store_true", help="re-run every case and overwrite the goldens")
    args = ap.parse_args()
    if not args.record:
        ap.print_help()
        return 2
    old, new = load(), {}
    print(f"{'case':28s} {'metric':24s} {'old':>10s} {'new':>10s} {'change':>9s}")
    for name in CASES:
        new[name] = run_case(name)
        for metric in METRICS:
            o, n = old.get(name, {}).get(metric), new[name][metric]
            change = "" if o is None else f"{n - o:+.4f}"
            print(f"{name:28s} {metric:24s} {'-' if o is None else f'{o:.4f}':>10s} {n:10.4f} {change:>9s}")
    GOLDEN.parent.mkdir(exist_ok=True)
    GOLDEN.write_text(json.dumps(new, indent=2) + "\n")
    print(f"wrote {GOLDEN.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
