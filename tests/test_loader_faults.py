"""Hostile vehicle files and scenarios (issue 22): each ends as one line naming the file and the field or
element (VehicleError / ScenarioError: exit 2, nothing written), or is honoured and reported; and both
loaders fuzzed (hypothesis, fixed seed).

Every vehicle file is built under :func:`memory_cap`, so that a regression that reads ``/dev/zero``
without end fails with MemoryError instead of taking the machine.
"""

import contextlib
import json
import math
import os
import resource
from pathlib import Path

import mujoco
import numpy as np
import pytest
from conftest import BASE_SCENARIO
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lxml import etree

import vtol_mj
from vtol_mj.cli import main
from vtol_mj.io.channels import write_json
from vtol_mj.model.safety import Spheres
from vtol_mj.sim.build import scene_for
from vtol_mj.sim.scenario import Scenario, ScenarioError, from_dict, load_scenario, with_overrides
from vtol_mj.sim.scene import compose
from vtol_mj.sim.vehicles import MAX_ASSET_BYTES, MAX_ELEMENTS, MAX_MJCF_BYTES, MODELS, VehicleError, user_file

ROOT = Path(__file__).resolve().parents[1]
MENAGERIE_STYLE = ROOT / "tests" / "data" / "menagerie_style.xml"
NONE = Spheres(np.zeros((0, 3)), np.zeros(0))
#: Where the menagerie-style file takes an extra top-level element.
AFTER_COMPILER = '<compiler autolimits="true"/>'


@contextlib.contextmanager
def memory_cap(extra: int = 2 << 30):
    """The process's address space held at its present size plus ``extra`` [bytes] (the soft limit,
    restored after)."""
    soft, hard = resource.getrlimit(resource.RLIMIT_AS)
    size = int(Path("/proc/self/statm").read_text().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    cap = size + extra if hard == resource.RLIM_INFINITY else min(size + extra, hard)
    resource.setrlimit(resource.RLIMIT_AS, (cap, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))


def _scene(path: Path):
    with memory_cap():
        return compose(user_file(str(path), None, ""), NONE, timestep=0.002)


def _refused(path: Path, *words: str) -> str:
    """The one line a vehicle file is refused with, which names it and holds ``words``."""
    with pytest.raises(VehicleError) as info:
        _scene(path)
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"vehicle.mjcf: {path}: ") and "pymjcf" not in message
    for word in words:
        assert word in message, message
    return message


def _variant(tmp_path: Path, old: str, new: str, name: str = "v.xml") -> Path:
    text = MENAGERIE_STYLE.read_text()
    assert old in text
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path


def _with_top(tmp_path: Path, snippet: str, name: str = "v.xml") -> Path:
    """The menagerie-style file with ``snippet`` as top-level elements."""
    return _variant(tmp_path, AFTER_COMPILER, AFTER_COMPILER + snippet, name)


# -- files that are not files: refused before dm_control reads them ------------------------------


