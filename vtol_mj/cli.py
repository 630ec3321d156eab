"""Command line: ``vtol-mj run`` (fly one scenario), ``replay`` (a log's Rerun recording or summary), ``report``
(the paper's Fig. 1 in MuJoCo), ``bench`` (the methods timed side by side), ``sweep`` (a Monte Carlo campaign),
``check`` (a clearance regression suite against its goldens) and ``falsify`` (a search for the worst case).

A thin layer over :func:`vtol_mj.run` and :mod:`vtol_mj.studies`: arguments in, one-line errors and exit codes
out. Exit codes: 0 done (``run``: the goal reached with no contact; ``check``: every case held); 1 done otherwise
(``run``: collided, timeout, aborted or controller_error; ``bench --check``: a deadline missed; ``check``: a case
failed or has no golden); 2 invalid input (one line on stderr, nothing written); 130 interrupted (``run``: during
the setup; ``sweep``, ``check``, ``falsify``: stopped before every run was flown, what finished is kept).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import tempfile
import warnings
from datetime import datetime
from pathlib import Path

from . import __version__
from .control.options import NLP_SOLVERS, QP_SOLVERS, Method, method_name


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse prints usage + error otherwise)
        self.exit(2, f"{self.prog}: {message}\n")


def _json(data) -> str:
    """What ``--json`` prints: strict JSON (:func:`vtol_mj.io.channels.strict_json`), indented."""
    from .io.channels import strict_json

    return strict_json(data, indent=2)


def _fmt(v, unit="", digits=3):
    return "n/a" if v is None else f"{v:.{digits}f}{unit}"


#: Width of the printed summary (an 80-column terminal).
WIDTH = 80
#: What each fallback kind did, for the summary's words.
FALLBACK_WORDS = {"exact": "re-solved exactly", "own": "flown as planned after the exact check",
                  "shifted": "flown on the previous plan", "lqr": "flown on the LQR law",
                  "hover": "braked to hover"}  # fmt: skip


#: Why the fallback chain replaced plans, for the summary's words (a noun each).
REJECTION_WORDS = {"too much slack": "plan with too much slack"}


def _plural(n: int, word: str) -> str:
    head, _, tail = word.partition(" with ")  # "plan with too much slack" -> "plans with too much slack"
    return f"{n} {word}" if n == 1 else f"{n} {head}s" + (f" with {tail}" if tail else "")


#: The built-in methods, as the summary names them ({safety}, {N}, {gamma}, {qp}, {nlp}: the libraries).
METHODS = {
    Method.RTI: "MPC-{safety} (the fast path: real-time iteration of QPs on {qp}), N = {N}{gamma}",
    Method.QCQP: "MPC-{safety} (the exact QCQP on {nlp}), N = {N}{gamma}",
    Method.CBF_QP: "CBF-QP safety filter on the chains (baseline, on {qp}){gamma}",
    Method.NMPC: "NMPC with the discrete CBF on the rigid body (baseline, on {nlp}), N = {N}{gamma}",
}
#: The methods whose rows measure an MPC (a prediction's constraint violation and slack).
MPC_METHODS = (Method.RTI, Method.QCQP, Method.NMPC)
#: The libraries by the names their projects give them.
LIBRARY_NAMES = {"daqp": "DAQP", "osqp": "OSQP", "ipopt": "IPOPT", "fatrop": "fatrop"}


def _method(s: dict) -> str:
    """What flew the run, in words: a built-in method with its settings, or the user's controller."""
    gamma = f", gamma = {s['gamma']}" if s["safety"] == "cbf" else ""
    template = METHODS.get(s["solver"])
    if template is None:
        return f"your controller {s['solver']}"
    qp, nlp = (LIBRARY_NAMES.get(s.get(k) or "", s.get(k)) for k in ("qp_solver", "nlp_solver"))
    return template.format(safety=s["safety"].upper(), N=s["horizon"], gamma=gamma, qp=qp, nlp=nlp)


def _summary_lines(s: dict, written: list[Path]) -> list[str]:
    """The readable summary, wrapped to :data:`WIDTH` columns under 18-column labels. Rows that measure an MPC
    (its constraint violation and slack, its solver) are shown for the MPC methods only."""
    kinds = [f"{n} {FALLBACK_WORDS.get(k, k)}" for k, n in s["fallback_kinds"].items() if n]
    reasons = [_plural(n, REJECTION_WORDS.get(why, why)) for why, n in s.get("fallback_reasons", {}).items() if n]
    because = f" because of {' and '.join(reasons)}" if reasons else ""
    fallbacks = f"{_plural(s['fallbacks'], 'plan')} replaced{because} ({', '.join(kinds)})" if kinds else "none"
    mpc = s["solver"] in MPC_METHODS
    model = f"max prediction error {s['max_prediction_error']:.2e}"
    if mpc:
        model += f", max constraint violation {s['max_constraint_violation']:.2e}, max slack {s['max_slack']:.2e}"
    if s["solver"] in METHODS:
        solver = f"{_plural(s['failed_solves'], 'failed solve')}" + (
            f", slack at {_plural(s['slack_steps'], 'sample')}" if mpc else "")  # fmt: skip
    else:
        errors = s.get("controller_errors", 0)
        solver = f"failed at {_plural(errors, 'sample')} (raised, or returned no input)" if errors else "no error"
    rows = [
        ("controller", f"{_method(s)}; vehicle {s['vehicle']}"),
        ("clearance", f"centre {_fmt(s['min_center_clearance'], ' m')}, geometric "
                      f"{_fmt(s['min_geometric_clearance'], ' m')}, {_plural(s['contacts'], 'contact step')}"),
        ("goal", f"final error {_fmt(s['final_position_error'], ' m', 4)} (tolerance "
                 f"{_fmt(s.get('goal_tolerance'), ' m', 2)}), time to goal {_fmt(s['time_to_goal'], ' s', 2)}"),
        ("linear model" if s["solver"] != "nmpc" else "12-state model", model),
        ("solver" if s["solver"] in METHODS else "your controller", solver),
        ("fallbacks", fallbacks),
        ("actuators", _actuators(s)),
        ("physics", _physics(s["physics_settings"])),
        ("timing", f"step {_fmt(s['step_time_ms']['median'], ' ms', 2)} median / "
                   f"{_fmt(s['step_time_ms']['p95'], ' ms', 2)} p95, real-time factor "
                   f"{_fmt(s['real_time_factor'], 'x', 1)}"),
        ("written", _files(written)),
    ]  # fmt: skip
    if chance := s.get("chance_margin"):  # the covariance tightening: its margin on top of the inflation
        rows[2:2] = [("tightening", f"chance margin at stage 0 {chance['min']:.3f}-{chance['max']:.3f} m (median "
                                    f"{chance['median']:.3f} m), on the inflation {s['inflation']:.3f} m")]  # fmt: skip
    rows[2:2] = [("warning", w) for w in s.get("warnings", [])]  # after the clearance: what none could avoid
    head = f"{s['scenario']}: {s['outcome'].upper()}" + (f" ({s['reason']})" if s["reason"] else "")
    lines = _wrap(head, "", "  ")
    for label, text in rows:
        lines += _wrap(text, f"  {label:<16}", " " * 18)
    return lines


