"""JUnit XML, as CI services read it (GitHub, GitLab, Jenkins): one ``<testsuite>`` of ``<testcase>`` elements.

A case that failed holds ``<failure message=...>`` (its reasons, then its log's path), one that could not be
judged (its scenario could not fly, its worker died) ``<error>``, one not flown ``<skipped>``; each holds its line
in ``<system-out>``. Written atomically (a temporary beside the file, renamed over it).
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from xml.etree import ElementTree as ET


@dataclass(frozen=True)
class TestCase:
    """One ``<testcase>``: ``outcome`` is ``passed``, ``failure``, ``error`` or ``skipped``."""

    __test__ = False  # not a pytest test class

    name: str
    outcome: str
    seconds: float = 0.0
    message: str = ""
    text: str = ""
    output: str = ""


def document(suite: str, cases: list[TestCase], seconds: float, classname: str | None = None) -> ET.ElementTree:
    """The XML tree: ``<testsuites>`` holding one ``<testsuite name=suite>``."""
    count = {k: sum(c.outcome == k for c in cases) for k in ("failure", "error", "skipped")}
    attrs = {"tests": str(len(cases)), "failures": str(count["failure"]), "errors": str(count["error"]),
             "skipped": str(count["skipped"]), "time": f"{seconds:.3f}"}  # fmt: skip
    root = ET.Element("testsuites", {"name": "vtol-mj check", **{k: v for k, v in attrs.items() if k != "skipped"}})
    stamp = datetime.now(UTC).replace(microsecond=0).isoformat()
    ts = ET.SubElement(root, "testsuite", {"name": suite, **attrs, "timestamp": stamp})
    for c in cases:
        case = {"classname": classname or suite, "name": c.name, "time": f"{c.seconds:.3f}"}
        tc = ET.SubElement(ts, "testcase", case)
        if c.outcome in ("failure", "error"):
            el = ET.SubElement(tc, c.outcome, {"message": c.message, "type": c.outcome})
            el.text = c.text or c.message
        elif c.outcome == "skipped":
            ET.SubElement(tc, "skipped", {"message": c.message} if c.message else {})
        if c.output:
            ET.SubElement(tc, "system-out").text = c.output
    ET.indent(root)
    return ET.ElementTree(root)


def write(path: Path, suite: str, cases: list[TestCase], seconds: float) -> None:
    """The JUnit XML file at ``path`` (its folder created if missing)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            document(suite, cases, seconds).write(f, encoding="utf-8", xml_declaration=True)
            f.write(b"\n")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
