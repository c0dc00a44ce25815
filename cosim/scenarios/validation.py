"""Typed reading of parsed TOML tables with msgspec, its errors said in one line that names the
file, the key path, the value and the rule.

The scenario and study schemas declare their tables as ``msgspec.Struct`` types (unknown keys
forbidden, constraints as ``msgspec.Meta``); :func:`convert` turns a table into its type and
rewrites msgspec's ``ValidationError`` (``Expected `float`, got `str` - at `$.stop_time```) into
the project's one-line form (``paper.toml: 'stop_time' must be a number, got string '10'``). A
Struct may set a class variable ``needs`` (``"needs both 'from' and 'to'"``), said when one of its
required keys is missing, and ``hints`` (key -> what it is), added to a message about that key.
Non-finite floats are refused by :func:`check_finite`; what a type cannot say (a name of the form
``instance.variable``, rules between keys) the schemas check after the conversion.
"""
from __future__ import annotations

import math
import re
import types
import typing
from typing import Any, Union

import msgspec

__all__ = ["convert", "check_finite", "type_name"]

_TOKEN = re.compile(r"\.([^.\[]+)|\[(\d+)\]|\[\.\.\.\]")
_MSG = re.compile(r"^(?P<what>.*?)(?: - at `\$(?P<path>[^`]*)`)?$")
_MSGSPEC_NAMES = {"str": "string", "int": "integer", "float": "float", "bool": "boolean",
                  "array": "array", "object": "table", "null": "nothing"}


def type_name(v: Any) -> str:
    """The TOML name of a parsed value's type (``string``, ``table``...)."""
    return {bool: "boolean", int: "integer", float: "float", str: "string", list: "array",
            dict: "table"}.get(type(v), type(v).__name__)


def convert(data: Any, type_: Any, ctx: str, error: type[Exception], *, key: str = "",
            where: str | None = None) -> Any:
    """``data`` as ``type_`` (a msgspec Struct or any type msgspec converts to).

    Parameters
    ----------
    ctx : str
        What the messages start with (the file name).
    error : type
        The exception raised, with a one-line message.
    key : str
        The dotted key path of ``data`` in the file (``""``: the top level).
    where : str, optional
        How the messages name the table ``data`` itself (default: ``[key]``, or ``the top level``).
    """
    try:
        return msgspec.convert(data, type_)
    except msgspec.ValidationError as exc:
        raise error(_message(str(exc), data, type_, ctx, key, where)) from None


def check_finite(obj: Any, ctx: str, error: type[Exception], key: str = "") -> None:
    """Refuse a non-finite float anywhere in a converted Struct (fields, lists, tuples)."""
    def walk(x: Any, k: str) -> None:
        if isinstance(x, float) and not math.isfinite(x):
            raise error(f"{ctx}: '{k}' must be finite, got {x!r}")
        if isinstance(x, msgspec.Struct):
            for f in msgspec.structs.fields(x):
                walk(getattr(x, f.name), _join(k, f.encode_name))
        elif isinstance(x, (list, tuple)):
            for i, v in enumerate(x):
                walk(v, f"{k}[{i}]")

    walk(obj, key)


# ---------------------------------------------------------------------------------------------


def _join(key: str, name: str) -> str:
    return f"{key}.{name}" if key else name


def _strip(t: Any) -> Any:
    """``t`` without Annotated metadata and without ``None`` in an optional."""
    while True:
        origin = typing.get_origin(t)
        if origin is typing.Annotated:
            t = typing.get_args(t)[0]
        elif origin in (Union, types.UnionType):
            args = [a for a in typing.get_args(t) if a is not type(None)]
            if len(args) != 1:
                return t
            t = args[0]
        else:
            return t


def _is_struct(t: Any) -> bool:
    return isinstance(t, type) and issubclass(t, msgspec.Struct)


def _step(t: Any, data: Any, token: tuple[str, str]) -> tuple[Any, Any]:
    """The type and the value one key or index further down."""
    name, index = token
    t = _strip(t)
    if name:
        if _is_struct(t):
            f = next((f for f in msgspec.structs.fields(t) if f.encode_name == name), None)
            t = f.type if f is not None else Any
        else:
            args = typing.get_args(t)
            t = args[1] if typing.get_origin(t) is dict and len(args) == 2 else Any
        return t, (data.get(name) if isinstance(data, dict) else None)
    i = int(index) if index else None
    args = typing.get_args(t)
    if typing.get_origin(t) is tuple and i is not None and i < len(args):
        t = args[i]
    elif typing.get_origin(t) in (list, tuple) and args:
        t = args[0]
    else:
        t = Any
    ok = isinstance(data, list) and i is not None and i < len(data)
    return t, (data[i] if ok else None)


