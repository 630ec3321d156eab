"""What README.md and ARCHITECTURE.md name exists: every file and folder path, every dotted Python name (a
module, or a function, class or attribute in one), every ``tests/file.py::test`` and every module of the layout
pictures. A rename that leaves a document behind fails here."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = ("README.md", "ARCHITECTURE.md")
#: The package's layers, as the documents abbreviate dotted names (``model.dfl.lie_terms``).
LAYERS = ("model", "control", "sim", "io", "studies")
#: Top-level folders a path may start with.
FOLDERS = ("vtol_mj", "tests", "scenarios", "models", "benchmarks", "tools", "docs", ".ci", "logs", "examples")
#: Paths the documents name that a run writes, not the checkout (output folders and their files).
WRITTEN = ("logs/", "docs/screenshots/")


def _spans(text: str) -> list[str]:
    """The text between single backticks, outside fenced code blocks."""
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    return [" ".join(span.split()) for span in re.findall(r"`([^`]+)`", prose)]  # a span may wrap a line


def _blocks(text: str) -> list[str]:
    return re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S)


def _paths(doc: str) -> set[str]:
    out = set()
    for span in _spans((ROOT / doc).read_text()):
        for token in span.split():
            token = token.strip("(),;:.'\"")
            head = token.split("/", 1)[0]
            if "/" in token and head in FOLDERS and not re.search(r"[<>*{}$]|\bDIR\b|\.\.\.", token):
                out.add(token)
    return out


#: Dotted names in the documents that are not Python: the log's schema titles, the entry-point group.
NOT_PYTHON = {"ControlSample", "RunEvent", "controllers"}


def _dotted(doc: str) -> set[str]:
    """Dotted names below ``vtol_mj`` (with or without the prefix for a layer's modules; a call's arguments
    dropped)."""
    out = set()
    layer = "|".join(LAYERS)
    for span in _spans((ROOT / doc).read_text()):
        m = re.fullmatch(rf"(?:vtol_mj\.)?((?:{layer})\.[A-Za-z_][\w.]*)(?:\(.*\))?|vtol_mj\.(\w+)(?:\(.*\))?", span)
        if m and (m.group(2) or "") not in NOT_PYTHON:
            out.add((m.group(1) or m.group(2)).rstrip("."))
    return out


def _tests_named(doc: str) -> set[str]:
    """The test functions a document names by themselves (the reliability table's "tested by")."""
    return {name for span in _spans((ROOT / doc).read_text()) for name in re.findall(r"\btest_\w+", span)
            if "/" not in span and "." not in span}  # fmt: skip


def _resolve(dotted: str) -> object:
    """The object ``vtol_mj.<dotted>`` names: the longest importable module, then attributes (class attributes
    that are dataclass fields count by their annotation)."""
    parts = dotted.split(".")
    if len(parts) == 1:
        return getattr(importlib.import_module("vtol_mj"), dotted)
    for cut in range(len(parts), 0, -1):
        try:
            obj: object = importlib.import_module("vtol_mj." + ".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for name in parts[cut:]:
            fields = getattr(obj, "__dataclass_fields__", {}) or getattr(obj, "model_fields", {})
            annotations = getattr(obj, "__annotations__", {})
            if name in fields or (isinstance(obj, type) and name in annotations):
                obj = fields.get(name, name)
                continue
            obj = getattr(obj, name)
        return obj
    raise ModuleNotFoundError(dotted)


CASES = [(doc, p) for doc in DOCS for p in sorted(_paths(doc))]


@pytest.mark.parametrize("doc, path", CASES)
def test_every_path_named_exists(doc, path):
    file, _, test = path.partition("::")
    if file.startswith(WRITTEN):
        return
    assert (ROOT / file).exists(), f"{doc} names {path}, which does not exist"
    if test:
        assert re.search(rf"^\s*def {re.escape(test.split('[')[0])}\(", (ROOT / file).read_text(), re.M), (
            f"{doc} names {path}: no such test"
        )


@pytest.mark.parametrize("doc, name", [(doc, n) for doc in DOCS for n in sorted(_dotted(doc))])
def test_every_python_name_named_exists(doc, name):
    try:
        _resolve(name)
    except (ModuleNotFoundError, AttributeError) as err:
        pytest.fail(f"{doc} names {name}: {err}")


TEST_SOURCES = "\n".join(p.read_text() for p in sorted((ROOT / "tests").glob("test_*.py")))


@pytest.mark.parametrize("doc, name", [(doc, n) for doc in DOCS for n in sorted(_tests_named(doc))])
def test_every_test_named_exists(doc, name):
    assert re.search(rf"^\s*def {name}\(", TEST_SOURCES, re.M), f"{doc} names {name}: no such test"


def _layout_modules() -> list[tuple[str, str, str]]:
    """(document, folder, module) of the layout pictures: README's ``Layout`` block (modules separated by ·)
    and ARCHITECTURE's picture (``name.py`` tokens)."""
    out = []
    for doc in DOCS:
        for block in _blocks((ROOT / doc).read_text()):
            folder = None
            for line in block.splitlines():
                if re.match(r"\s?[^\s│]", line):  # an entry's first line: its folder, if one of the package's
                    m = re.match(r"\s?(vtol_mj/(?:\w+/)?)\s", line + " ")
                    folder, line = (m.group(1), line[m.end() :]) if m else (None, line)
                if folder is None or folder.endswith(("models/", "scenarios/")):
                    continue
                text = re.sub(r"\([^()]*\)", "", line.replace("│", ""))
                text = re.sub(r"\([^()]*$|^[^()]*\)", "", text)  # a parenthesis over two lines
                for item in re.split(r"[·+]", text):
                    words = item.split()
                    if words and re.fullmatch(r"\w+(\.py|\.c)?", words[0]):
                        out.append((doc, folder, words[0]))
    return out


@pytest.mark.parametrize("doc, folder, module", _layout_modules())
def test_every_module_of_the_layout_exists(doc, folder, module):
    name = module if "." in module else module + ".py"
    assert (ROOT / folder / name).exists(), f"{doc}'s layout names {folder}{name}, which does not exist"


def test_the_checks_see_what_the_documents_name():
    """The extraction is not empty (a broken pattern would pass every case above vacuously)."""
    assert len(CASES) > 30 and len(_layout_modules()) > 40 and len(_tests_named("README.md")) > 30
    assert (
        "model.dfl.lie_terms" in _dotted("ARCHITECTURE.md")
        and ("ARCHITECTURE.md", "vtol_mj/control/", "rti.py") in _layout_modules()
    )