def _wrap(text: str, first: str, indent: str) -> list[str]:
    """``text`` in lines of at most :data:`WIDTH` columns, broken after the commas of its clauses, so that
    no clause ("yaw 2%", "max slack 1.2e-08") is split; only a clause longer than a line is broken at
    its spaces."""
    import textwrap

    lines = [first]
    clauses = text.split(", ")
    for k, clause in enumerate(clauses):
        comma = 1 if k + 1 < len(clauses) else 0  # a line that goes on ends with the clause's comma
        if k == 0 or len(lines[-1]) + 2 + len(clause) + comma <= WIDTH:
            lines[-1] += (", " if k else "") + clause
        else:
            lines[-1] += ","
            lines.append(indent + clause)
    return [piece for line in lines
            for piece in textwrap.wrap(line, WIDTH, subsequent_indent=indent, break_long_words=False,
                                       break_on_hyphens=False)]  # fmt: skip


def _files(paths: list[Path]) -> str:
    """Files as ``FOLDER/: a, b, c`` (one folder) or each path (several)."""
    folders = {p.parent for p in paths}
    if len(folders) == 1:
        return f"{folders.pop()}/: " + ", ".join(p.name for p in paths)
    return ", ".join(str(p) for p in paths) or "nothing"


def _print_summary(s: dict, out: Path) -> None:
    written = [out / name for name in ("summary.json", "run.mcap", "run.rrd") if (out / name).exists()]
    print("\n".join(_summary_lines(s, written)))


def _actuators(s: dict) -> str:
    """Per actuator: the largest command as a fraction of its limit, and saturated steps where any."""
    parts = []
    for name, fraction in s["max_actuator_fraction"].items():
        steps = s["actuator_saturated_steps"][name]
        parts.append(f"{name} {_fmt(None if fraction is None else 100 * fraction, '%', 0)}"
                     + (f" (saturated {_plural(steps, 'step')})" if steps else ""))  # fmt: skip
    return "largest command / limit: " + ", ".join(parts)


def _physics(p: dict) -> str:
    """MuJoCo's settings, and what the harness replaced of the vehicle file's."""
    replaced = ", ".join(f"{k} {v}" for k, v in p["replaced_from_vehicle_file"].items())
    return (f"{p['integrator']} at {p['timestep']} s, air density {p['density']} kg/m^3, viscosity "
            f"{p['viscosity']} Pa s" + (f" (the vehicle file's {replaced} replaced)" if replaced else ""))  # fmt: skip


def _default_out(name: str) -> Path:
    """A new folder under ``logs/`` named by the time and the scenario (``-2``, ``-3``, ... if taken)."""
    base = Path("logs") / f"{datetime.now():%Y%m%d-%H%M%S}-{name}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


