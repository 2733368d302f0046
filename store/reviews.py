"""A store's human reviews: verdicts people gave on its annotations, kept next to them for SQL.

A reviewer judges, in ``realad report --review N``'s page, each of a frame's four commands and its
strategy (:data:`FIELDS`) as ``right``, ``wrong`` or ``unsure`` (:data:`VERDICTS`), optionally with
the option it should have been and a note; the page downloads one review file
(:mod:`annotate.review.fileformat` reads it, strictly). ``realad store add-reviews STORE FILE`` keeps
its verdicts in ``STORE/reviews/reviews.parquet`` (written atomically under the store lock; each
add merges into what is there: a reviewer's newer verdict on the same key, set and field replaces
the older one, so adding the same file twice changes nothing). SQL then sees them by key and set::

    annotations_reviewed   every column of ``annotations`` (and of ``annotations_ref`` when the store
                           keeps a reference), plus
                           review_<field>            'right' | 'wrong' | 'unsure', or 'mixed' when
                                                     reviewers differ; NULL where nobody judged it
                           review_<command>_corrected the option reviewers who judged it wrong gave
                                                     (NULL when none was given or they differ)
                           reviewed                  some field of the frame was judged
                           review_accepted           judged, and every verdict on it is 'right'

A verdict counts only while the store's current answer is the one the reviewer saw (each verdict
carries it, ``annotation``): re-annotating a frame leaves its old verdicts in the file but out of
these columns. ``where=`` predicates (dataloader, ``Store.lookup``, ``Store.search``) run over
``annotations_reviewed`` when the store keeps reviews, so ``where="review_accepted"`` trains only
on frames a reviewer accepted and ``where="review_direction IS DISTINCT FROM 'wrong'"`` leaves out
directions judged wrong. The tables are read into memory when a connection opens (registered Arrow
tables: no file access for the confined query connection).

The store's identity (:func:`store_identity`), which a review file names so that verdicts are never
applied to another store, is what its manifest fixes at creation: creation time, encoder and
embedding size (a copy of the store keeps it; ``realad embed`` writes a new store, a new identity).
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas import CATEGORIES, OPTIONS
from store.atomic import atomic_write_parquet
from store.errors import StoreError
from store.manifest import REVIEWS_FILE, locked, read_manifest

#: What a reviewer judges of a frame, in the order keys 1-5 pick them in the page.
FIELDS: tuple[str, ...] = (*CATEGORIES, "strategy")
#: What a reviewer can say of a field.
VERDICTS: tuple[str, ...] = ("right", "wrong", "unsure")
#: The view that joins the reviews to the annotations.
VIEW = "annotations_reviewed"
_TABLE = "_realad_reviews"

#: One row per verdict, as the store keeps them.
REVIEW_SCHEMA = pa.schema([
    ("reviewer", pa.string()), ("annotation_set", pa.string()), ("key", pa.string()), ("field", pa.string()),
    ("verdict", pa.string()), ("corrected", pa.string()), ("note", pa.string()),
    ("time", pa.timestamp("us", tz="UTC")),
    ("annotation", pa.string()),  # the answer the reviewer saw (option, or strategy text; null: invalid)
    ("source_file", pa.string()), ("source_sha256", pa.string()),  # the review file it came from
])
_IDENTITY = ("reviewer", "annotation_set", "key", "field")


def store_identity(root: str | os.PathLike) -> dict[str, Any]:
    """What identifies the store at ``root``: ``id`` (16 hex digits) and what it is made of."""
    manifest = read_manifest(root)
    if manifest is None:
        raise StoreError(f"{root}: no store here (no manifest.json): annotate into it first")
    made_of = {"created_at": manifest.created_at, "encoder_id": manifest.encoder_id,
               "embedding_dim": manifest.embedding_dim}
    digest = hashlib.sha256("|".join(str(made_of[k]) for k in sorted(made_of)).encode()).hexdigest()[:16]
    return {"id": digest, **made_of}


def reviews_path(root: str | os.PathLike) -> Path:
    return Path(root) / REVIEWS_FILE


def read_stored_reviews(root: str | os.PathLike) -> pa.Table | None:
    """Every verdict the store keeps (:data:`REVIEW_SCHEMA`), or None when it keeps none."""
    path = reviews_path(root)
    if not path.is_file():
        return None
    try:
        return pq.read_table(path).cast(REVIEW_SCHEMA)
    except (OSError, ValueError, pa.ArrowException) as exc:
        raise StoreError(f"{path}: unreadable reviews ({exc})") from exc


def _check(table: pa.Table) -> pa.Table:
    missing = [c for c in REVIEW_SCHEMA.names if c not in table.column_names]
    if missing:
        raise StoreError(f"the reviews have no column(s) {', '.join(missing)}; columns: {', '.join(table.column_names)}")
    table = table.select(REVIEW_SCHEMA.names).cast(REVIEW_SCHEMA)
    for col in ("reviewer", "annotation_set", "key", "field", "verdict", "time"):
        if table.column(col).null_count:
            raise StoreError(f"the reviews have rows without a {col}")
    for col, allowed in (("field", FIELDS), ("verdict", VERDICTS)):
        bad = pc.invert(pc.is_in(table.column(col), value_set=pa.array(allowed)))
        if pc.any(bad).as_py():
            value = table.column(col).filter(bad)[0].as_py()
            raise StoreError(f"the reviews hold {col} {value!r}, not one of {', '.join(allowed)}")
    for r in table.filter(pc.is_valid(table.column("corrected"))).select(["field", "corrected"]).to_pylist():
        if r["corrected"] not in OPTIONS.get(r["field"], ()):
            raise StoreError(f"the reviews correct {r['field']} to {r['corrected']!r}, not one of its options "
                             f"({', '.join(OPTIONS.get(r['field'], ())) or 'strategy has none: the note says it'})")
    return table


@dataclass
class AddedReviews:
    """What :func:`add_reviews` did."""

    path: Path
    added: int  # verdicts in the new table
    replaced: int  # stored verdicts that a newer one of the same reviewer, key, set and field replaced
    total: int  # verdicts the store keeps now
    reviewers: list[str]  # every reviewer the store keeps verdicts of


def _newest(table: pa.Table) -> pa.Table:
    """One row per (reviewer, set, key, field): the newest by ``time`` (the later added on a tie)."""
    order = pa.array(range(table.num_rows), pa.int64())
    con = duckdb.connect(":memory:")
    try:
        con.register("t", table.append_column("_order", order))
        by = ", ".join(_IDENTITY)
        return con.sql(f"SELECT * EXCLUDE (_order) FROM t QUALIFY row_number() OVER (PARTITION BY {by} "
                       f"ORDER BY time DESC, _order DESC) = 1 ORDER BY {by}").arrow().read_all().cast(REVIEW_SCHEMA)
    finally:
        con.close()


def add_reviews(store: str | os.PathLike, verdicts: pa.Table) -> AddedReviews:
    """Merge ``verdicts`` (:data:`REVIEW_SCHEMA`; :func:`annotate.review.fileformat.verdict_table` makes it
    from a checked review file) into the reviews the store keeps; returns what was done.

    Refused (:class:`StoreError`) when the folder is no store or the table is not one of verdicts
    (columns, field, verdict or corrected option out of their vocabulary). That the verdicts are of
    this store (identity, sets, keys) is the review file reader's check.
    """
    root = Path(store)
    if read_manifest(root) is None:
        raise StoreError(f"{root}: no store here (no manifest.json): annotate into it first")
    new = _check(verdicts)
    with locked(root):
        old = read_stored_reviews(root)
        both = new if old is None else pa.concat_tables([old, new])
        kept = _newest(both)
        path = atomic_write_parquet(kept, reviews_path(root), compression="zstd")
    before = 0 if old is None else old.num_rows
    reviewers = sorted(set(kept.column("reviewer").to_pylist()))
    return AddedReviews(path, new.num_rows, before + new.num_rows - kept.num_rows, kept.num_rows, reviewers)


def review_columns() -> list[str]:
    """The columns :data:`VIEW` adds to the annotations."""
    return ([f"review_{f}" for f in FIELDS] + [f"review_{c}_corrected" for c in CATEGORIES]
            + ["reviewed", "review_accepted"])


def _summary(table: pa.Table) -> pa.Table:
    """Per (set, key, field, answer seen): the verdict ('mixed' when reviewers differ) and the correction."""
    con = duckdb.connect(":memory:")
    try:
        con.register("r", table)
        return con.sql(
            "SELECT annotation_set, key, field, annotation, "
            "CASE WHEN count(DISTINCT verdict) = 1 THEN min(verdict) ELSE 'mixed' END AS verdict, "
            "CASE WHEN count(DISTINCT corrected) = 1 AND count(*) FILTER (WHERE verdict = 'wrong') = "
            "count(corrected) THEN min(corrected) END AS corrected "
            "FROM r GROUP BY ALL").arrow().read_all()
    finally:
        con.close()


def attach_reviews(con: duckdb.DuckDBPyConnection, root: str | os.PathLike, base: str) -> list[str] | None:
    """Create :data:`VIEW` over ``base`` (``annotations`` or ``annotations_ref``) on ``con`` when the store
    keeps reviews; the columns it adds, or None."""
    table = read_stored_reviews(root)
    if table is None:
        return None
    con.register(_TABLE, _summary(table))
    current = {**{c: f"b.{c}::VARCHAR" for c in CATEGORIES}, "strategy": "b.strategy_text"}
    joins, cols = [], []
    for i, f in enumerate(FIELDS):
        joins.append(f"LEFT JOIN {_TABLE} r{i} ON r{i}.annotation_set = b.annotation_set::VARCHAR AND r{i}.key = b.key "
                     f"AND r{i}.field = '{f}' AND r{i}.annotation IS NOT DISTINCT FROM {current[f]}")
        cols.append(f"r{i}.verdict AS review_{f}")
    cols += [f"r{i}.corrected AS review_{c}_corrected" for i, c in enumerate(CATEGORIES)]
    judged = " OR ".join(f"r{i}.verdict IS NOT NULL" for i in range(len(FIELDS)))
    cols.append(f"({judged}) AS reviewed")
    all_right = " AND ".join(f"coalesce(r{i}.verdict, 'right') = 'right'" for i in range(len(FIELDS)))
    cols.append(f"(({judged}) AND {all_right}) AS review_accepted")
    con.execute(f"CREATE OR REPLACE VIEW {VIEW} AS SELECT b.*, {', '.join(cols)} FROM {base} b {' '.join(joins)}")
    return review_columns()
