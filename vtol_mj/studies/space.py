"""The search space of ``vtol-mj falsify``: scenario fields with bounds or choices, and the unit cube it maps.

A space is a TOML table (the scenario's ``[falsify.space]``, or the ``[space]`` of a ``--space FILE``) whose keys
name scenario fields, by dotted name (``obstacles.0.center``) or short override name (``seed``, ``gamma``:
:data:`~vtol_mj.sim.scenario.OVERRIDES`), and whose values are

- ``[LOW, HIGH]``: a scalar field searched between the bounds; an integer field (the base scenario's value is
  an integer: ``noise.seed``, ``controller.horizon``) gives an integer dimension, both bounds included;
- ``[[LOW...], [HIGH...]]``: a vector field (``obstacles.0.center``, ``start.position``,
  ``disturbance.wind_force``), component by component; a component whose bounds are equal is held there;
- ``{choices = [A, B, ...]}``: one of the values (``safety = {choices = ["cbf", "ed"]}``).

Every searched scalar is one coordinate of the unit cube ``[0, 1]^d`` the optimizers search
(:meth:`Space.values`). A bound is checked against the field's own validation (``gamma = [0, 0.5]`` is refused:
``controller.gamma`` must be above 0); a point whose scenario does not validate as a whole (the obstacle moved
over the start) is not a bad space but an ``invalid`` point, recorded as such when it is asked for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..sim.scenario import OVERRIDES, Scenario, ScenarioError, from_dict, set_field


@dataclass(frozen=True)
class Dimension:
    """One searched scalar: ``field`` (dotted; ``index`` the component of a vector field, else None), a float or
    integer range ``[low, high]``, or ``choices``."""

    field: str
    index: int | None
    low: float = 0.0
    high: float = 1.0
    integer: bool = False
    choices: tuple[Any, ...] | None = None

    @property
    def name(self) -> str:
        return self.field if self.index is None else f"{self.field}.{self.index}"

    def value(self, u: float) -> Any:
        """The value at the unit coordinate ``u`` in [0, 1]."""
        u = min(max(float(u), 0.0), 1.0)
        if self.choices is not None:
            return self.choices[min(int(u * len(self.choices)), len(self.choices) - 1)]
        if self.integer:
            lo, hi = int(self.low), int(self.high)
            return min(lo + int(math.floor(u * (hi - lo + 1))), hi)
        return self.low + u * (self.high - self.low)


@dataclass(frozen=True)
class Field:
    """A field the space sets: a scalar (``dims`` one :class:`Dimension`), or a vector whose components are
    searched (``dims``) or held (``fixed``: component -> value)."""

    field: str
    dims: tuple[Dimension, ...]
    fixed: dict[int, float]
    length: int | None  # a vector's length, None for a scalar


@dataclass(frozen=True)
class Space:
    """The fields a falsification searches, in the order given; :attr:`dims` the unit cube's coordinates."""

    fields: tuple[Field, ...]

    @property
    def dims(self) -> list[Dimension]:
        return [d for f in self.fields for d in f.dims]

    def values(self, u: np.ndarray | list[float]) -> dict[str, Any]:
        """The scenario fields (dotted) and their values at the unit point ``u`` (one coordinate per dimension)."""
        u = list(u)
        if len(u) != len(self.dims):
            raise ValueError(f"a point of {len(self.dims)} coordinates expected, got {len(u)}")
        out: dict[str, Any] = {}
        it = iter(u)
        for f in self.fields:
            if f.length is None:
                out[f.field] = f.dims[0].value(next(it))
                continue
            vec: list[Any] = [None] * f.length
            for i, v in f.fixed.items():
                vec[i] = v
            for d in f.dims:
                vec[d.index] = d.value(next(it))  # type: ignore[index]
            out[f.field] = vec
        return out

    def describe(self) -> dict[str, Any]:
        """The space as plain data (``falsify.json``, its identity)."""
        return {
            d.name: {"choices": list(d.choices)}
            if d.choices is not None
            else [d.low, d.high, "int" if d.integer else "float"]
            for d in self.dims
        }


def scenario_at(base: Scenario, values: dict[str, Any], origin: str | None = None) -> Scenario:
    """``base`` with the fields set to ``values`` (dotted names), validated as a whole (:class:`ScenarioError`)."""
    data = base.model_dump(mode="python")
    for field, value in values.items():
        set_field(data, field, value)
    label = origin or f"{base.name} [" + ", ".join(f"{k}={v}" for k, v in values.items()) + "]"
    return from_dict(data, origin=label, source_text=base.source_text, source_dir=base.source_dir)


def _get(data: Any, dotted: str) -> Any:
    node = data
    for part in dotted.split("."):
        if isinstance(node, (list, tuple)):
            try:
                node = node[int(part)]
            except (ValueError, IndexError):
                raise KeyError(dotted) from None
        elif isinstance(node, dict) and part in node:
            node = node[part]
        else:
            raise KeyError(dotted)
    return node