@contextlib.contextmanager
def _stdout_to_stderr():
    """Send what solver libraries print from C to stdout (OSQP's errors) to stderr while a run runs, so
    stdout carries only vtol-mj's own output (``--json`` stays parseable)."""
    sys.stdout.flush()
    saved = os.dup(1)
    os.dup2(2, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


class _StopOnSignal:
    """Records SIGINT/SIGTERM; the run polls it at every sample and stops cleanly.

    (Raising from the handler is not safe once the run flies: an exception that lands in a finalizer
    is lost.) With ``setup=True`` a signal before :meth:`ready` raises ``KeyboardInterrupt`` instead:
    a long setup (a solver's build) is cut short, and nothing has been written yet.
    """

    def __init__(self, setup: bool = False):
        self.signal: str | None = None
        self._raise = setup
        self._previous = {sig: signal.signal(sig, self._handle) for sig in (signal.SIGINT, signal.SIGTERM)}

    def restore(self) -> None:
        """Put the handlers back that were there before."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def ready(self) -> None:
        """The setup is done: from now on a signal is recorded for the loop to poll."""
        self._raise = False
        if self.signal:
            raise KeyboardInterrupt(self.signal)

    def _handle(self, signum, frame):
        self.signal = signal.Signals(signum).name
        if self._raise:
            raise KeyboardInterrupt(self.signal)

    def __call__(self) -> str | None:
        return f"interrupted ({self.signal})" if self.signal else None


def _cmd_run(args) -> int:
    from .io.writer import McapRecorder

    # The log writer starts first, before the scenario module imports MuJoCo, CasADi and SciPy (0.6 s of CPU): its
    # own imports (Rerun's, 0.4 s) overlap them, so that it keeps up with the run instead of catching up after it.
    # It writes nothing until the run begins (bad input below ends it with no file).
    try:
        recorder = McapRecorder(None, rrd=not args.no_rrd)
    except OSError as err:  # no process can be started here (E2BIG, EAGAIN, ENOMEM): said once the input is read
        return _claim_and_run(args, None, f"cannot start the log writer ({err.strerror or err})")
    try:
        return _claim_and_run(args, recorder)
    finally:
        recorder.close()


def _claim_and_run(args, recorder, unavailable: str | None = None) -> int:
    """``vtol-mj run`` from its scenario to its exit code, recording through the started ``recorder`` (None: it
    could not start, ``unavailable`` says why: the input is checked all the same, then nothing flies)."""
    from .sim.scenario import OVERRIDES, ScenarioError, load_scenario, with_overrides

    try:
        scenario = load_scenario(args.scenario)
        scenario = with_overrides(scenario, "command line", **{k: getattr(args, k, None) for k in OVERRIDES})
    except ScenarioError as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    if recorder is None:
        print(f"vtol-mj: {unavailable}; nothing flown, nothing written", file=sys.stderr)
        return 1
    from .io.outdir import OutDirError, RunFolder

    folder = RunFolder(args.out or _default_out(scenario.name), force=args.force, scenario_dir=scenario.source_dir)
    # SIGINT and SIGTERM end the run cleanly (logs finalized, outcome aborted), also where SIGINT
    # was inherited as ignored (background jobs of non-interactive shells); during the setup they cut it
    # short, nothing written. The previous handlers come back when the command ends.
    stop = _StopOnSignal(setup=True)
    try:
        try:
            staging = folder.open()
        except OutDirError as err:
            print(f"vtol-mj: --out: {err}", file=sys.stderr)
            return 2
        try:
            recorder.open(staging)
            return _fly_run(args, scenario, folder, recorder, stop)
        except OutDirError as err:  # the commit failed: the files stay where the run wrote them
            print(f"vtol-mj: --out: {err}", file=sys.stderr)
            return 1
    except KeyboardInterrupt:  # during the setup (stop.ready not reached): nothing to keep
        folder.discard()
        print(f"vtol-mj: interrupted ({stop.signal or 'SIGINT'}) during the setup; nothing written", file=sys.stderr)
        return 130
    finally:
        stop.restore()


def _fly_run(args, scenario, folder, recorder, stop: _StopOnSignal) -> int:
    """The run proper of ``vtol-mj run``, into the claimed folder's staging copy (the ``recorder``'s folder)."""
    from .io.channels import write_json
    from .sim.metrics import Outcome
    from .sim.scenario import ScenarioError

    out, staging = folder.path, recorder.directory
    from tqdm import tqdm

    from .sim.runner import run

    try:
        with tqdm(
            total=scenario.samples, unit="sample", desc=scenario.name, file=sys.stderr, disable=None, leave=False
        ) as bar:
            with _stdout_to_stderr():
                result = run(scenario, progress=lambda k, n: bar.update(k - bar.n), recorder=recorder, stop=stop,
                             ready=stop.ready)  # fmt: skip
    except ScenarioError as err:  # found while building the scene (e.g. the airframe inside an obstacle)
        recorder.close()
        folder.discard()
        print(f"vtol-mj: {args.scenario}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        recorder.close()
        raise
    except Exception:  # a defect of the harness's own: its traceback, and nothing left behind
        recorder.close()
        folder.discard()
        raise
    summary = result.summary
    try:
        write_json(staging / "summary.json", summary.as_dict())
    except OSError as err:
        print(f"vtol-mj: {out / 'summary.json'} not written: {err.strerror or err}", file=sys.stderr)
    folder.commit()
    if recorder.error:
        print(f"vtol-mj: warning: the logs in {out} are incomplete: {recorder.error}", file=sys.stderr)
    if args.json:
        print(_json(summary.as_dict()))
    else:
        _print_summary(summary.as_dict(), out)
    if summary.controller_errors:
        log = f"; its traceback is in {out / 'run.mcap'}" if (out / "run.mcap").exists() else ""
        print(f"vtol-mj: {summary.reason}{log}", file=sys.stderr)
    return 0 if summary.outcome is Outcome.REACHED and not recorder.error else 1


def _cmd_replay(args) -> int:
    import stat

    from .io.reader import LogError, read_log, summary_from_log
    from .io.rerun import RrdFile
    from .sim.scenario import ScenarioError

    try:
        log = read_log(args.log)
    except LogError as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    target = Path(args.output) if args.output else Path(args.log).with_suffix(".rrd")
    writes = args.output or not args.summary
    if writes:
        # The recording is written beside its target and renamed onto it (rerun.RrdFile): the target may
        # only be a regular file, never the log itself, and one that exists is replaced only with --force.
        subject = f"-o: {target}" if args.output else f"replay would write the recording to {target}, which"
        elsewhere = "" if args.output else ": give -o FILE to write it elsewhere"
        force = ": add --force to overwrite it" + ("" if args.output else ", or -o FILE to write it elsewhere")
        why: str | None = None
        try:
            st = os.stat(target) if target.parent.is_dir() else None
            itself = st is not None and os.path.samestat(st, os.stat(args.log))
        except FileNotFoundError:
            st, itself = None, False
        except OSError as err:
            st, itself, why = None, False, f"{subject}: cannot be checked ({err.strerror})"
        if not target.parent.is_dir():
            why = f"-o: folder {target.parent} does not exist"
        elif itself:
            why = f"{subject} is the log itself{elsewhere}"
        elif st is not None and not stat.S_ISREG(st.st_mode):
            why = f"{subject} is not a regular file (a directory, device, FIFO or socket){elsewhere}"
        elif st is not None and not args.force:
            why = f"{subject} exists{force}"
        if why is None:  # a folder one cannot write in (Rerun's error would come with a second line)
            try:
                fd, probe = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.")
                os.close(fd)
                os.unlink(probe)
            except OSError as err:
                why = f"{'-o: ' if args.output else ''}cannot write in {target.parent} ({err.strerror})"
        if why:
            print(f"vtol-mj: {why}", file=sys.stderr)
            return 2
    try:
        summary = summary_from_log(log).as_dict() if args.summary else None
    except (LogError, ScenarioError) as err:
        print(f"vtol-mj: {args.log}: {err}", file=sys.stderr)
        return 2
    if writes:
        rrd = RrdFile(log.begin, target)
        try:
            rrd.finish(log.trace)
        except (OSError, RuntimeError) as err:  # Rerun's file sink raises RuntimeError for what open() would
            rrd.discard()
            reason = err.strerror if isinstance(err, OSError) and err.strerror else str(err).splitlines()[0]
            print(f"vtol-mj: {'-o: ' if args.output else ''}cannot write {target}: {reason}", file=sys.stderr)
            return 2
    n = len(log.trace.t)
    if log.damage:  # said once the replay has succeeded: a refusal is the one line then
        read = f"salvaged the {n} samples before it" if log.salvaged else f"all {n} samples were read"
        print(f"vtol-mj: warning: {args.log}: {log.damage}; {read}", file=sys.stderr)
    if summary is not None:
        print(_json(summary))
    elif writes:
        print(f"wrote {target} ({n} samples, {len(log.trace.t_physics)} physics steps)")
    return 0


def _cmd_report(args) -> int:
    from tqdm import tqdm

    from .sim.build import constrained_spheres, scene_for
    from .sim.scenario import ScenarioError, load_scenario
    from .studies import campaign, report

    names = [method_name(s.strip()) for s in args.solvers.split(",") if s.strip()]
    bad = [s for s in names if s not in report.SOLVERS]
    if bad or not names:
        print(f"vtol-mj: --solvers: {','.join(bad) or '(empty)'} not in {','.join(report.SOLVERS)}", file=sys.stderr)
        return 2
    solvers = tuple(Method(s) for s in names)
    if args.workers is not None and args.workers < 1:
        print("vtol-mj: --workers: must be >= 1", file=sys.stderr)
        return 2
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    if not scenario.obstacles:  # the report's claims are about avoiding an obstacle
        print(f"vtol-mj: --scenario: {scenario.name} has no obstacle: the report checks how one is avoided",
              file=sys.stderr)  # fmt: skip
        return 2
    seeds = campaign.QUICK_SEEDS if args.quick else args.seeds
    if seeds < 1:
        print("vtol-mj: --seeds: must be >= 1", file=sys.stderr)
        return 2
    from .io.outdir import REPORT, Folder, OutDirError
    from .studies.executor import WorkerDied

    folder = Folder(args.out or _default_out("report"), REPORT, replace=True, scenario_dir=scenario.source_dir)
    try:
        out = folder.claim()  # before the runs: a refusal costs nothing
    except OutDirError as err:
        print(f"vtol-mj: --out: {err}", file=sys.stderr)
        return 2
    try:
        n = len(report.variants()) * len(solvers)
        with tqdm(total=n, unit="run", desc="report", file=sys.stderr) as bar:
            results = report.run_set(scenario, solvers=solvers, workers=args.workers, progress=bar.update)
        with tqdm(total=seeds, unit="run", desc="noise campaign", file=sys.stderr) as bar:
            noise = report.run_campaign(scenario, seeds, workers=args.workers, progress=bar.update)
        if args.quick:
            print(
                f"--quick: the noise campaign ran {seeds} seeds (a claim needs {campaign.DEFAULT_SEEDS})",
                file=sys.stderr,
            )
        inflation = constrained_spheres(scenario, scene_for(scenario))[0]
        rep = report.write(results, scenario, inflation, out, solvers, noise_campaign=noise)
    except WorkerDied as err:  # a variant's process died: the report cannot be made without it
        print(f"vtol-mj: report: {err}", file=sys.stderr)
        return 1
    finally:
        folder.release(remove=True)  # the lock, and the folders it created while nothing was written there
    for solver, claims in rep.claims.items():
        for c in claims:
            print(f"[{solver}] {'yes' if c.reproduced else 'NO '}  {c.claim}")
    if rep.agreement:
        a = rep.agreement
        print(f"backends agree within {a.tolerance} m: {'yes' if a.ok else 'NO'} (max gap {a.max_gap:.4f} m)")
    print(f"wrote {out}/REPORT.md, report.json, fig1a..e.png, campaign_clearance.png and campaign_worst.png")
    return 0


def _cmd_bench(args) -> int:
    from tqdm import tqdm

    from .sim.scenario import ScenarioError, load_scenario, with_overrides
    from .studies import bench, timing

    try:
        scenario = load_scenario(args.scenario)
        extra = tuple(m.strip() for m in (args.controllers or "").split(",") if m.strip())
        for name in extra:
            with_overrides(scenario, origin="--controllers", solver=name)
        if args.repeat is not None and args.repeat < 1:
            raise ScenarioError("--repeat: must be >= 1")
        if args.pin is not None:
            timing.pin(args.pin)
    except (ScenarioError, ValueError) as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    repeat = timing.REPEAT[args.quick] if args.repeat is None else args.repeat
    jobs = bench.schedule(bench.rows_to_run(args.quick, extra), repeat)
    with (
        tempfile.TemporaryDirectory() as tmp,
        tqdm(total=len(jobs), unit="run", desc="bench", file=sys.stderr, disable=None, leave=False) as bar,
    ):

        def progress(label: str) -> None:
            bar.update(1)
            bar.set_postfix_str(label)

        result = bench.bench(scenario, quick=args.quick, recording_dir=tmp, extra=extra, repeat=repeat,
                             pinned=args.pin, progress=progress)  # fmt: skip
    print(_json(result) if args.json else bench.table(result))
    missed = [f"{bench.describe(r)} ({r['deadline_misses']})" for r in result["rows"] if r["deadline_misses"]]
    if args.check and missed:
        print(f"vtol-mj: bench: {len(missed)} rows missed the sample period in {repeat} repetitions: "
              f"{', '.join(missed)}", file=sys.stderr)  # fmt: skip
        return 1
    return 0


class _GridOption(argparse.Action):
    """``sweep --grid KEY=V1,V2`` (repeatable). Its help names :func:`vtol_mj.studies.sweep.grid_keys`,
    looked up only when the help is printed (the scenario module takes a second to import)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, [*(getattr(namespace, self.dest) or []), values])

    @property
    def help(self) -> str:
        from .studies.sweep import grid_keys

        return (f"{', '.join(grid_keys())}, or a dotted scenario field (controller.gamma, obstacles.0.center); "
                'values split at the commas outside brackets and double quotes ([7,6,0],[1,2,3] or "a,b",c); '
                "repeat for more keys")  # fmt: skip

    @help.setter
    def help(self, value) -> None:
        pass  # set by argparse.Action.__init__; the property above is the help


