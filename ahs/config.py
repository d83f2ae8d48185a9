"""Typed configuration: TOML files and ``--set key=value`` overrides into frozen dataclasses.

A configuration schema is a (nested) frozen dataclass with defaults.  Files are data
(TOML, read with :mod:`tomllib`), never executed.  Loading checks every key and type
against the schema and fails with one line naming the file (or ``--set``) and the
dotted key::

    cfg = load_config(FitConfig, "my.toml", ["energy.sigma_x=0.25", "solver.max_iterations=40"])

Override values are TOML literals (``0.25``, ``true``, ``"text"``, ``[1, 2]``); a bare
word that is not valid TOML is taken as a string (``kind=render``), but a value that
starts like a TOML list, table or string and does not parse is an error.
``to_dict(cfg)`` gives the resolved configuration for result files.

What is checked, each an :class:`~ahs.errors.InputError`:

* the file: missing, not a file, not UTF-8, not TOML (with the line and column);
* keys: unknown ones (with the nearest valid key, :mod:`difflib`, or where a key of
  that name lives in the schema), missing required ones;
* types: ``bool`` is never a number (it is an ``int`` in Python), a float is never an
  ``int``, a table is never a scalar, NaN is never a number;
* values: a ``ValueError`` (or other error) of the dataclass's ``__post_init__``
  becomes an ``InputError`` naming the key it is about.
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import functools
import math
import re
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar

from ahs.errors import InputError

T = TypeVar("T")

__all__ = ["from_dict", "to_dict", "load_config", "parse_override", "apply_overrides", "read_toml"]

#: One part of a dotted key in ``--set``: TOML's bare keys.
_KEY_PART = re.compile(r"[A-Za-z0-9_-]+")
#: Override values that must parse as TOML: they start like a list, table or string.
_TOML_STARTS = tuple("[{\"'")


# -- what an error message needs to know -----------------------------------------------
@dataclasses.dataclass(frozen=True)
class _Context:
    """Who to blame for a key (the file, or ``--set`` for overridden keys) and the
    whole schema (to say where a key put in the wrong table belongs).

    Attributes:
        where: the file (or a label such as ``experiment fit``); "" for none.
        set_keys: dotted keys given by ``--set`` overrides.
        schema: the top-level dataclass; prefix: the dotted prefix of its keys.
    """

    where: str
    set_keys: frozenset[str]
    schema: type
    prefix: str

    def of(self, key: str) -> str | None:
        """The file or ``--set`` to name for ``key`` (a dotted key, maybe with ``[i]``)."""
        key = key.split("[", 1)[0]
        for k in self.set_keys:
            # The key itself, a table above it or a key inside it was overridden.
            if k == key or key.startswith(k + ".") or k.startswith(key + "."):
                return "--set"
        return self.where or ("--set" if self.set_keys else None)


def _describe(value: Any) -> str:
    """A value as the user wrote it, in TOML terms, short enough for one line."""
    if isinstance(value, bool):
        return f"{str(value).lower()} (a boolean)"
    if isinstance(value, Mapping):
        return "a table"
    try:
        text = repr(value)
    except ValueError:  # an int beyond Python's digit limit
        text = "a huge integer"
    text = text if len(text) <= 50 else text[:47] + "..."
    kind = {str: " (a string)", int: " (an integer)", float: " (a float)", list: " (a list)",
            tuple: " (a list)"}
    return text + kind.get(type(value), "")


def _type_name(tp: Any) -> str:
    """What a field expects, in words."""
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if dataclasses.is_dataclass(tp) or typing.get_origin(tp) in (dict, Mapping) or tp is dict:
        return "a table"
    origin = typing.get_origin(tp)
    if origin in (tuple, list, Sequence) or tp in (tuple, list):
        return "a list"
    if origin is typing.Literal:
        return "one of " + ", ".join(map(repr, typing.get_args(tp)))
    return getattr(tp, "__name__", str(tp))


# -- conversion -------------------------------------------------------------------------
def _convert(value: Any, tp: Any, key: str, ctx: _Context) -> Any:
    """``value`` checked against (and converted to) the type ``tp`` of ``key``."""
    def bad(expected: str | None = None) -> InputError:
        return InputError(f"{key}: expected {expected or _type_name(tp)}, got "
                          f"{_describe(value)}", ctx.of(key))

    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:  # X | None: X's own message
            return _convert(value, options[0], key, ctx)
        for a in options:
            try:
                return _convert(value, a, key, ctx)
            except InputError:
                continue
        raise bad(" or ".join(_type_name(a) for a in options))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, Mapping):
            raise bad()
        return _from_dict(tp, value, ctx, key + ".")
    if origin in (tuple, list, Sequence) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise bad()
        if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{key}[{i}]", ctx) for i, v in enumerate(value))
        if origin is tuple and args:
            if len(args) != len(value):
                raise bad(f"a list of {len(args)} values")
            return tuple(_convert(v, a, f"{key}[{i}]", ctx)
                         for i, (v, a) in enumerate(zip(value, args)))
        inner = args[0] if args else Any
        return tuple(_convert(v, inner, f"{key}[{i}]", ctx) for i, v in enumerate(value))
    if origin in (dict, Mapping) or tp is dict:
        if not isinstance(value, Mapping):
            raise bad()
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    # bool is a subclass of int in Python: ``true`` is never a number here.
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad()
        try:
            f = float(value)
        except OverflowError:
            raise bad("a number within the float range") from None
        if math.isnan(f):
            raise bad("a number (not nan)")
        return f
    if tp is str:
        if not isinstance(value, str):
            raise bad()
        return value
    if origin is typing.Literal:
        # Same type as well as equal: true == 1 and 1.0 == 1 in Python.
        if not any(type(value) is type(a) and value == a for a in args):
            raise bad()
        return value
    raise TypeError(f"unsupported config type {tp!r} for {key}")  # a bug in the schema


@functools.cache
def _schema_keys(cls: type) -> tuple[str, ...]:
    """Every dotted key of the dataclass ``cls`` (tables included), for suggestions."""
    hints = typing.get_type_hints(cls)
    out: list[str] = []
    for f in dataclasses.fields(cls):
        if not f.init:
            continue
        out.append(f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp):
            out.extend(f"{f.name}.{k}" for k in _schema_keys(tp))
    return tuple(out)


def _unknown_key_message(key: Any, fields: Sequence[str], prefix: str, ctx: _Context) -> str:
    """``unknown key a.b`` with the nearest valid key of that table, or where in the
    schema a key of that name lives (a key put in the wrong table)."""
    name = str(key)
    # A key of that very name elsewhere (put in the wrong table) beats a near miss here.
    tables = [ctx.prefix + k.rsplit(".", 1)[0] for k in _schema_keys(ctx.schema)
              if "." in k and k.rsplit(".", 1)[-1] == name]
    close = difflib.get_close_matches(name, list(fields), n=1, cutoff=0.6)
    if tables:
        more = f" (and {len(tables) - 1} more)" if len(tables) > 1 else ""
        hint = f"; {name} is a key of {tables[0]}{more}"
    elif close:
        hint = f"; did you mean {prefix}{close[0]}?"
    else:
        hint = f"; known: {', '.join(sorted(fields))}"
    return f"unknown key {prefix}{name}{hint}"


def _post_init_message(exc: Exception, fields: Sequence[str], prefix: str, cls: type
                       ) -> tuple[str, str]:
    """(message, dotted key) for an error raised while building ``cls``: messages
    usually start with the field they are about ("n_points must be ..."), which then
    gets its full dotted name."""
    msg = " ".join(str(exc).split()) or type(exc).__name__
    m = re.match(r"\s*([A-Za-z_]\w*)", msg)
    if m and m.group(1) in fields:
        return f"{prefix}{msg}", prefix + m.group(1)
    table = prefix.rstrip(".")
    return f"{table or cls.__name__}: {msg}", table


def _from_dict(cls: type[T], data: Any, ctx: _Context, prefix: str) -> T:
    if not isinstance(data, Mapping):
        key = prefix.rstrip(".")
        raise InputError(f"{key or 'the configuration'}: expected a table, got "
                         f"{_describe(data)}", ctx.of(key))
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for k in data:
        if k not in fields:
            raise InputError(_unknown_key_message(k, list(fields), prefix, ctx),
                             ctx.of(f"{prefix}{k}"))
    missing = [n for n, f in fields.items() if n not in data and f.default is dataclasses.MISSING
               and f.default_factory is dataclasses.MISSING]
    if missing:
        raise InputError(f"missing key {prefix}{missing[0]}", ctx.of(prefix + missing[0]))
    kwargs = {k: _convert(v, hints[k], prefix + k, ctx) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError, ArithmeticError, LookupError) as exc:
        # __post_init__ range checks (ValueError), and what a check of a well-typed but
        # absurd value may raise: the value is the user's to fix.
        msg, key = _post_init_message(exc, list(fields), prefix, cls)
        raise InputError(msg, ctx.of(key)) from None


def from_dict(cls: type[T], data: Mapping[str, Any], where: str = "", prefix: str = "",
              overrides: Sequence[str] = ()) -> T:
    """Build the dataclass ``cls`` from ``data``, checking keys and types.

    Args:
        cls: the schema (a dataclass; nested dataclass fields are tables).
        data: the tables (from TOML, JSON or :func:`to_dict`).
        where: the file (or label) named in errors.
        prefix: dotted prefix of every key (``"fit."`` for a table of a larger file).
        overrides: the ``--set`` texts already applied to ``data``: errors about the keys
            they set name ``--set`` instead of ``where``.
    Raises:
        InputError: an unknown or missing key, a value of the wrong type, or a value the
            dataclass rejects (the message names ``where`` and the dotted key).
    """
    keys = frozenset(".".join(parse_override(t)[0]) for t in overrides)
    return _from_dict(cls, data, _Context(where, keys, cls, prefix), prefix)


def to_dict(obj: Any) -> Any:
    """The resolved configuration as plain data (tables, lists, numbers, strings)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Mapping):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