def _number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def parse_space(table: Any, base: Scenario, where: str = "falsify.space") -> Space:
    """The space of a TOML table (see the module docstring), each field checked against ``base``;
    :class:`ScenarioError` with one line naming ``where.KEY`` for any problem."""
    if not isinstance(table, dict) or not table:
        raise ScenarioError(f"{where}: expected a table of fields to search (e.g. seed = [0, 999])")
    data = base.model_dump(mode="python")
    fields: list[Field] = []
    seen: set[str] = set()
    for key, spec in table.items():
        at = f"{where}.{key}"
        field = str(OVERRIDES.get(key, key))
        if field in seen:
            raise ScenarioError(f"{at}: {field} given twice")
        seen.add(field)
        try:
            current = _get(data, field)
        except KeyError:
            raise ScenarioError(f"{at}: no such scenario field (a dotted name such as obstacles.0.center, or one "
                                f"of {', '.join(OVERRIDES)})") from None  # fmt: skip
        if isinstance(current, dict):
            raise ScenarioError(f"{at}: is a section, not a field")
        fields.append(_field(at, field, spec, current))
    space = Space(tuple(fields))
    if not space.dims:
        raise ScenarioError(f"{where}: every bound is fixed: nothing to search")
    for f in space.fields:
        _check_bounds(base, f, where)
    return space


def _field(at: str, field: str, spec: Any, current: Any) -> Field:
    if isinstance(spec, dict):
        if set(spec) != {"choices"} or not isinstance(spec["choices"], list) or not spec["choices"]:
            raise ScenarioError(f"{at}: expected {{choices = [A, B, ...]}} with at least one value")
        return Field(field, (Dimension(field, None, choices=tuple(spec["choices"])),), {}, None)
    if not isinstance(spec, list) or len(spec) != 2:
        raise ScenarioError(f"{at}: expected [LOW, HIGH], [[LOW, ...], [HIGH, ...]] or {{choices = [...]}}")
    lo, hi = spec
    if isinstance(current, bool):
        raise ScenarioError(f"{at}: a true/false field: give {{choices = [false, true]}}")
    if isinstance(current, (list, tuple)) or isinstance(lo, list) or isinstance(hi, list):
        n = len(current) if isinstance(current, (list, tuple)) else None
        if (
            not (isinstance(lo, list) and isinstance(hi, list))
            or len(lo) != len(hi)
            or (n is not None and len(lo) != n)
        ):
            raise ScenarioError(f"{at}: expected [[LOW, ...], [HIGH, ...]] of {n or 'equal'} numbers each")
        dims, fixed = [], {}
        for i, (a, b) in enumerate(zip(lo, hi)):
            _ordered(f"{at}.{i}", a, b)
            if a == b:
                fixed[i] = float(a)
            else:
                dims.append(Dimension(field, i, float(a), float(b)))
        return Field(field, tuple(dims), fixed, len(lo))
    _ordered(at, lo, hi)
    integer = isinstance(current, int) or (current is None and isinstance(lo, int) and isinstance(hi, int))
    if integer and not (float(lo).is_integer() and float(hi).is_integer()):
        raise ScenarioError(f"{at}: an integer field: give integer bounds")
    if lo == hi:
        raise ScenarioError(f"{at}: LOW equals HIGH: nothing to search (set the field in the scenario instead)")
    return Field(field, (Dimension(field, None, float(lo), float(hi), integer=integer),), {}, None)


def _ordered(at: str, lo: Any, hi: Any) -> None:
    if not (_number(lo) and _number(hi)):
        raise ScenarioError(f"{at}: bounds must be finite numbers, got [{lo!r}, {hi!r}]")
    if lo > hi:
        raise ScenarioError(f"{at}: reversed bounds [{lo}, {hi}] (LOW must not exceed HIGH)")


def _check_bounds(base: Scenario, f: Field, where: str) -> None:
    """Each bound (each choice) of ``f``, set alone on ``base``, must pass the field's own validation; an error
    that names another field (the obstacle then covers the start) is the point's, not the bound's."""
    for d in f.dims:
        ends = list(d.choices) if d.choices is not None else [d.low, d.high]
        for end in ends:
            if f.length is None:
                value: Any = int(end) if d.integer else end
            else:
                current = _get(base.model_dump(mode="python"), f.field)
                value = list(current)
                for i, v in f.fixed.items():
                    value[i] = v
                value[d.index] = end
            try:
                scenario_at(base, {f.field: value}, origin="falsify")
            except ScenarioError as err:
                msg = str(err).removeprefix("falsify: ")
                named = msg.partition(": ")[0]
                if named == f.field or named.startswith(f.field + "."):
                    raise ScenarioError(f"{where}: {d.name}: bound {end!r} out of range: {msg}") from None