def _cmd_sweep(args) -> int:
    from tqdm import tqdm

    from .sim.scenario import ScenarioError, load_scenario, scenario_path
    from .studies import sweep
    from .studies.sweep_run import SweepRefused, run_sweep

    try:
        base = load_scenario(args.scenario)
        grid = sweep.parse_grid(args.grid or [])
        seeds = sweep.parse_seeds(args.seeds)
        configs = sweep.configurations(base, grid)
        if args.workers is not None and args.workers < 1:
            raise ScenarioError("--workers: must be >= 1")
        definition = sweep.identity(base, configs, grid, seeds, scenario_path(args.scenario).name)
    except ScenarioError as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    if args.resume and not args.out:
        print("vtol-mj: --resume: needs --out DIR (the sweep to continue)", file=sys.stderr)
        return 2
    stop = _StopOnSignal()
    bars: list[tqdm] = []

    def progress(done: int, total: int) -> None:  # the bar starts once the journal tells what is done
        if not bars:
            bars.append(tqdm(total=total, initial=done, unit="run", desc=f"sweep {base.name}", file=sys.stderr,
                             disable=None))  # fmt: skip
        bars[0].update(done - bars[0].n)

    try:
        result = run_sweep(base, configs, seeds, definition, out=Path(args.out or _default_out(f"sweep-{base.name}")),
                           resume=args.resume, workers=args.workers or os.cpu_count() or 1, dask=args.dask,
                           keep_logs=args.keep_logs, stop=lambda: stop.signal is not None,
                           progress=progress)  # fmt: skip
    except SweepRefused as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    finally:
        for bar in bars:
            bar.close()
    if result.error:
        print(f"vtol-mj: {result.error}", file=sys.stderr)
    out, rows, table, total = result.out, result.rows, result.table, result.total
    for a in table:
        label = ", ".join(f"{k}={a[k]}" for k in grid) or "base"
        if not a["runs"]:
            print(f"{label}: could not fly ({a['invalid']} runs invalid)")
            continue
        died, of = (f", {a['lost']} lost (worker died)", f" of {a['runs'] - a['lost']}") if a["lost"] else ("", "")
        print(
            f"{label}: {a['runs']} runs{died}, collided {a['collided']}{of} (rate {_fmt(a['collision_rate'])}, "
            f"95% upper {_fmt(a['collision_rate_upper95'])}), failed {a['failed']}, reached "
            f"{a['success_rate']:.0%} (within {a.get('goal.tolerance', base.goal.tolerance):g} m), min clearance "
            f"{_fmt(a['min_center_clearance.min'], ' m')} "
            f"(5% {_fmt(a['min_center_clearance.q05'], ' m')})"
        )
    print(f"wrote {out / 'runs.csv'} ({len(rows)} of {total} runs), {out / 'aggregate.csv'}, {out / 'aggregate.json'}")
    lost = result.lost
    if lost:
        which = "task lost its worker process" if len(lost) == 1 else "tasks lost their worker processes"
        print(f"vtol-mj: sweep: {len(lost)} {which}, recorded as aborted (failed, not in the collision rate): "
              f"{'; '.join(sorted({r['reason'] for r in lost}))}", file=sys.stderr)  # fmt: skip
    if not result.complete:
        print(
            f"vtol-mj: sweep stopped after {len(rows)} of {total} runs; continue with --resume --out {out}",
            file=sys.stderr,
        )
        return 130
    invalid = result.invalid
    if invalid:
        labels = "; ".join(", ".join(f"{k}={a[k]}" for k in grid) or "base" for a in invalid)
        print(f"vtol-mj: sweep: {len(invalid)} configurations could not fly (invalid, not counted): {labels}",
              file=sys.stderr)  # fmt: skip
    return 1 if invalid or lost else 0