FILES = {
    "mesh": ('<asset><mesh name="m" file="/dev/zero"/></asset>', "<mesh file> /dev/zero: not a regular file"),
    "meshdir": ('<compiler meshdir="/dev"/><asset><mesh name="m" file="zero"/></asset>', "/dev/zero: not a regular"),
    "assetdir": ('<compiler assetdir="/dev"/><asset><texture name="t" type="2d" file="zero"/></asset>',
                 "<texture file> /dev/zero: not a regular"),
    "texture": ('<asset><texture name="t" type="cube" fileup="/dev/zero"/></asset>', "<texture fileup> /dev/zero"),
    "hfield": ('<asset><hfield name="h" file="/dev/zero" size="1 1 1 1"/></asset>', "<hfield file> /dev/zero"),
    "skin": ('<deformable><skin file="/dev/zero"/></deformable>', "<skin file> /dev/zero: not a regular"),
    "include": ('<include file="/dev/zero"/>', "<include file> /dev/zero: not a regular file"),
    "folder": ('<asset><mesh name="m" file="."/></asset>', "not a regular file"),
    "proc": ('<asset><mesh name="m" file="/proc/self/status"/></asset>', "/proc/self/status: empty"),
    "missing": ('<asset><mesh name="m" file="hull.stl"/></asset>', "hull.stl: not found"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(FILES))
def test_asset_files_that_are_not_regular_files_are_refused(tmp_path, case):
    """/dev/zero as a mesh, a texture (also below meshdir or assetdir), a height field, a skin or an included
    file, a folder, a /proc file (which says it is empty), a missing file: one line naming the element."""
    snippet, words = FILES[case]
    _refused(_with_top(tmp_path, snippet), words)


def test_a_symlink_to_dev_zero_in_an_included_file_is_refused(tmp_path):
    """The included file's own asset, found relative to the included file's folder."""
    (tmp_path / "parts").mkdir()
    (tmp_path / "parts" / "hull.stl").symlink_to("/dev/zero")
    (tmp_path / "parts" / "assets.xml").write_text('<mujoco><asset><mesh name="m" file="hull.stl"/></asset></mujoco>')
    _refused(_with_top(tmp_path, '<include file="parts/assets.xml"/>'), "parts/assets.xml line 1", "hull.stl: not a")


def test_the_cli_refuses_dev_zero_in_one_line_and_writes_nothing(tmp_path, capsys):
    """Through ``vtol-mj run`` (the old loader read /dev/zero to 24 GB, until the OOM killer ended it and
    left DIR and DIR.partial-PID behind)."""
    _with_top(tmp_path, '<asset><mesh name="m" file="/dev/zero"/></asset>', "quad.xml")
    (tmp_path / "s.toml").write_text(
        'name = "t"\nduration = 0.5\n[vehicle]\nmjcf = "quad.xml"\n[start]\nposition = [7, 7, 0]\n'
        "[goal]\nposition = [0, 0, 0]\n"
    )
    with memory_cap():
        code = main(["run", str(tmp_path / "s.toml"), "--out", str(tmp_path / "D"), "--no-rrd"])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert code == 2 and out == "" and len(lines) == 1 and "Traceback" not in err
    assert "quad.xml" in lines[0] and "<mesh file> /dev/zero: not a regular file" in lines[0]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["quad.xml", "s.toml"]


# -- sizes: what a vehicle file may make the setup read or build ---------------------------------


def _png_header(width: int, height: int) -> bytes:
    """The first 33 bytes of a PNG (signature and IHDR chunk) of ``width`` x ``height`` RGBA pixels."""
    ihdr = width.to_bytes(4, "big") + height.to_bytes(4, "big") + bytes([8, 6, 0, 0, 0])
    return b"\x89PNG\r\n\x1a\n" + (13).to_bytes(4, "big") + b"IHDR" + ihdr + b"\0\0\0\0"


def test_mjcf_larger_than_the_limit_is_refused(tmp_path):
    path = _with_top(tmp_path, f"<!-- {'x' * MAX_MJCF_BYTES} -->")
    _refused(path, "of MJCF", f"{MAX_MJCF_BYTES >> 20} MB")


def test_more_elements_than_the_limit_are_refused(tmp_path):
    """Geoms up to MAX_ELEMENTS elements in all set up; one more is refused (150 000 took more than 300 s)."""
    present = sum(isinstance(e.tag, str) for e in etree.fromstring(MENAGERIE_STYLE.read_bytes()).iter()) - 1
    geom = '<geom type="sphere" size=".001" mass="1e-6" group="2"/>'
    imu = '<site name="imu" pos="0 0 .02"/>'
    assert _scene(_variant(tmp_path, imu, imu + geom * (MAX_ELEMENTS - present))).vehicle.mass > 0
    _refused(_variant(tmp_path, imu, imu + geom * (MAX_ELEMENTS - present + 1)), f"more than the {MAX_ELEMENTS} XML")


@pytest.mark.parametrize(
    "snippet",
    [
        '<asset><mesh name="m" file="big.stl"/></asset>',  # a 65 MB file (sparse)
        '<asset><texture name="t" type="2d" file="bomb.png"/></asset>',  # 33 bytes, 8192 x 8192 pixels decoded
        '<asset><texture name="t" type="2d" builtin="checker" width="30000" height="30000"/></asset>',  # 3.6 GB
        '<asset><texture name="t" type="skybox" builtin="gradient" width="20000"/></asset>',
        '<asset><hfield name="h" nrow="20000" ncol="20000" size="1 1 1 1"/></asset>',
        '<custom><numeric name="n" size="1000000000"/></custom>',
    ],
)
def test_asset_data_beyond_the_limit_is_refused(tmp_path, snippet):
    """Files, decoded PNGs and what MuJoCo generates count together against MAX_ASSET_BYTES."""
    with open(tmp_path / "big.stl", "wb") as f:
        f.truncate(MAX_ASSET_BYTES + 1)
    (tmp_path / "bomb.png").write_bytes(_png_header(8192, 8192))
    _refused(_with_top(tmp_path, snippet), "of asset data in all", f"{MAX_ASSET_BYTES >> 20} MB")


def test_a_flexcomp_counts_its_points_as_elements(tmp_path):
    snippet = '<flexcomp name="f" type="grid" count="20 20 20" spacing=".1 .1 .1" dim="3"/>'
    _refused(_variant(tmp_path, "</body>", "</body>" + snippet), "<flexcomp>", "XML elements")


def test_an_include_cycle_and_a_doctype_are_refused(tmp_path):
    _refused(_with_top(tmp_path, '<include file="v.xml"/>'), "includes itself")
    doctype = '<?xml version="1.0"?><!DOCTYPE mujoco [<!ENTITY e SYSTEM "/dev/zero">]>'
    path = tmp_path / "d.xml"
    path.write_text(
        doctype
        + MENAGERIE_STYLE.read_text().replace(
            "<worldbody>", "<custom><text name='t' data='x'/>&e;</custom><worldbody>", 1
        )
    )
    _refused(path, "DOCTYPE")


# -- <option>, <flag>, <size>: the harness's physics, and the summary names what it replaced ------------


def _options(m: mujoco.MjModel) -> dict:
    return {a: np.asarray(getattr(m.opt, a)).tolist() for a in dir(m.opt) if not a.startswith("_")}


OPTIONS = {
    "gravity": ('<option gravity="0 0 0"/>', {"gravity": "0.0 0.0 0.0"}),
    "wind, magnetic": ('<option wind="5 0 0" magnetic="0 0 1"/>', {"wind": "5.0 0.0 0.0", "magnetic": "0.0 0.0 1.0"}),
    "contact override": ('<option o_margin="0.1" o_solref="0.05 1"><flag override="enable"/></option>',
                         {"o_margin": "0.1", "o_solref": "0.05 1.0", "flag.override": "enable"}),
    "solver": ('<option integrator="implicitfast" cone="elliptic" impratio="10" iterations="5" solver="PGS"/>',
               {"integrator": "implicitfast", "cone": "elliptic", "impratio": "10.0", "iterations": "5"}),
    "actuator groups": ('<option actuatorgroupdisable="0"/>', {"actuatorgroupdisable": "0"}),
    "flags off": ('<option><flag gravity="disable" contact="disable" clampctrl="disable" actuation="disable"/>'
                  "</option>", {"flag.gravity": "disable", "flag.contact": "disable", "flag.clampctrl": "disable"}),
    "flags on": ('<option sleep_tolerance="1"><flag sleep="enable" energy="enable"/></option>',
                 {"sleep_tolerance": "1.0", "flag.sleep": "enable", "flag.energy": "enable"}),
    "size": ('<size memory="1G" nuserdata="10" nkey="3"/>', {"size.memory": "1G", "size.nkey": "3"}),
}  # fmt: skip


@pytest.fixture(scope="module")
def plain_scene():
    return _scene(MENAGERIE_STYLE)


@pytest.mark.parametrize("case", sorted(OPTIONS))
def test_the_files_physics_settings_are_replaced_and_reported(tmp_path, plain_scene, case):
    """Every <option> attribute but the air's, every <flag>, every <size>: MuJoCo runs with the harness's
    values (the same model as from the file without them), and physics_settings names each one."""
    snippet, reported = OPTIONS[case]
    try:
        scene = _scene(_with_top(tmp_path, snippet))
    except VehicleError as err:  # sleep_tolerance, actuatorgroupdisable: newer than the oldest dm_control allowed
        if "is not a valid attribute" not in str(err):
            raise
        pytest.skip(f"{case}: not in this dm_control's MJCF schema ({err})")
    assert _options(scene.model) == _options(plain_scene.model)
    assert scene.model.nuserdata == plain_scene.model.nuserdata and scene.model.nkey == plain_scene.model.nkey
    replaced = scene.physics_settings["replaced_from_vehicle_file"]
    assert replaced["timestep"] == "0.01" and reported.items() <= replaced.items()
    assert scene.physics_settings["density"] == 1.225  # the air stays the file's


def test_a_files_headlight_does_not_conflict_with_the_arenas(tmp_path, plain_scene):
    scene = _scene(_with_top(tmp_path, '<visual><headlight ambient="1 1 1"/></visual>'))
    assert scene.vehicle.B.tolist() == plain_scene.vehicle.B.tolist() and scene.vehicle.mass == plain_scene.vehicle.mass


# -- actuators and masses as MuJoCo reads them ---------------------------------------------------


def test_an_empty_ctrlrange_is_refused(tmp_path):
    """MuJoCo (autolimits) leaves an actuator with ctrlrange lo >= hi unlimited, silently."""
    _refused(_variant(tmp_path, '<motor ctrlrange="0 10"/>', '<motor ctrlrange="10 0"/>'),
             "actuator 'thrust1': ctrlrange 10 0 is empty")  # fmt: skip


def test_an_unlimited_actuator_has_no_fraction_of_a_limit(tmp_path):
    """ctrlrange "0 0" is MuJoCo's "no range": unlimited actuators, whose largest command is no fraction of
    anything (None in the summary, n/a printed; it was 0 %)."""
    path = _variant(tmp_path, '<motor ctrlrange="0 10"/>', '<motor ctrlrange="0 0"/>')
    assert np.all(np.isinf(_scene(path).vehicle.ranges))
    sc = from_dict({**BASE_SCENARIO, "duration": 0.2, "vehicle": {"mjcf": "v.xml"}}, source_dir=str(tmp_path))
    summary = vtol_mj.run(sc).summary
    assert summary.physics_steps > 0 and set(summary.max_actuator_fraction.values()) == {None}


def test_a_massless_vehicle_is_named_in_vtol_mjs_words(tmp_path):
    """MuJoCo's reason and element, without dm_control's advice to run with its --pymjcf_debug flag."""
    text = MENAGERIE_STYLE.read_text()
    for mass in ('mass=".4"', 'mass=".2"', 'mass=".05"', 'mass=".12"'):
        text = text.replace(mass, 'mass="0"')
    (tmp_path / "v.xml").write_text(text)
    # MuJoCo's words differ by version: "mass and inertia of moving bodies must be larger than mjMINVAL" (3.3 on,
    # the free body named), "body mass is too small, cannot compute center of mass ('quad')" (3.2).
    message = _refused(tmp_path / "v.xml", "MuJoCo cannot compile it", "mass")
    assert "free body" in message or "'quad'" in message, message


# -- scenario types and bounds -------------------------------------------------------------------

SCENARIO = (
    'name = "t"\nduration = 5.0\n[start]\nposition = [7, 7, 0]\n[goal]\nposition = [0, 0, 0]\n'
    "[[obstacles]]\ncenter = [3.5, 3.5, 0.0]\nradius = 1.0\n"
)


@pytest.mark.parametrize(
    "text, field",
    [
        (SCENARIO + "[noise]\nseed = true\n", "noise.seed: Input should be a valid integer"),
        (SCENARIO + '[controller]\nhorizon = "20"\n', "controller.horizon: Input should be a valid integer"),
        (SCENARIO + "[controller]\nhorizon = 20.0\n", "controller.horizon"),
        (SCENARIO + "[controller]\ninflate = 1\n", "controller.inflate: Input should be a valid boolean"),
        (SCENARIO + '[controller]\ngamma = "0.1"\n', "controller.gamma: Input should be a valid number"),
        (SCENARIO.replace("center = [3.5, 3.5, 0.0]", "center = [1e300, 3.5, 0.0]"), "obstacles.0.center.0"),
        (SCENARIO.replace("radius = 1.0", "radius = 1e300"), "obstacles.0.radius"),
        (SCENARIO + "[controller]\nposition_min = [-1e300, -50, -50]\n", "controller.position_min.0"),
        (SCENARIO + "[controller]\ndt = 1e300\n", "controller.dt"),
        (SCENARIO + "[controller]\nq_yaw = [0.0, 0.5]\n", "controller.q_yaw.0"),
        (SCENARIO + "[controller]\nq_chain = [1e300, 1, 1, 1]\n", "controller.q_chain.0"),
        (SCENARIO + "[controller]\nacc_max = [1e300, 1, 1]\n", "controller.acc_max.0"),
        (SCENARIO + "[controller]\nnoise_margin = 1e300\n", "controller.noise_margin"),
        (SCENARIO + "[noise]\nvariance = 1e300\n", "noise.variance"),
        (SCENARIO + "[estimator]\nprocess_std = [1e300, 1, 1, 1]\n", "estimator.process_std.0"),
        (SCENARIO + "[physics]\ndensity = 1e300\n", "physics.density"),
        (SCENARIO + "x = " + "[" * 5000 + "]" * 5000 + "\n", "nested too deeply"),
    ],
)
def test_scenario_types_are_strict_and_numbers_bounded(tmp_path, text, field):
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ") and "\n" not in message and field in message, message


def test_integers_are_floats_where_floats_are_asked_and_a_bom_is_read(tmp_path):
    path = tmp_path / "s.toml"
    path.write_bytes(b"\xef\xbb\xbf" + SCENARIO.replace("duration = 5.0", "duration = 5").encode())
    sc = load_scenario(path)
    assert sc.duration == 5.0 and isinstance(sc.duration, float) and sc.source_text.startswith("name")


def test_a_newline_in_a_key_or_a_file_name_stays_on_one_line(tmp_path):
    """A file's quoted key, or a vehicle file's name, with a newline: escaped in the one line (\\n)."""
    path = tmp_path / "s.toml"
    path.write_text(SCENARIO + '[controller]\n"ho\\nrizon" = 20\n')
    with pytest.raises(ScenarioError, match=r"controller\.ho\\nrizon: unknown key"):
        load_scenario(path)
    path.write_text(SCENARIO + '[vehicle]\nmjcf = "a\\nb.xml"\n')
    with pytest.raises(ScenarioError, match=r"a\\nb\.xml: no such file") as info:
        scene_for(load_scenario(path))
    assert "\n" not in str(info.value)


def test_the_noise_override_is_bounded():
    with pytest.raises(ScenarioError, match="command line: noise.variance: Input should be less than or equal"):
        with_overrides(from_dict(BASE_SCENARIO), "command line", noise_var=1e300)


def test_summary_json_is_strict_json(tmp_path):
    """Non-finite floats are written as null, never Infinity or NaN (not JSON)."""
    write_json(tmp_path / "s.json", {"a": math.inf, "b": [np.nan, 1.5], "c": np.float64(-np.inf)})

    def refuse(constant):
        raise ValueError(constant)

    assert json.loads((tmp_path / "s.json").read_text(), parse_constant=refuse) == {"a": None, "b": [None, 1.5],
                                                                                      "c": None}  # fmt: skip


# -- fuzzing -------------------------------------------------------------------------------------


def _leaves(node, path=()):
    """Paths to the scalars and arrays of a scenario dict."""
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _leaves(v, (*path, k))
    elif isinstance(node, list) and node and isinstance(node[0], dict):
        for i, v in enumerate(node):
            yield from _leaves(v, (*path, i))
    else:
        yield path


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, int | str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k, ensure_ascii=False)} = {_toml_value(x)}" for k, x in v.items()) + "}"


