"""SQL predicates that choose annotations: ``where=`` over rows, ``annotation_set=`` over sets.

A predicate is a DuckDB boolean expression, as after ``WHERE``. It runs once, in the process that
asks (a dataloader's constructor, before any worker exists), never per item: the answer is a set of
keys, which the reader turns into a mask over the set's rows in memory. A predicate DuckDB cannot
run (a wrong column, a type error, a syntax error, more than one statement) raises one
:class:`store.errors.PredicateError` carrying DuckDB's own message and the columns it may use.
"""
from __future__ import annotations

import re
from collections.abc import Sequence
from typing import Any

import duckdb
import pyarrow as pa

from store.errors import PredicateError, require_utf8

#: A string that names an annotation set by id or id prefix (ids are 16 hex digits).
SET_ID_RE = re.compile(r"^[0-9a-f]{1,16}$")
#: The in-memory table of annotation sets that ``annotation_set=`` predicates run over.
SETS_TABLE = "annotation_sets"


def _columns(con: duckdb.DuckDBPyConnection, relation: str) -> list[str]:
    return [d[0] for d in con.execute(f"SELECT * FROM {relation} LIMIT 0").description]


def enclosed(predicate: str, what: str) -> str:
    """``predicate`` in parentheses it cannot leave, ready to follow ``WHERE``; or one
    :class:`PredicateError` when it is not one expression.

    DuckDB's own tokenizer checks that its parentheses balance (strings, quoted names and comments
    aside), so ``true) OR (true`` cannot close ours and reach the rest of the query; the newlines
    keep a trailing ``--`` comment from hiding our ``)``; and the whole must parse as one statement.
    """
    if not isinstance(predicate, str) or not predicate.strip():
        raise PredicateError(f"{what} must be a non-empty SQL predicate string, got {predicate!r}")
    require_utf8(predicate, f"{what}={predicate!r}", PredicateError)
    try:
        tokens = duckdb.tokenize(predicate)
    except duckdb.Error as exc:
        raise PredicateError(f"{what}={predicate!r} is not SQL DuckDB can read: {exc}") from None
    ends = [o for o, _ in tokens[1:]] + [len(predicate)]
    depth = 0
    for (start, kind), end in zip(tokens, ends):
        if kind.name == "operator":
            for ch in predicate[start:end]:
                depth += {"(": 1, ")": -1}.get(ch, 0)
                if depth < 0:
                    raise PredicateError(f"{what}={predicate!r} must be one boolean expression: a ')' at "
                                         f"character {start + 1} closes a parenthesis it did not open")
    if depth:
        raise PredicateError(f"{what}={predicate!r} must be one boolean expression: {depth} parenthesis(es) left open")
    clause = f"(\n{predicate}\n)"
    try:
        n = len(duckdb.extract_statements(f"SELECT 1 WHERE {clause}"))
    except duckdb.Error:
        n = 1  # a syntax error: running it says so, with the columns it may use
    if n != 1:
        raise PredicateError(f"{what}={predicate!r} must be one boolean expression, not several statements")
    return clause


def _fail(exc: Exception, predicate: str, what: str, columns: Sequence[str]) -> PredicateError:
    msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return PredicateError(f"{what}={predicate!r} cannot be run by DuckDB: {msg}. "
                          f"Columns it may use: {', '.join(columns)}")


def selected_keys(con: duckdb.DuckDBPyConnection, where: str, annotation_set: str, *,
                  relation: str = "annotations") -> pa.Array:
    """Keys of ``annotation_set`` whose current row in ``relation`` satisfies ``where`` (one query)."""
    clause = enclosed(where, "where")
    # the predicate filters a subquery of the one set: whatever it says, no other set's row can come back
    query = f"SELECT key FROM (SELECT * FROM {relation} WHERE annotation_set = $set) AS one_set WHERE {clause}"
    try:
        table = con.sql(query, params={"set": annotation_set}).to_arrow_table()
    except duckdb.Error as exc:
        raise _fail(exc, where, "where", _columns(con, relation)) from exc
    return table.column("key").combine_chunks().cast(pa.string())


def matching_sets(con: duckdb.DuckDBPyConnection, predicate: str, sets: list[dict[str, Any]],
                  columns: Sequence[str]) -> list[str]:
    """Ids of the ``sets`` (dicts with ``id`` and the identity ``columns``) satisfying ``predicate``."""
    clause = enclosed(predicate, "annotation_set")
    table = pa.table({"annotation_set": [s["id"] for s in sets],
                      **{c: pa.array([None if s.get(c) is None else str(s.get(c)) for s in sets], pa.string())
                         for c in columns},
                      "rows": pa.array([int(s.get("rows", 0)) for s in sets], pa.int64())})
    con.register(SETS_TABLE, table)
    try:
        got = con.sql(f"SELECT annotation_set FROM {SETS_TABLE} WHERE {clause}").to_arrow_table()
    except duckdb.Error as exc:
        raise _fail(exc, predicate, "annotation_set", table.column_names) from exc
    finally:
        con.unregister(SETS_TABLE)
    return got.column("annotation_set").to_pylist()