def _cmd_check(args) -> int:
    """``vtol-mj check SUITE``: fly a clearance regression suite, judge each case (or ``--record`` the goldens, or
    ``--add`` a scenario as a case), one line per case, JUnit on request. Exit 0 only if every case held."""
    from tqdm import tqdm

    from .io import junit
    from .io.outdir import CHECK, Folder, OutDirError
    from .sim.scenario import ScenarioError, load_scenario, scenario_path
    from .studies import check

    suite_path = Path(args.suite)
    try:
        if args.workers is not None and args.workers < 1:
            raise ScenarioError("--workers: must be >= 1")
        if args.add and (args.case or args.skip_slow):
            raise ScenarioError("--add: flies the added case only (no --case or --skip-slow with it)")
        if args.junit and Path(args.junit).is_dir():
            raise ScenarioError(f"--junit: {args.junit} is a folder: give the XML file to write")
        suite = check.load_suite(suite_path)
        check.load_goldens(suite.goldens)
        if args.add:  # a scenario (a counterexample of vtol-mj falsify) as a new case, its golden recorded
            added = load_scenario(args.add)
            if why := check.untrusted_module(added):
                raise ScenarioError(f"--add: {args.add}: {why}")
            name = args.name or check.plain_name(scenario_path(args.add).stem)
            if any(c.name == name for c in suite.cases):
                raise ScenarioError(f"--name: {suite_path} already has a case {name!r}: give another with --name")
            same = [c.name for c in suite.cases if c.scenario.resolve() == scenario_path(args.add).resolve()
                    and not c.config and c.kind != "distribution"]  # fmt: skip
            if same:
                raise ScenarioError(f"--add: {args.add} is already case {same[0]} of {suite_path}")
            kind = check.kind_for(added)
            note = f"added by vtol-mj check --add {args.add} on {datetime.now():%Y-%m-%d %H:%M}"
            text = check.add_case_text(suite_path, scenario_path(args.add), name, kind, note)
            check.parse_suite(text, str(suite_path))
        elif args.name:
            raise ScenarioError("--name: names the case that --add adds")
        cases = suite.select(args.case or [], args.skip_slow)
    except ScenarioError as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    folder = Folder(args.out or _default_out(f"check-{suite_path.stem}"), CHECK, replace=True,
                    scenario_dir=str(suite_path.resolve().parent))  # fmt: skip
    try:
        out = folder.claim()
    except OutDirError as err:
        print(f"vtol-mj: --out: {err}", file=sys.stderr)
        return 2
    record = args.record
    if args.add:
        try:
            check.write_text(suite_path, text)
        except OSError as err:
            folder.release(remove=True)
            print(f"vtol-mj: --add: cannot write {suite_path}: {err.strerror or err}", file=sys.stderr)
            return 2
        suite = check.load_suite(suite_path)
        cases, record = suite.select([name]), True
        print(f"added case {name} ({kind}) to {suite_path}")
    stop = _StopOnSignal()
    runs = sum(len(c.seeds) for c in cases)
    bar = tqdm(total=runs, unit="run", desc=f"check {suite_path.stem}", file=sys.stderr, disable=None, leave=False)

    def said(o) -> None:
        if not args.json:
            bar.write(o.line, file=sys.stdout)
            for line in o.table:
                bar.write(line, file=sys.stdout)
            sys.stdout.flush()  # each case's line as it finishes, also into a CI log through a pipe

    try:
        if record and not args.json:
            print(f"  {'case':28s} {'field':24s} {'old':>10s} {'new':>10s} {'change':>9s}")
        result = check.run(suite, cases, logs=out / "logs", workers=args.workers or os.cpu_count() or 1,
                           dask=args.dask, record=record, record_failures=args.record_failures,
                           keep_logs=args.keep_logs, stop=lambda: stop.signal is not None, on_outcome=said,
                           progress=lambda: bar.update(1))  # fmt: skip
    except OSError as err:
        if args.dask is None:
            raise
        print(f"vtol-mj: --dask: cannot reach {args.dask}: {err}", file=sys.stderr)
        return 1
    finally:
        bar.close()
        stop.restore()
        folder.release(remove=False)
    report = {**check.report(suite, [o.result for o in result.outcomes]), "record": record, "out": str(out)}
    from .io.channels import write_json

    write_json(out / "check.json", report)
    if args.junit:
        tests = [junit.TestCase(o.result.case.name, {"passed": "passed", "recorded": "passed", "refused": "failure"}
                                .get(o.status, o.status), o.result.seconds, "; ".join(o.result.failures) or o.line,
                                "\n".join([*o.result.failures, *(f"log: {p}" for p in o.result.logs)]), o.line)
                 for o in result.outcomes]  # fmt: skip
        done = {o.result.case.name for o in result.outcomes}
        tests += [junit.TestCase(c.name, "skipped", message="not flown: the check was stopped")
                  for c in cases if c.name not in done]  # fmt: skip
        tests += [junit.TestCase(c.name, "skipped", message="slow (--skip-slow)")
                  for c in suite.cases if c not in cases and c.slow and args.skip_slow]  # fmt: skip
        try:
            junit.write(Path(args.junit), suite_path.stem, tests, sum(t.seconds for t in tests))
        except OSError as err:
            print(f"vtol-mj: --junit: cannot write {args.junit}: {err.strerror or err}", file=sys.stderr)
            return 1
    if args.json:
        print(_json(report))
    else:
        held = sum(o.status in ("passed", "recorded") for o in result.outcomes)
        verb = "recorded" if record else "held"
        wrote = [str(out / "check.json"), *([args.junit] if args.junit else [])]
        print(f"{held} of {len(cases)} cases {verb}; wrote {', '.join(wrote)}")
        if result.goldens_written:
            dropped = f" (dropped, no longer in the suite: {', '.join(result.dropped)})" if result.dropped else ""
            print(f"wrote {result.goldens_written}{dropped}")
    if not result.complete:
        print(f"vtol-mj: check stopped after {len(result.outcomes)} of {len(cases)} cases", file=sys.stderr)
        return 130
    return 0 if result.ok else 1


