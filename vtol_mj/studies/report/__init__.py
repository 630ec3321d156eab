"""``vtol-mj report``: the paper's Fig. 1 (a)-(e) reproduced in MuJoCo, with its claims checked.

Runs a set of variants of one base scenario (default ``scenarios/paper.toml``) on both MPC
backends, in parallel processes, and writes ``fig1a.png`` .. ``fig1e.png``, ``report.json`` (one
entry per run) and ``REPORT.md`` (each claim of the paper, the numbers, and whether physics
reproduced it). Its parts: :mod:`.variant` (the backends and the typed variants), :mod:`.runs`
(flying them: typed :class:`~.runs.Run` results, and the noise campaign), :mod:`.figures`,
:mod:`.claims` (each claim decided, and the backends' agreement) and :mod:`.markdown`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from ...control.options import Method
from ...io.channels import strict_json
from .. import campaign
from . import claims, figures, markdown
from .claims import Agreement, Claim
from .runs import Run, run_campaign, run_set
from .variant import METHODS, NOISE_VARIANCE, SOLVERS, Variant, variants

__all__ = ["METHODS", "SOLVERS", "Report", "Run", "Variant", "run_campaign", "run_set", "variants", "write"]


@dataclass(frozen=True)
class Report:
    """What the report found: its runs, each backend's claims, whether the backends agree (None with one), and
    the noise campaign's summary (None if it did not run)."""

    scenario: str
    solvers: tuple[Method, ...]
    runs: list[Run]
    claims: dict[Method, list[Claim]]
    agreement: Agreement | None
    noise_campaign: dict[str, Any] | None

    def as_dict(self) -> dict[str, Any]:
        """``report.json``."""
        return {
            "scenario": self.scenario,
            "solvers": [s.value for s in self.solvers],
            "entries": [r.entry() for r in self.runs],
            "claims": {s.value: [asdict(c) for c in cl] for s, cl in self.claims.items()},
            "backends_agree": None if self.agreement is None else self.agreement.as_dict(),
            "noise_campaign": self.noise_campaign,
        }


def write(runs: list[Run], scenario, inflation: float, out: Path, solvers: tuple[Method, ...] = METHODS,
          noise_campaign: tuple[dict[str, Any], list[dict[str, Any]]] | None = None) -> Report:  # fmt: skip
    """Figures, report.json and REPORT.md from the runs (and the noise campaign's summary and rows)."""
    from ...sim.runner import run
    from ...sim.scenario import with_overrides

    out.mkdir(parents=True, exist_ok=True)
    figures.draw(runs, scenario, inflation, out, solver=solvers[0])
    summary = None
    if noise_campaign is not None:
        summary, rows = noise_campaign
        worst = run(with_overrides(scenario, solver=summary["solver"], noise_var=NOISE_VARIANCE,
                                   seed=summary["worst_seed"]))  # fmt: skip
        campaign.figures(rows, worst, scenario, out, f"noise variance {NOISE_VARIANCE}, fast path")
    report = Report(
        scenario.name,
        solvers,
        runs,
        {solver: claims.check(runs, solver, summary) for solver in solvers},
        claims.agreement(runs, solvers),
        summary,
    )
    (out / "report.json").write_text(strict_json(report.as_dict(), indent=2) + "\n")
    (out / "REPORT.md").write_text(markdown.text(report, inflation))
    return report
