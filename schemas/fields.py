"""The types of a dataclass's fields, checked against their annotations.

The configs (``AnnotateConfig``, ``BackendOptions``, ``ServedOptions``, ``RayOptions``) are built
from the JSON of a run record, which a user may have edited or someone else may have written
(``realad annotate --from-run``), not only from typed flags. :func:`check_types` refuses a
value whose type is not its field's, in one line naming the field (by its CLI flag where it has
one), before anything is loaded or started: ``"5"`` for an int, ``2.5`` or NaN for an int, ``"no"``
for a bool, a string where a list of strings is due (which would be read letter by letter).

The annotations it understands are the ones these classes use: ``int``, ``float``, ``bool``,
``str``, ``dict``, ``list``, ``X | None``, ``tuple[X, ...]``, ``tuple[X, Y]``, ``list[X]`` and
``Sequence[X]`` (a list or a tuple of X). Any other annotation is a programming error (TypeError).
An int is a float where a float is due; a bool is never an int; a float must be finite.
"""
from __future__ import annotations

import dataclasses
import math
import re
from collections.abc import Callable
from typing import Any

_WHAT = {"int": "an integer", "float": "a finite number", "bool": "true or false", "str": "a string",
         "dict": "an object ({...})", "list": "a list", "None": "null"}


def check_types(obj: Any, error: Callable[[str], Exception], flags: dict[str, str] | None = None) -> None:
    """Raise ``error(message)`` (an exception class, or a function making one) for the first field of dataclass ``obj`` whose value does not have its annotated
    type: ``"--max-attempts must be an integer, got '5'"``. ``flags`` maps a field to the name the
    message uses (default ``--field-name``)."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        annotation = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        if not conforms(value, annotation):
            name = (flags or {}).get(f.name, "--" + f.name.replace("_", "-"))
            shown = repr(value)
            shown = shown if len(shown) <= 80 else shown[:80] + "..."
            raise error(f"{name} must be {describe(annotation)}, got {shown}")


def _split(annotation: str, sep: str) -> list[str]:
    """``annotation`` split at the top-level ``sep`` (not inside brackets)."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(annotation):
        depth += ch == "["
        depth -= ch == "]"
        if depth == 0 and annotation.startswith(sep, i):
            parts.append(annotation[start:i].strip())
            start = i + len(sep)
    return parts + [annotation[start:].strip()]


_GENERIC = re.compile(r"^(tuple|list|Sequence)\[(.*)\]$")


def conforms(value: Any, annotation: str) -> bool:
    """Whether ``value`` (as JSON gives it: lists for tuples) has the type ``annotation`` names."""
    options = _split(annotation, "|")
    if len(options) > 1:
        return any(conforms(value, a) for a in options)
    a = options[0]
    if a == "None":
        return value is None
    if a == "bool":
        return isinstance(value, bool)
    if a == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if a == "float":
        return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if a == "str":
        return isinstance(value, str)
    if a == "dict" or a.startswith("dict["):
        return isinstance(value, dict)
    if a == "list":
        return isinstance(value, list)
    m = _GENERIC.match(a)
    if m is None:
        raise TypeError(f"check_types cannot check the annotation {annotation!r}")
    if not isinstance(value, (list, tuple)):
        return False
    items = _split(m.group(2), ",")
    if m.group(1) != "tuple" or (len(items) == 2 and items[1] == "..."):
        return all(conforms(v, items[0]) for v in value)
    return len(value) == len(items) and all(conforms(v, t) for v, t in zip(value, items))


def describe(annotation: str) -> str:
    """``annotation`` in words: ``"an integer or null"``, ``"a list of strings"``."""
    options = _split(annotation, "|")
    if len(options) > 1:
        return " or ".join(describe(a) for a in options)
    a = options[0]
    if a in _WHAT:
        return _WHAT[a]
    if a.startswith("dict["):
        return _WHAT["dict"]
    m = _GENERIC.match(a)
    if m is None:
        return a
    items = _split(m.group(2), ",")
    if m.group(1) == "tuple" and not (len(items) == 2 and items[1] == "..."):
        if len(set(items)) == 1:
            return f"a list of {len(items)} {_plural(describe(items[0]))}"
        return f"a list of {len(items)} ({', '.join(describe(t) for t in items)})"
    return "a list of " + _plural(describe(items[0]))


def _plural(what: str) -> str:
    """``"an integer"`` -> ``"integers"``."""
    return re.sub(r"^(a|an) (\w+)", r"\2s", what)


__all__ = ["check_types", "conforms", "describe"]
