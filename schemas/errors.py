"""The one base class of the project's refusals.

Every error this project raises on purpose, to say that a run or a command cannot go ahead as
asked (a bad option, a missing model, a store of another encoder, a malformed manifest...),
derives from :class:`RealadError`, whatever else it derives from (``ValueError`` for bad values,
``KeyError`` for missing keys, so ``except ValueError`` in user code keeps working). The CLIs
report a ``RealadError`` as one line ``error: ...`` with exit code 2; anything else (a stray
``ValueError`` or ``OSError`` from a library) is a bug and shows its traceback.
"""
from __future__ import annotations


class RealadError(Exception):
    """A check of ours refused: the message says what and where, in one line."""


class SchemaError(RealadError, ValueError):
    """Rows, a one-hot vector or a schema that do not fit the data contract (the message names the
    column, row or slot)."""


__all__ = ["RealadError", "SchemaError"]
