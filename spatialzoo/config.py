"""Declarative validation of the zoo's JSON configs: a dataclass of defaults plus one constraint per field.

    RULES = {"n_particles": integer(low=2), "kind": one_of(KINDS), "max_range": number(0.5, 20)}
    cfg = load_dataclass(RFIDConfig, raw, RULES)

``load_dataclass`` refuses unknown keys (naming the known ones), converts the values that need it (a JSON list
to a tuple), builds the dataclass and checks every field, defaults included, raising ``ValueError("config.NAME:
must be EXPECTED, got VALUE")``. A small table rather than a library such as pydantic: the configs are flat
dataclasses of a handful of scalars, the messages are the CLI's contract, and a dependency would be one more
lower bound to keep for five checks per model.

``check_values`` applies such a table to function arguments and settings objects.

``read_json`` reads the JSON files a user hands the zoo (market files, sensor models), with errors that name
the file.
"""

import dataclasses
import json
import math
import numbers
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple


class Constraint(NamedTuple):
    """``check(value) -> bool`` (exceptions count as False), the phrase after "must be", and an optional
    conversion applied to the raw JSON value first."""

    check: Callable[[Any], bool]
    expected: str
    convert: Callable[[Any], Any] | None = None


def _is_int(v) -> bool:
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)  # numpy integers too


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def integer(low: int | None = None, high: int | None = None) -> Constraint:
    """An integer in [low, high] (either bound optional); booleans are refused."""
    bounds = " and ".join(p for p in (f">= {low}" if low is not None else "",
                                      f"<= {high}" if high is not None else "") if p)
    return Constraint(lambda v: _is_int(v) and (low is None or v >= low) and (high is None or v <= high),
                      f"an integer {bounds}".strip())


def number(low: float | None = None, high: float | None = None, *, low_open: bool = False,
           high_open: bool = False, what: str = "a number") -> Constraint:
    """A finite number in the interval from ``low`` to ``high`` (open at an end when ``*_open``; a bound may be
    None)."""

    def check(v):
        if not _is_number(v) or not math.isfinite(v):
            return False
        if low is not None and (v <= low if low_open else v < low):
            return False
        return high is None or (v < high if high_open else v <= high)

    if low is not None and high is not None:
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        expected = f"{what} in {interval}"
    elif low is not None:
        expected = f"{what} {'>' if low_open else '>='} {low:g}"
    elif high is not None:
        expected = f"{what} {'<' if high_open else '<='} {high:g}"
    else:
        expected = what
    return Constraint(check, expected)


def count(low: int = 1) -> Constraint:
    """An integer >= ``low`` (0 or 1), said as "a positive integer" / "a non-negative integer"."""
    return integer(low=low)._replace(expected="a positive integer" if low == 1 else "a non-negative integer")


WORKERS = Constraint(lambda v: v is None or count(1).check(v), "a positive integer")
"""The processes running a sampler's chains: a positive integer, or None (one per chain, at most one per core)."""


def boolean() -> Constraint:
    return Constraint(lambda v: isinstance(v, bool), "true or false")


def one_of(options) -> Constraint:
    options = tuple(options)
    return Constraint(lambda v: v in options, f"one of {', '.join(map(repr, options))}")


def load_dataclass(cls, raw: Mapping | None, constraints: Mapping[str, Constraint], where: str = "config"):
    """An instance of the dataclass ``cls`` from the JSON object ``raw`` (None: the defaults), every field
    checked by ``constraints`` (module docstring); ValueError on unknown keys or a bad value."""
    raw = dict(raw or {})
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(raw) - set(names))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown} (unknown config keys are refused, not ignored); "
                         f"known keys {sorted(names)}")
    values = {}
    for key, value in raw.items():
        rule = constraints.get(key)
        if rule is not None and rule.convert is not None:
            try:
                value = rule.convert(value)
            except (TypeError, ValueError):
                raise ValueError(f"{where}.{key}: must be {rule.expected}, got {value!r}") from None
        values[key] = value
    obj = cls(**values)
    check_values({name: getattr(obj, name) for name in constraints}, constraints, where)
    return obj


def check_values(values: Mapping[str, Any], constraints: Mapping[str, Constraint], where: str | None = None,
                 sep: str = ": "):
    """Check ``values[name]`` by each constraint in the order of ``constraints`` (the same table as
    ``load_dataclass``'s, for function arguments and settings objects; ``values`` may hold more names);
    ValueError("WHERE.NAME: must be EXPECTED, got VALUE") (no "WHERE." when None; ``sep`` in place of ": ") on
    the first that fails."""
    for name, rule in constraints.items():
        value = values[name]
        try:
            ok = bool(rule.check(value))
        except (TypeError, ValueError, IndexError):
            ok = False
        if not ok:
            raise ValueError(f"{where + '.' if where else ''}{name}{sep}must be {rule.expected}, got {value!r}")


def read_json(path, fmt: str | None = None, what: str = "file"):
    """The parsed JSON of the file ``path``. ``fmt``: the value must also be a JSON object whose "format" is
    ``fmt`` (a versioned file format such as "spatialzoo.rfid.sensor/1"). Every refusal is a ValueError
    "WHAT: 'PATH': ..." naming the file: no such file, a folder, not UTF-8 JSON, not an object, another format."""
    where = f"{what}: {str(path)!r}"
    try:
        with open(path, encoding="utf-8") as f:
            raw = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{where}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{where}: is a folder, not a JSON file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{where}: not valid JSON ({err})") from None
    if fmt is not None:
        if not isinstance(raw, dict):
            raise ValueError(f"{where}: must hold a JSON object, got {type(raw).__name__}")
        if raw.get("format") != fmt:
            raise ValueError(f"{where}: format: expected {fmt!r}, got {raw.get('format')!r}")
    return raw
