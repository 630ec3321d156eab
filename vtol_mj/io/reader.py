"""Reading a run back from its MCAP: the scenario, the begin and end records, the trace, and the
summary re-derived from the log alone."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from struct import error as struct_error
from typing import TYPE_CHECKING, Any

import numpy as np

from ..sim.trace import Trace
from .channels import CONTROL, PLAN, POSE, RUN

if TYPE_CHECKING:
    from ..sim.metrics import Summary


@dataclass
class RunLog:
    """A run read back from its MCAP: the scenario, the begin and end records, the trace."""

    scenario: Any  # vtol_mj.sim.scenario.Scenario
    begin: dict[str, Any]
    end: dict[str, Any] | None
    trace: Trace
    metadata: dict[str, dict[str, str]]
    counts: dict[str, int]
    #: Read front to back from a file without its footer (up to the last complete record).
    salvaged: bool = False


class LogError(ValueError):
    """The file is not a readable vtol-mj run log."""


def _collect(reader, into: dict) -> None:
    """Metadata and messages of one reader into ``into`` (what a truncated file yields before it ends)."""
    for record in reader.iter_metadata():
        into["meta"][record.name] = dict(record.metadata)


def _messages(reader, acc: dict) -> None:
    for _schema, channel, message in reader.iter_messages(log_time_order=False):
        acc["counts"][channel.topic] = acc["counts"].get(channel.topic, 0) + 1
        if channel.topic == POSE:
            acc["t_phys"].append(message.log_time / 1e9)
            acc["poses"].append(_decode_pose(message.data))
        elif channel.topic == CONTROL:
            acc["records"].append(json.loads(message.data))
        elif channel.topic == PLAN:
            acc["plans"].append(_decode_plan(message.data))
        elif channel.topic == RUN:
            ev = json.loads(message.data)
            acc["begin" if ev["event"] == "begin" else "end"] = ev


def read_log(path: str | Path) -> RunLog:
    """Decode every channel of a run's MCAP into a :class:`RunLog`. A file without its footer (a run
    killed, or a full disk) is read in salvage mode, front to back up to its last complete record
    (:attr:`RunLog.salvaged`)."""
    from mcap.exceptions import McapError
    from mcap.reader import NonSeekingReader, make_reader
    from mcap_protobuf.decoder import DecoderFactory

    path = Path(path)

    def fresh() -> dict:
        return {"meta": {}, "counts": {}, "t_phys": [], "poses": [], "plans": [], "records": [], "begin": None,
                "end": None}  # fmt: skip

    acc, salvaged = fresh(), False
    try:
        with open(path, "rb") as f:
            try:
                _collect(make_reader(f, decoder_factories=[DecoderFactory()]), acc)
                f.seek(0)
                _messages(make_reader(f, decoder_factories=[DecoderFactory()]), acc)
            except (McapError, ValueError, KeyError, struct_error):
                acc, salvaged = fresh(), True
                for step in (_collect, _messages):
                    f.seek(0)
                    try:
                        step(NonSeekingReader(f, decoder_factories=[DecoderFactory()]), acc)
                    except (McapError, ValueError, KeyError, struct_error, EOFError):
                        pass  # the truncated end: keep what came before it
    except OSError as err:
        raise LogError(f"{path}: not a readable run log ({type(err).__name__}: {err})") from None
    begin, end, meta = acc["begin"], acc["end"], acc["meta"]
    if begin is None or "config" not in meta or "scenario" not in meta:
        raise LogError(f"{path}: not a vtol-mj run log (no begin record or configuration)")
    from ..sim.scenario import from_dict

    sc = from_dict(
        json.loads(meta["config"]["json"]),
        f"{path}: config",
        meta["scenario"].get("text", ""),
        meta["scenario"].get("dir", ""),
    )
    order = np.argsort(acc["t_phys"], kind="stable")  # log time order (salvage reads in file order)
    poses = np.array(acc["poses"]).reshape(-1, 7)[order]
    try:
        trace = trace_of_records(begin, acc["records"], np.array(acc["t_phys"])[order], poses, np.array(acc["plans"]))
    except (KeyError, TypeError, ValueError) as err:
        raise LogError(f"{path}: a control record lacks a field this version reads ({err})") from None
    return RunLog(sc, begin, end, trace, meta, acc["counts"], salvaged)


def _decode_pose(data: bytes) -> np.ndarray:
    from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame

    m = PoseInFrame.FromString(data)
    p, q = m.pose.position, m.pose.orientation
    return np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z])


def _decode_plan(data: bytes) -> np.ndarray:
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    line = SceneUpdate.FromString(data).entities[0].lines[0]
    return np.array([[p.x, p.y, p.z] for p in line.points])


def _fallback(record: dict) -> str:
    """A record's ``fallback``; logs before the fallback chain held a boolean (True: the exact solve)."""
    value = record.get("fallback", "")
    return ("exact" if value else "") if isinstance(value, bool) else value


