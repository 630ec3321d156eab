"""The falsification rate, ARCH-COMP style: each optimizer over R repetitions (optimizer seeds 0..R-1) with one
budget, side by side in one run; per optimizer the falsification rate, the median (and mean) number of
simulations to the first falsification over the falsified repetitions, and the best robustness found (its
median and minimum over the repetitions). One curve per optimizer and repetition in ``convergence.png``.

Each repetition is a ``vtol-mj falsify`` into DIR/OPTIMIZER-sSEED (run in this process; an interrupted
measurement goes on where it stopped when started again with the same arguments: every repetition resumes
its journal). ``--until-falsified`` ends a repetition at the batch that falsified (what the simulations to
the first falsification need); without it every repetition spends the whole budget (the worst robustness).

Run: python benchmarks/falsify_rate.py SCENARIO --budget 100 --reps 10 [--optimizers random,tpe,cma]
     [--batch 8] [--workers 2] [--until-falsified] --out DIR
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

from vtol_mj.studies import falsify


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario")
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--optimizers", default="random,tpe,cma")
    ap.add_argument("--batch", type=int, default=falsify.DEFAULT_BATCH)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--until-falsified", action="store_true", dest="until")
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    problem = falsify.load_problem(args.scenario)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    names = args.optimizers.split(",")
    results: dict[str, list[falsify.FalsifyResult]] = {n: [] for n in names}
    t0 = time.perf_counter()
    for rep in range(args.reps):  # interleaved: the machine's load falls on every optimizer alike
        for name in names:
            folder = out / f"{name}-s{rep}"
            r = falsify.run_falsify(problem, budget=args.budget, optimizer=name, seed=rep, batch=args.batch,
                                    out=folder, resume=(folder / "falsify.json").exists(), workers=args.workers,
                                    dask=None, stop=lambda: False, progress=lambda *a: None,
                                    until_falsified=args.until)  # fmt: skip
            results[name].append(r)
            print(f"{name} seed {rep}: {r.line()}", file=sys.stderr, flush=True)
    wall = time.perf_counter() - t0
    table = []
    for name in names:
        rs = results[name]
        firsts = [r.first_falsified for r in rs if r.first_falsified is not None]
        bests = [r.best["robustness"] for r in rs if r.best is not None]
        table.append({
            "optimizer": name,
            "repetitions": len(rs),
            "falsified": len(firsts),
            "rate": len(firsts) / len(rs),
            "median_sims": statistics.median(firsts) if firsts else None,
            "mean_sims": statistics.fmean(firsts) if firsts else None,
            "simulations": sum(len(r.rows) for r in rs),
            "best_median": statistics.median(bests) if bests else None,
            "best_min": min(bests) if bests else None,
        })  # fmt: skip
    print(f"\n{problem.base.name}: spec {problem.spec.text!r}, budget {args.budget}, batch {args.batch}, "
          f"{args.reps} repetitions (optimizer seeds 0..{args.reps - 1}), {args.workers} workers, "
          f"{wall:.0f} s\n")  # fmt: skip
    print("| optimizer | falsified | rate | median (mean) simulations to first falsification | simulations run "
          "| best robustness: median / min [m] |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- |")
    for t in table:
        sims = f"{t['median_sims']:g} ({t['mean_sims']:.1f})" if t["median_sims"] is not None else "-"
        best = f"{t['best_median']:.4f} / {t['best_min']:.4f}" if t["best_min"] is not None else "-"
        print(f"| {t['optimizer']} | {t['falsified']}/{t['repetitions']} | {t['rate']:.0%} | {sims} | "
              f"{t['simulations']} | {best} |")  # fmt: skip
    curves = {f"{n} s{i}": falsify.curve(r.rows) for n in names for i, r in enumerate(results[n])}
    falsify.plot_convergence(curves, out / "convergence.png", f"{problem.base.name}: {problem.spec.text}")
    (out / "table.json").write_text(json.dumps({"wall_s": wall, "args": vars(args), "table": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