def _toml(data: dict) -> str:
    """A scenario dict as TOML: top-level values, then ``[tables]`` and ``[[arrays of tables]]``."""
    lines, tables = [], []
    for k, v in data.items():
        key = json.dumps(k, ensure_ascii=False)
        if isinstance(v, dict):
            tables += [f"[{key}]", *(f"{json.dumps(a, ensure_ascii=False)} = {_toml_value(x)}" for a, x in v.items())]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for x in v:
                tables += [
                    f"[[{key}]]",
                    *(f"{json.dumps(a, ensure_ascii=False)} = {_toml_value(y)}" for a, y in x.items()),
                ]
        else:
            lines.append(f"{key} = {_toml_value(v)}")
    return "\n".join([*lines, *tables]) + "\n"


def _without_none(node):
    if isinstance(node, dict):
        return {k: _without_none(v) for k, v in node.items() if v is not None}
    return [_without_none(v) for v in node] if isinstance(node, list) else node


#: Every field of the schema, at its value in a valid scenario (TOML has no null: unset fields left out).
FULL = _without_none(from_dict(BASE_SCENARIO).model_dump(mode="python"))
FULL = json.loads(json.dumps(FULL))  # tuples as lists, as TOML gives them
PATHS = sorted(_leaves(FULL), key=str) + [("controller", "snap_max"), ("noise", "position"), ("physics", "density")]
TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=8)
SCALARS = st.one_of(
    st.booleans(),
    st.integers(-(2**70), 2**70),
    st.floats(),
    st.sampled_from([0, -1, 1, 2**63, 1e6, 1e6 + 1, 1e300, -1e300, 5e-324, 1.7976931348623157e308]),
    TEXT,
)
VALUES = st.one_of(SCALARS, st.lists(SCALARS, max_size=5), st.dictionaries(TEXT, SCALARS, max_size=2))
SET = st.tuples(st.just("set"), st.sampled_from(PATHS), VALUES)
EDITS = st.lists(
    st.one_of(
        SET,
        SET,
        SET,  # most edits set a field: an unknown key or a missing one is refused before the rest is read
        st.tuples(st.just("delete"), st.sampled_from(PATHS), st.none()),
        st.tuples(st.just("add"), st.sampled_from([(), ("controller",), ("noise",), ("obstacles", 0)]),
                  st.tuples(TEXT, VALUES)),
    ),
    min_size=1, max_size=4,
)  # fmt: skip