def _expected(t: Any) -> str:
    """What a value of type ``t`` is in a message's words (``a number``, ``an array of tables``)."""
    t = _strip(t)
    origin = typing.get_origin(t)
    if origin is typing.Literal:
        return "one of " + ", ".join(str(a) for a in typing.get_args(t))
    if origin in (Union, types.UnionType):
        return " or ".join(_expected(a) for a in typing.get_args(t) if a is not type(None))
    if t is float:
        return "a number"
    if t is int:
        return "an integer"
    if t is str:
        return "a string"
    if t is bool:
        return "true or false"
    if origin in (list, tuple) or t in (list, tuple):
        args = typing.get_args(t)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"an array of {len(args)} values"
        item = _strip(args[0]) if args else None
        if _is_struct(item) or item is dict or typing.get_origin(item) is dict:
            return "an array of tables"
        plural = {str: "strings", float: "numbers", int: "integers"}.get(item)
        return f"an array of {plural}" if plural else "an array"
    if origin is dict or t is dict or _is_struct(t):
        return "a table"
    return getattr(t, "__name__", str(t))


def _rule(text: str) -> str:
    """msgspec's constraint text in the messages' words (``> 0.0`` -> ``> 0``)."""
    text = re.sub(r"(?<![\w.])(-?\d+)\.0\b", r"\1", text.strip())
    m = re.fullmatch(r"of length >= 1", text)
    if m:
        return "non-empty"
    return text


def _message(msg: str, data: Any, type_: Any, ctx: str, key: str, where: str | None) -> str:
    m = _MSG.match(" ".join(msg.split()))
    what, path = m["what"], m["path"] or ""
    tokens = [(a or "", b or "") for a, b in _TOKEN.findall(path)]
    t, value = type_, data
    k = key
    hint = None          # what the innermost named key is, from its Struct's ``hints``
    for tok in tokens:
        if tok[0] and _is_struct(_strip(t)):
            hint = getattr(_strip(t), "hints", {}).get(tok[0])
        t, value = _step(t, value, tok)
        k = _join(k, tok[0]) if tok[0] else f"{k}[{tok[1] or '...'}]"
    about = f" ({hint})" if hint else ""
    if not tokens and where is not None:
        here = where
    elif not k:
        here = "the top level"
    elif tokens and tokens[-1][1]:
        here = k
    else:
        here = f"[{k}]"
    shown = f" {value!r}" if isinstance(value, (bool, int, float, str)) else ""

    if (u := re.fullmatch(r"Object contains unknown field `(.+)`", what)):
        st = _strip(t)
        allowed = sorted(f.encode_name for f in msgspec.structs.fields(st)) if _is_struct(st) \
            else []
        tail = f" (allowed: {', '.join(allowed)})" if allowed else ""
        return f"{ctx}: unknown key '{u[1]}' in {here}{tail}"
    if (u := re.fullmatch(r"Object missing required field `(.+)`", what)):
        needs = getattr(_strip(t), "needs", None)
        if needs:
            return f"{ctx}: {here} {needs}"
        hint = getattr(_strip(t), "hints", {}).get(u[1])
        tail = f" ({hint})" if hint else ""
        if here == "the top level":
            return f"{ctx}: missing required key '{u[1]}'{tail}"
        return f"{ctx}: {here} needs '{u[1]}'{tail}"
    if (u := re.fullmatch(r"Invalid enum value (.+)", what)):
        return f"{ctx}: '{k}' must be {_expected(t)}, got {u[1]}"
    if (u := re.fullmatch(r"Expected `([^`]+)`, got `([^`]+)`", what)):
        got = _MSGSPEC_NAMES.get(u[2], u[2])
        return f"{ctx}: '{k}' must be {_expected(t)}{about}, got {got}{shown}"
    if (u := re.fullmatch(r"Expected `([^`]+)` (.+?)(?:, got (\d+))?", what)):
        rule = _rule(u[2])
        if rule == "non-empty":
            return f"{ctx}: '{k}' must be a non-empty {_MSGSPEC_NAMES.get(u[1], u[1])}{about}"
        if rule.startswith("of length"):
            n = f" of {len(value)}" if isinstance(value, (list, dict)) else ""
            return f"{ctx}: '{k}' must be {_expected(t)}{about}, got {type_name(value)}{n}"
        return f"{ctx}: '{k}' must be {rule}{about}, got{shown or ' ' + type_name(value)}"
    return f"{ctx}: '{k}': {what}" if k else f"{ctx}: {what}"