# -- overrides --------------------------------------------------------------------------
def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=0.3"`` -> (["a", "b"], 0.3); the value is a TOML literal or a bare string.

    Raises:
        InputError: no ``=``, an empty or malformed key, no value, a value over several
            lines, or a value that starts like a TOML list/table/string and is not one.
    """
    if "=" not in text:
        raise InputError(f"--set expects key=value, got {text!r}")
    key, raw = text.split("=", 1)
    key, raw = key.strip(), raw.strip()
    parts = key.split(".")
    if not key or any(not p for p in parts):
        raise InputError(f"--set has an empty key in {text!r}")
    if not all(_KEY_PART.fullmatch(p) for p in parts):
        raise InputError(f"--set {text!r}: {key!r} is not a dotted key (letters, digits, _ -)")
    if not raw:
        raise InputError(f"--set {text!r}: no value after '='")
    if not raw.isprintable():
        # A newline would let the value smuggle in more TOML keys ("1\nother = 2").
        raise InputError(f"--set {text!r}: the value must be one line of printable text")
    try:
        doc = tomllib.loads(f"v = {raw}")
    except (tomllib.TOMLDecodeError, ValueError, RecursionError) as exc:
        if raw.startswith(_TOML_STARTS):
            reason = str(exc).split(" (at ", 1)[0] if str(exc) else "nested too deeply"
            raise InputError(f"--set {text!r}: {raw!r} is not a valid TOML value "
                             f"({reason})") from None
        return parts, raw
    return parts, doc["v"]


def apply_overrides(data: dict[str, Any], overrides: Sequence[str]) -> dict[str, Any]:
    """Apply ``--set`` overrides to nested tables (a new dict; ``data`` is untouched).

    Raises:
        InputError: a malformed override, or one that goes through a value that is not
            a table (``--set a.b=1`` where ``a`` is a number).
    """
    out = copy.deepcopy(data)
    for text in overrides:
        path, value = parse_override(text)
        node = out
        for i, part in enumerate(path[:-1]):
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise InputError(f"--set {text}: {'.'.join(path[:i + 1])} is not a table")
            node = nxt
        node[path[-1]] = value
    return out


# -- files ------------------------------------------------------------------------------
def read_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a missing, non-file, unreadable or malformed file is an
    InputError (with the line and column of a syntax error)."""
    p = Path(path)
    if not p.exists():
        raise InputError("no such config file", p)
    if not p.is_file():
        raise InputError("config path is not a file", p)
    try:
        text = p.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise InputError("config file is not UTF-8 text", p) from None
    except OSError as exc:
        raise InputError(f"cannot read the config file ({exc.strerror or exc})", p) from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = str(exc)
        m = re.search(r"\s*\(at line (\d+), column (\d+)\)$", msg)
        if m:
            raise InputError(f"not valid TOML at line {m[1]}, column {m[2]}: "
                             f"{msg[:m.start()]}", p) from None
        raise InputError(f"not valid TOML ({msg})", p) from None
    except RecursionError:
        raise InputError("not valid TOML (nested too deeply)", p) from None
    except ValueError as exc:  # e.g. an integer beyond Python's digit limit
        raise InputError(f"not valid TOML ({' '.join(str(exc).split())})", p) from None


def load_config(cls: type[T], path: str | Path | None = None, overrides: Sequence[str] = ()) -> T:
    """Defaults of ``cls``, then the TOML file ``path`` (if any), then ``overrides``.

    Errors name the file, or ``--set`` for a key an override set.
    """
    data = read_toml(path) if path is not None else {}
    where = str(path) if path is not None else "--set"
    return from_dict(cls, apply_overrides(data, overrides), where=where, overrides=overrides)