def _edit(data: dict, op: str, path: tuple, value) -> None:
    node = data
    for k in path[:-1] if op != "add" else path:
        node = node[k] if isinstance(k, int) or k in node else node.setdefault(k, {})
    if op == "set":
        node[path[-1]] = value
    elif op == "delete":
        node.pop(path[-1], None)
    else:
        node[value[0]] = value[1]


@settings(
    max_examples=600, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(edits=EDITS, bom=st.booleans())
def test_the_scenario_loader_raises_only_scenario_errors(tmp_path, edits, bom):
    """Random TOML documents from the schema (wrong types, missing keys, extreme numbers, unicode keys
    and strings, a byte-order mark): a Scenario, or ScenarioError with one line naming the file."""
    data = json.loads(json.dumps(FULL))
    for op, path, value in edits:
        try:
            _edit(data, op, path, value)
        except (TypeError, IndexError, KeyError, AttributeError):
            continue  # an earlier edit took the place away
    path = tmp_path / "s.toml"
    path.write_text(("\ufeff" if bom else "") + _toml(data), encoding="utf-8")
    try:
        sc = load_scenario(path)
    except ScenarioError as err:
        message = str(err)
        assert message.startswith(f"{path}: ") and "\n" not in message and len(message) < 600, message
        return
    assert isinstance(sc, Scenario) and math.isfinite(sc.duration)
    assert all(abs(c) <= 1e6 for o in sc.obstacles for c in o.center)


#: Values an attribute is set to: extreme, wrong, empty, or files that are not files.
ODD = ["", "0", "-1", "1e308", "-1e308", "nan", "inf", "x", "0 0", "1 0", "1e-300", "0 0 0 0 0 0", "true",
       "/dev/zero", "missing.stl", "1 2 3 4 5 6 7 8 9 10", "disable", "quad", "-0.5 0.5"]  # fmt: skip
ATTRIBUTES = ["mass", "size", "pos", "quat", "ctrlrange", "ctrllimited", "gear", "class", "childclass", "name",
              "file", "type", "fromto", "density", "site", "contype", "gaintype", "dyntype", "biastype"]  # fmt: skip
EXTRA = [
    '<option gravity="0 0 0" wind="1 2 3"/>',
    '<option><flag contact="disable" gravity="disable"/></option>',
    '<size memory="100G" nkey="100000000"/>',
    '<asset><mesh name="zz" file="/dev/zero"/></asset>',
    '<include file="/dev/zero"/>',
    '<include file="missing.xml"/>',
    '<asset><texture name="zt" type="2d" file="missing.png"/></asset>',
    '<asset><texture name="zb" type="2d" builtin="checker" width="100000" height="100000"/></asset>',
    '<compiler meshdir="/dev" assetdir="/proc"/>',
    '<visual><headlight ambient="1 1 1"/></visual>',
    '<worldbody><body name="other"><freejoint/><geom size=".1"/></body></worldbody>',
]
XML_EDITS = st.lists(
    st.one_of(
        st.tuples(st.just("delete"), st.integers(0, 10**6), st.none()),
        st.tuples(st.just("duplicate"), st.integers(0, 10**6), st.none()),
        st.tuples(st.just("drop"), st.integers(0, 10**6), st.integers(0, 10**6)),
        st.tuples(st.just("set"), st.integers(0, 10**6), st.tuples(st.sampled_from(ATTRIBUTES), st.sampled_from(ODD))),
        st.tuples(st.just("add"), st.sampled_from(EXTRA), st.none()),
    ),
    min_size=1, max_size=4,
)  # fmt: skip


def _mutated(source: Path, edits) -> bytes:
    root = etree.fromstring(source.read_bytes())
    for op, where, what in edits:
        elements = [e for e in root.iter() if isinstance(e.tag, str) and e is not root]
        if op == "add":
            for child in etree.fromstring(f"<mujoco>{where}</mujoco>"):
                root.insert(1, child)
            continue
        if not elements:
            continue
        element = elements[where % len(elements)]
        if op == "delete":
            element.getparent().remove(element)
        elif op == "duplicate":
            element.addnext(etree.fromstring(etree.tostring(element)))
        elif op == "drop" and element.attrib:
            del element.attrib[sorted(element.attrib)[what % len(element.attrib)]]
        elif op == "set":
            element.set(*what)
    return etree.tostring(root)


@settings(
    max_examples=400, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(source=st.sampled_from([MENAGERIE_STYLE, MODELS / "x4.xml"]), edits=XML_EDITS)
def test_the_vehicle_loader_raises_only_vehicle_errors(tmp_path, source, edits):
    """Mutations of the menagerie-style file and of x4.xml (elements deleted or doubled, attributes removed
    or set to extreme or wrong values, files that are devices or missing, physics settings, sizes):
    the scene builds, or VehicleError / ScenarioError says why in one line naming the file."""
    path = tmp_path / "v.xml"
    path.write_bytes(_mutated(source, edits))
    try:
        scene = _scene(path)
    except ScenarioError as err:  # VehicleError is one
        message = str(err)
        assert message.startswith(f"vehicle.mjcf: {path}: ") and "\n" not in message and "pymjcf" not in message
        return
    assert scene.vehicle.mass > 0 and np.all(np.isfinite(scene.vehicle.B))


def test_json_files_are_written_whole_and_readable_whatever_the_umask(tmp_path, monkeypatch):
    """summary.json, sweep.json and aggregate.json go through one writer: mode 0644 under any umask, and a
    write that fails (a full disk) leaves neither a half-written file nor its temporary."""
    old = os.umask(0o077)
    try:
        write_json(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644
    assert json.loads((tmp_path / "a.json").read_text()) == {"x": 1}

    def full(*args):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full)
    with pytest.raises(OSError):
        write_json(tmp_path / "b.json", {"x": 2})
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json"]


def test_report_refuses_a_scenario_without_an_obstacle_in_one_line(tmp_path, capsys):
    """Its claims are about avoiding an obstacle: refused before any run (it ended in a traceback after the
    runs)."""
    path = tmp_path / "empty.toml"
    path.write_text(
        'name = "empty"\nduration = 5.0\n[start]\nposition = [7.0, 7.0, 0.0]\n[goal]\nposition = [0.0, 0.0, 0.0]\n'
    )
    assert main(["report", "--quick", "--scenario", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "empty has no obstacle" in err
    assert not (tmp_path / "r").exists()