def _cmd_falsify(args) -> int:
    from tqdm import tqdm

    from .sim.scenario import ScenarioError
    from .studies import falsify, optimizers

    try:
        problem = falsify.load_problem(args.scenario, args.space)
        if args.budget < 1:
            raise ScenarioError("--budget: must be >= 1")
        if args.batch < 1:
            raise ScenarioError("--batch: must be >= 1")
        if args.workers is not None and args.workers < 1:
            raise ScenarioError("--workers: must be >= 1")
        if not 0 <= args.seed < 2**32:
            raise ScenarioError("--seed: must be in [0, 2^32)")
        if args.optimizer not in optimizers.OPTIMIZERS:
            raise ScenarioError(f"--optimizer: {args.optimizer!r}: one of {', '.join(optimizers.OPTIMIZERS)}")
    except ScenarioError as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    if args.resume and not args.out:
        print("vtol-mj: --resume: needs --out DIR (the falsification to continue)", file=sys.stderr)
        return 2
    stop = _StopOnSignal()
    bars: list[tqdm] = []

    def progress(done: int, total: int, best: float | None) -> None:
        if not bars:
            bars.append(tqdm(total=total, initial=done, unit="sim", desc=f"falsify {problem.base.name}",
                             file=sys.stderr, disable=None))  # fmt: skip
        bars[0].update(done - bars[0].n)
        if best is not None:
            bars[0].set_postfix_str(f"best robustness {best:.4g}", refresh=False)

    try:
        result = falsify.run_falsify(
            problem, budget=args.budget, optimizer=args.optimizer, seed=args.seed, batch=args.batch,
            out=Path(args.out or _default_out(f"falsify-{problem.base.name}")), resume=args.resume,
            workers=args.workers or os.cpu_count() or 1, dask=args.dask, stop=lambda: stop.signal is not None,
            progress=progress,
        )  # fmt: skip
    except falsify.FalsifyRefused as err:
        print(f"vtol-mj: {err}", file=sys.stderr)
        return 2
    finally:
        stop.restore()
        for bar in bars:
            bar.close()
    if result.error:
        print(f"vtol-mj: {result.error}", file=sys.stderr)
    print(result.line())
    best = " ".join(str(result.out / f) for f in ("best.toml", "counterexamples") if (result.out / f).exists())
    print(f"wrote {result.out / 'runs.jsonl'}, {result.out / 'convergence.png'}, {best}".rstrip(", "))
    if not result.complete:
        print(f"vtol-mj: falsify stopped after {len(result.rows)} of {result.budget} simulations; continue with "
              f"--resume --out {result.out}", file=sys.stderr)  # fmt: skip
        return 130
    return 0


