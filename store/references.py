"""A store's reference commands: what the recorded ego motion says the ego did, next to the VLM's answers.

``realad reference`` computes, per frame key, the four commands the
dataset's own record implies (nuScenes direction = VAD's navigation command). A store can hold one
such table, ``STORE/reference/reference.parquet`` (written atomically under the store lock, replaced
by the next :func:`add_reference`), so that SQL can compare the two by key::

    annotations_ref   every column of ``annotations``, plus each reference column as ``ref_<name>``
                      (``ref_direction``, ``ref_lane``, ``ref_speed``, ``ref_emergency``, ``ref_dataset``
                      and the measured floats, e.g. ``ref_lateral_offset_3s_m``), NULL for a key the
                      reference lacks

``where=`` predicates (dataloader, ``Store.lookup``, ``Store.search``) run over ``annotations_ref``
when the store holds a reference, so ``where="direction = ref_direction"`` trains only on frames
whose VLM direction agrees with VAD's command. The table is read into memory when a connection
opens (a registered Arrow table: no file access for the confined query connection).
"""
from __future__ import annotations

import os
from pathlib import Path

import duckdb
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas import CATEGORIES
from store.atomic import atomic_write_parquet
from store.errors import StoreError
from store.manifest import REFERENCE_FILE, locked, read_manifest

#: The view that joins the reference to the annotations.
VIEW = "annotations_ref"
PREFIX = "ref_"
_TABLE = "_realad_reference"


def reference_path(root: str | os.PathLike) -> Path:
    return Path(root) / REFERENCE_FILE


def add_reference(store: str | os.PathLike, reference: pa.Table) -> Path:
    """Store the table ``reference`` in the store; returns the file written. The table is what
    ``realad reference`` computes (``annotate.reference``, which also reads its files; the CLI's
    ``realad store add-reference FILE`` reads the file there and hands the table here).

    Refused (:class:`StoreError`) when the folder is no store, the table lacks ``key`` or a command
    column, or a key occurs twice. Keys the store does not hold are kept (they join nothing).
    """
    root = Path(store)
    if read_manifest(root) is None:
        raise StoreError(f"{root}: no store here (no manifest.json): annotate into it first")
    missing = [c for c in ("key", *CATEGORIES) if c not in reference.column_names]
    if missing:
        raise StoreError(f"the reference has no column(s) {', '.join(missing)}; columns: {', '.join(reference.column_names)}")
    keys = reference.column("key")
    if keys.null_count:
        raise StoreError("the reference has rows without a key")
    if pc.count_distinct(keys).as_py() != len(keys):
        dup = pc.value_counts(keys).filter(pc.greater(pc.struct_field(pc.value_counts(keys), "counts"), 1))
        raise StoreError(f"the reference holds key {dup[0]['values'].as_py()!r} more than once")
    with locked(root):
        return atomic_write_parquet(reference, reference_path(root), compression="zstd")


def attach_reference(con: duckdb.DuckDBPyConnection, root: str | os.PathLike) -> list[str] | None:
    """Create :data:`VIEW` on ``con`` when the store holds a reference; its ``ref_`` columns, or None."""
    path = reference_path(root)
    if not path.is_file():
        return None
    try:
        table = pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise StoreError(f"{path}: unreadable reference ({exc})") from exc
    con.register(_TABLE, table)
    cols = [c for c in table.column_names if c != "key"]
    refs = ", ".join(f'r."{c}" AS "{PREFIX}{c}"' for c in cols)
    con.execute(f"CREATE OR REPLACE VIEW {VIEW} AS SELECT a.*, {refs} FROM annotations a "
                f"LEFT JOIN {_TABLE} r ON a.key = r.key")
    return [PREFIX + c for c in cols]
