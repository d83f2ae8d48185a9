"""Fuzzing the config loader on the project's real schemas (``ahs fit``, ``ahs sample``,
experiment files): random TOML documents, random dicts through ``from_dict`` and random
``--set`` strings give a config or an InputError, never any other exception.

The documents are drawn along the schema (its real keys, values of the right type or
of any type), so they reach the type checks and the dataclasses' ``__post_init__``
rather than stopping at the first unknown key.  Derandomised, a few seconds each.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tempfile
import types
import typing
from pathlib import Path
from typing import Any

from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from ahs.config import from_dict, load_config, parse_override
from ahs.errors import InputError
from ahs.fit.run import FitConfig
from ahs.infer.posterior import PosteriorConfig
from ahs.study.config import ExperimentConfig

FUZZ = settings(max_examples=200, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
SCHEMAS = (FitConfig, PosteriorConfig, ExperimentConfig)

keys = st.text(st.characters(codec="ascii", categories=("L", "N")) | st.sampled_from("_-"),
               min_size=1, max_size=8)
scalars = st.one_of(st.booleans(), st.integers(-(2**63), 2**63 - 1),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=8))
toml_values = st.recursive(
    scalars, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(keys, inner, max_size=3),
    max_leaves=6)


def typed(tp: Any) -> st.SearchStrategy[Any]:
    """Values of (about) the type ``tp``: in range or not, for the dataclasses' checks."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if dataclasses.is_dataclass(tp):
        return tables(tp)
    if origin in (typing.Union, types.UnionType):
        return st.one_of([typed(a) for a in args if a is not type(None)])
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(typed(args[0]), max_size=4)
        return st.tuples(*map(typed, args)).map(list) | st.lists(typed(args[0]), max_size=3)
    if tp is bool:
        return st.booleans()
    if tp is int:
        return st.integers(-5, 5) | st.integers(-(2**63), 2**63 - 1)
    if tp is float:
        return (st.floats(-10, 10) | st.floats(allow_nan=False, allow_infinity=True)
                | st.integers(-5, 5))
    if tp is str:
        return st.sampled_from(["lifted", "icp", "auto", "cauchy", "points", "render", "loop",
                                "convergence", "x"]) | st.text(max_size=6)
    if tp is dict or origin is dict:
        return st.dictionaries(keys, toml_values, max_size=3)
    return toml_values


def tables(cls: type) -> st.SearchStrategy[dict[str, Any]]:
    """Tables along the schema ``cls``: some of its keys (right type or any value),
    now and then a misspelt or unknown one."""
    hints = typing.get_type_hints(cls)
    fields = [f for f in dataclasses.fields(cls) if f.init]
    optional = {f.name: typed(hints[f.name]) | toml_values for f in fields}
    return st.fixed_dictionaries({}, optional=optional) | st.dictionaries(
        st.sampled_from([f.name for f in fields]) | keys, toml_values, max_size=3)


# -- a minimal TOML writer (the standard library only reads TOML) -------------------------
def toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string (or, rarely, an error)
    if isinstance(v, list):
        return "[" + ", ".join(map(toml_value, v)) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{toml_key(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def toml_key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def toml_doc(d: dict[str, Any]) -> str:
    """Top-level scalars, then one [table] per table (inline below that)."""
    lines = [f"{toml_key(k)} = {toml_value(v)}" for k, v in d.items() if not isinstance(v, dict)]
    for k, v in d.items():
        if isinstance(v, dict):
            lines.append(f"[{toml_key(k)}]")
            lines += [f"{toml_key(a)} = {toml_value(b)}" for a, b in v.items()]
    return "\n".join(lines) + "\n"


def check(cls: type, build: typing.Callable[[], Any]) -> None:
    """The property: an instance of ``cls`` or a one-line InputError."""
    try:
        cfg = build()
    except InputError as exc:
        assert "\n" not in str(exc), str(exc)
        event("InputError: " + re.sub(r"[\d.]+", "N", str(exc).split(": ", 1)[-1])[:20])
    else:
        assert isinstance(cfg, cls)
        event("valid")


@FUZZ
@given(st.data())
def test_random_toml_documents(data):
    cls = data.draw(st.sampled_from(SCHEMAS))
    doc = toml_doc(data.draw(tables(cls)))
    if data.draw(st.integers(0, 4)) == 0:  # now and then, break the syntax
        i = data.draw(st.integers(0, len(doc)))
        doc = doc[:i] + data.draw(st.sampled_from(["=", "[", "\"", "\n[x", "]", "{"])) + doc[i:]
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "c.toml"
        p.write_text(doc, encoding="utf-8", errors="surrogatepass")
        check(cls, lambda: load_config(cls, p))


@FUZZ
@given(st.data())
def test_random_dicts_through_from_dict(data):
    cls = data.draw(st.sampled_from(SCHEMAS))
    d = data.draw(tables(cls) | st.dictionaries(st.integers() | keys, toml_values, max_size=3))
    check(cls, lambda: from_dict(cls, d, where="fuzz"))


def schema_types(cls: type, prefix: str = "") -> dict[str, Any]:
    """Every dotted key of ``cls`` (tables included) with its type."""
    hints = typing.get_type_hints(cls)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        out[prefix + f.name] = hints[f.name]
        if dataclasses.is_dataclass(hints[f.name]):
            out.update(schema_types(hints[f.name], prefix + f.name + "."))
    return out


@st.composite
def overrides(draw: st.DrawFn, cls: type) -> str:
    """``key=value``: mostly a real key with a value of its type; else a mangled key, a
    value that is TOML, a bare word, malformed or any text; sometimes any text at all."""
    kinds = schema_types(cls)
    how = draw(st.integers(0, 9))
    if how == 0:
        return draw(st.text(max_size=30))
    if how <= 5:
        key = draw(st.sampled_from(sorted(kinds)))
        tp = kinds[key]
        if dataclasses.is_dataclass(tp):
            return f"{key}={toml_value({})}"
        return f"{key}={toml_value(draw(typed(tp)))}"
    key = draw(st.sampled_from(sorted(kinds)) | keys | st.text(max_size=8))
    value = draw(st.one_of(toml_values.map(toml_value), st.text(max_size=10),
                           st.sampled_from(["", "[1,", "{a=", "\"x", "1\nb = 2", "1.2.3", "[[[]]]"])))
    return f"{key}={value}"


@FUZZ
@given(st.data())
def test_random_set_overrides(data):
    cls = data.draw(st.sampled_from(SCHEMAS))
    sets = data.draw(st.lists(overrides(cls), min_size=1, max_size=3))
    if cls is ExperimentConfig:  # its required keys, so that the overrides get checked
        sets = ["name=x", "kind=convergence", *sets]
    check(cls, lambda: load_config(cls, None, sets))


@FUZZ
@given(st.text(max_size=40))
def test_parse_override_of_any_text(text):
    try:
        path, _ = parse_override(text)
    except InputError as exc:
        assert "\n" not in str(exc)
    else:
        assert path and all(re.fullmatch(r"[A-Za-z0-9_-]+", p) for p in path)