def trace_of_records(
    begin: dict, records: list[dict], t_phys: np.ndarray, poses: np.ndarray, plans: np.ndarray
) -> Trace:
    """A :class:`Trace` from the logged records, poses and planned paths."""

    def col(name, shape=None, dtype=float, default=None):
        vals = [np.nan if r.get(name, default) is None else r.get(name, default) for r in records]
        a = np.array(vals, dtype=dtype)
        return a.reshape((len(records),) + shape) if shape is not None else a

    o = len(begin["obstacle_radii"])
    ctrl = [row for r in records for row in r["physics_ctrl"]]
    contacts = [c for r in records for c in r["physics_contacts"]]
    m = len(ctrl)
    plan_position = plans[: len(records)] if plans.ndim == 3 else np.zeros((len(records), 1, 3))
    return Trace(
        t=col("t"),
        xbar=col("xbar", (14,)),
        z=col("z", (14,)),
        v=col("v", (4,)),
        u=col("u", (4,)),
        center_clearance=col("center_clearance", (o,)),
        geometric_clearance=col("geometric_clearance", (o,)),
        margin=col("margin", (o,)),
        slack=col("slack", (o,)),
        violation=col("violation"),
        prediction_error=col("prediction_error"),
        ok=col("ok", dtype=bool),
        used_slack=col("used_slack", dtype=bool, default=False),
        fallback=np.array([_fallback(r) for r in records], dtype="<U8"),
        rejected=np.array([r.get("rejected", "") for r in records], dtype="<U16"),
        error=[r.get("error", "") for r in records],
        traceback=[r.get("traceback", "") for r in records],
        terminal_cbf=col("terminal_cbf", dtype=bool, default=True),
        status=[r["status"] for r in records],
        iterations=col("iterations", dtype=int),
        qp_iterations=col("qp_iterations", dtype=int),
        solve_time=col("solve_time"),
        step_time=col("step_time"),
        plan_position=plan_position,
        t_physics=t_phys[:m],
        pose=poses[:m],
        ctrl=np.array(ctrl, dtype=float).reshape(m, len(begin["ctrl_range"])),
        contacts=np.array(contacts, dtype=int),
        start_pose=np.array(begin["start_pose"], dtype=float),
        com=np.array(begin.get("com", (0.0, 0.0, 0.0)), dtype=float),
    )


def summary_from_log(log: RunLog) -> Summary:
    """Re-derive the run's summary from its log alone (the scene is rebuilt from the config)."""
    from ..sim.build import scene_for
    from ..sim.metrics import summarize
    from ..sim.plant import Plant

    end = log.end or {}  # a killed run's writer ends the log with a reason only
    return summarize(
        log.scenario,
        Plant(scene_for(log.scenario)),
        log.trace,
        reason=end.get("reason") or (None if end else "the log ends without an end record"),
        inflation=log.begin["inflation"],
        setup_time=float(end.get("setup_time_s", 0.0)),
        wall_time=float(end.get("wall_time_s", 0.0)),
    )
