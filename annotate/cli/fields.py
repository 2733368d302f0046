"""CLI options built from the config dataclasses, so each default and help text is written once.

A config dataclass (:class:`annotate.config.AnnotateConfig`, :class:`annotate.backends.BackendOptions`,
:class:`annotate.backends.openai.ServedOptions`, :class:`annotate.config.RayOptions`) documents
every field in the Google-style ``Attributes:`` block of its docstring. :func:`option` makes the
typer option of a field from it: the field's default is the option's default and the field's
entry is its help text. The checks live in the dataclass's ``__post_init__``, so the Python API,
the CLI and a replayed run (``realad annotate --from-run``) refuse the same values with the same
line.
"""
from __future__ import annotations

import dataclasses
import inspect
import re
from typing import Any

import typer

_ENTRY = re.compile(r"^(\w+)(?: \([^)]*\))?: ?(.*)$")


def field_docs(cls: type) -> dict[str, str]:
    """Field name -> its text in the ``Attributes:`` block of ``cls``'s docstring (and its bases')."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        docs.update(_attributes(inspect.cleandoc(klass.__dict__.get("__doc__") or "")))
    return docs


def _attributes(doc: str) -> dict[str, str]:
    out: dict[str, str] = {}
    lines = doc.splitlines()
    try:
        start = lines.index("Attributes:")
    except ValueError:
        return out
    name = None
    for line in lines[start + 1:]:
        if line and not line.startswith(" "):
            break  # the block ends at the next unindented line
        stripped = line.strip()
        if not stripped:
            continue
        m = _ENTRY.match(stripped) if line.startswith("    ") and not line.startswith("     ") else None
        if m:
            name = m.group(1)
            out[name] = m.group(2)
        elif name is not None:
            out[name] += " " + stripped
    return out


def field_default(cls: type, name: str) -> Any:
    """The default of field ``name`` of dataclass ``cls`` (its factory called, for mutable ones)."""
    f = cls.__dataclass_fields__[name]
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise KeyError(f"{cls.__name__}.{name} has no default")


def field_help(cls: type, name: str) -> str:
    """The help text of field ``name``: its entry in ``cls``'s Attributes block (KeyError if missing)."""
    docs = field_docs(cls)
    if name not in docs:
        raise KeyError(f"{cls.__name__}.{name} is not documented in its Attributes block")
    return docs[name]


def option(cls: type, name: str, *flags: str, default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """``typer.Option`` for field ``name`` of ``cls``: the field's default (``default`` replaces it
    where the CLI must tell "not given" from the default, e.g. a field filled from another), the
    field's documentation as help."""
    value = field_default(cls, name) if default is dataclasses.MISSING else default
    if isinstance(value, tuple):
        value = list(value) or None
    return typer.Option(value, *flags, help=field_help(cls, name), **kwargs)


def undocumented(cls: type) -> list[str]:
    """Fields of ``cls`` that its Attributes block does not document (a test keeps this empty)."""
    docs = field_docs(cls)
    return [f.name for f in dataclasses.fields(cls) if f.name not in docs]