def _trust_flag(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trust-code", action="store_true", dest="trust_code",
                        help="import the Python module a scenario names beside it (controller.solver = "
                             "'module:Class' with module.py in the scenario's folder): its code runs")  # fmt: skip


#: The bundled scenarios named in the help (``vtol_mj/scenarios``; load_scenario lists them all).
BUNDLED_HELP = "paper, paper-ed, paper-robust, paper-rotors, ..."


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="vtol-mj", description="MuJoCo validation harness for MPC-CBF with DFL.")
    parser.add_argument("--version", action="version", version=f"vtol-mj {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="run one scenario in MuJoCo; write DIR/summary.json, run.mcap, run.rrd")
    r.add_argument("scenario", help=f"scenario TOML file, or a bundled one by name ({BUNDLED_HELP})")
    r.add_argument("--safety", choices=("cbf", "ed"), help="the safety constraint: CBF decay or Euclidean distance")
    r.add_argument(
        "--solver",
        metavar="{rti,qcqp,cbf-qp,nmpc,MODULE:CLASS}",
        help="the method: rti (the fast path), qcqp (the exact QCQP), a baseline (cbf-qp, nmpc), or yours",
    )
    r.add_argument("--qp-solver", choices=QP_SOLVERS, dest="qp_solver", help="the QP library of rti")
    r.add_argument("--nlp-solver", choices=NLP_SOLVERS, dest="nlp_solver", help="the NLP library of nmpc")  # fmt: skip
    r.add_argument("--horizon", type=int, help="prediction horizon N")
    r.add_argument("--gamma", type=float, help="CBF decay, 0 < gamma <= 1")
    r.add_argument("--noise-var", type=float, dest="noise_var", help="feedback noise variance")
    r.add_argument("--seed", type=int, help="noise seed")
    r.add_argument("--duration", type=float, help="simulated seconds")
    r.add_argument("--out", help="output folder (default: a new folder under logs/); refused if not empty")
    r.add_argument(
        "--force",
        action="store_true",
        help="replace the files of an earlier run in --out (a folder that holds anything else is refused)",
    )
    r.add_argument("--json", action="store_true", help="print the summary as JSON on stdout")
    r.add_argument("--no-rrd", action="store_true", dest="no_rrd", help="write run.mcap only, no Rerun recording")
    _trust_flag(r)
    r.set_defaults(func=_cmd_run)
    p = sub.add_parser("replay", help="rebuild a run's Rerun recording (or its summary) from its run.mcap")
    p.add_argument("log", help="a run.mcap written by vtol-mj run")
    p.add_argument("-o", "--output", help="the .rrd to write (default: beside the log)")
    p.add_argument("--summary", action="store_true", help="print the summary re-derived from the log as JSON")
    p.add_argument("--force", action="store_true", help="overwrite an existing .rrd")
    p.set_defaults(func=_cmd_replay)
    default = "paper"  # the bundled scenarios/paper.toml (load_scenario resolves bundled names)
    q = sub.add_parser("report", help="reproduce the paper's Fig. 1 in MuJoCo: figures, report.json, REPORT.md")
    q.add_argument("--out", help="output folder (default: a new folder under logs/)")
    q.add_argument("--scenario", default=default, help="base scenario (default: paper, bundled)")
    q.add_argument("--solvers", default="rti,qcqp", help="comma-separated MPC methods (default: rti,qcqp)")
    q.add_argument("--workers", type=int, help="parallel processes (default: all cores)")
    q.add_argument("--seeds", type=int, default=1000,
                   help="seeds of the noise campaign that decides the robustness claim (default: 1000)")  # fmt: skip
    q.add_argument("--quick", action="store_true", help="a 100-seed noise campaign (and the report says so)")
    _trust_flag(q)
    q.set_defaults(func=_cmd_report)
    b = sub.add_parser(
        "bench",
        help="time rti, qcqp, nmpc and cbf-qp side by side at N = 10, 20, 40 and 1, 4, 16 "
        "obstacles; print the table and the ratios",
    )
    b.add_argument(
        "--quick",
        action="store_true",
        help="a subset (rti/qcqp/nmpc/cbf-qp at N = 20 with 1 obstacle, rti at N = 40 and with 16 obstacles)",
    )
    from .studies.timing import REPEAT

    b.add_argument(
        "--repeat",
        type=int,
        metavar="K",
        help="timed repetitions of every row, interleaved, after one untimed warm-up run of each "
        f"(default: {REPEAT[True]} with --quick, else {REPEAT[False]})",
    )
    b.add_argument(
        "--pin",
        type=int,
        metavar="CPU",
        help="run on this CPU only (the log writer of the recorded run too); the CPUs the kernel allows are printed",
    )
    b.add_argument("--json", action="store_true", help="print the rows, ratios and machine as JSON")
    b.add_argument("--check", action="store_true", help="exit 1 (one line on stderr) if any row misses a deadline")
    b.add_argument(
        "--controllers",
        metavar="NAME,...",
        help="also bench these controllers (module:Class or entry points; a module.py beside the scenario)",
    )
    b.add_argument("--scenario", default=default, help="base scenario (default: paper, bundled)")
    _trust_flag(b)
    b.set_defaults(func=_cmd_bench)
    w = sub.add_parser("sweep", help="Monte Carlo campaign: a grid of settings x seeds; runs.csv, aggregate.csv/json")
    w.add_argument("scenario", help=f"base scenario TOML file, or a bundled one by name ({BUNDLED_HELP})")
    w.add_argument("--grid", action=_GridOption, metavar="KEY=V1,V2")
    w.add_argument("--seeds", default="0:1", help="half-open range A:B of noise.seed (default 0:1)")
    w.add_argument("--workers", type=int, help="processes (default: all cores; with --dask local: its workers)")
    w.add_argument("--dask", metavar="ADDRESS", help="run on a Dask cluster: tcp://HOST:PORT, or 'local'")
    w.add_argument("--out", help="output folder (default: a new folder under logs/)")
    w.add_argument("--keep-logs", action="store_true", dest="keep_logs", help="also write each run's run.mcap")
    w.add_argument("--resume", action="store_true", help="continue the sweep in --out, skipping finished runs")
    _trust_flag(w)
    w.set_defaults(func=_cmd_sweep)
    c = sub.add_parser("check", help="fly a clearance regression suite against its goldens; one line per case, JUnit")
    c.add_argument("suite", help="the suite TOML file (README: vtol-mj check)")
    c.add_argument("--record", action="store_true", help="re-record the goldens (old and new printed side by side)")
    c.add_argument(
        "--record-failures",
        action="store_true",
        dest="record_failures",
        help="with --record: also record a case whose run collided, aborted or had a controller error",
    )
    c.add_argument("--add", metavar="SCENARIO", help="append SCENARIO (a counterexample) to the suite as a case and "
                   "record its golden")  # fmt: skip
    c.add_argument("--name", help="the name of the case --add adds (default: the scenario file's stem)")
    c.add_argument("--case", action="append", metavar="PATTERN", help="fly only the cases matching (fnmatch; repeat)")
    c.add_argument("--skip-slow", action="store_true", dest="skip_slow", help="leave out the cases marked slow")
    c.add_argument("--workers", type=int, metavar="K", help="processes (default: all cores; with --dask local: "
                   "its workers)")  # fmt: skip
    c.add_argument("--dask", metavar="ADDRESS", help="run on a Dask cluster: tcp://HOST:PORT, or 'local'")
    c.add_argument("--junit", metavar="FILE", help="also write JUnit XML (a <failure> per failing case) for CI")
    c.add_argument("--json", action="store_true", help="print the results as JSON instead of the lines")
    c.add_argument("--out", metavar="DIR", help="output folder: check.json, the failing cases' logs (default: a new "
                   "one under logs/)")  # fmt: skip
    c.add_argument(
        "--keep-logs",
        action="store_true",
        dest="keep_logs",
        help="keep every case's run.mcap (default: only the failing cases')",
    )
    _trust_flag(c)
    c.set_defaults(func=_cmd_check)
    f = sub.add_parser("falsify", help="search a scenario's [falsify] space for the worst case of its STL spec")
    f.add_argument("scenario", help="scenario TOML file with a [falsify] table, or a bundled one (paper-falsify, "
                                 "paper-pointmass-falsify, paper-robust-falsify, paper-chance-falsify)")  # fmt: skip
    f.add_argument("--budget", type=int, required=True, help="simulations to spend")
    f.add_argument("--optimizer", default="tpe", help="random, cma or tpe (default tpe)")
    f.add_argument("--space", help="a TOML file with spec and space (instead of the scenario's [falsify] table)")
    f.add_argument("--seed", type=int, default=0, help="the optimizer's seed (default 0)")
    f.add_argument("--batch", type=int, default=8, help="points asked and flown at a time (default 8)")
    f.add_argument("--workers", type=int, help="processes (default: all cores; with --dask local: its workers)")
    f.add_argument("--dask", metavar="ADDRESS", help="run on a Dask cluster: tcp://HOST:PORT, or 'local'")
    f.add_argument("--out", help="output folder (default: a new folder under logs/)")
    f.add_argument("--resume", action="store_true", help="continue the falsification in --out")
    _trust_flag(f)
    f.set_defaults(func=_cmd_falsify)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    if not (sys.argv[1:] if argv is None else argv):  # plain `vtol-mj`: what it can do, not one error line
        parser.print_help(sys.stderr)
        return 2
    args = parser.parse_args(argv)
    if getattr(args, "trust_code", False):  # the environment carries it to a sweep's workers too
        from .control.registry import TRUST_ENV

        os.environ[TRUST_ENV] = "1"
    formatwarning, warnings.formatwarning = warnings.formatwarning, _note
    try:
        return args.func(args)
    except BrokenPipeError:  # the reader of stdout went away (e.g. `| head`): not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    finally:
        warnings.formatwarning = formatwarning


def _note(message, category, filename, lineno, line=None) -> str:
    """A warning as the CLI prints it: one line, no source location."""
    return f"vtol-mj: note: {message}\n"


if __name__ == "__main__":
    sys.exit(main())
