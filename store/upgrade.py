"""``realad store upgrade``: rewrite a store of an older schema version in the current one.

Schema versions (``schemas.SCHEMA_VERSION``) and what each step adds to every row:

- 1 -> 2: ``image_policy`` = ``frame`` (every earlier set was shown its frames), and
  ``strategy_finish`` / ``command_finish`` = one null per attempt (the finish reason was not
  recorded). Set ids do not change (``frame`` does not enter the id), so a resumed run after the
  upgrade still finds its frames done.

How: under the compaction lock and the store lock (writers refuse an older store anyway), every
listed shard is read, given the new columns and written whole under a ``compact-`` name with its
sidecar; then the manifest is replaced once, listing the new shards with the new schema version
and the old files in its ``retired`` list, which are deleted afterwards (a kill in between leaves
them to ``realad store verify --fix`` or the next compaction, as compaction's own do). A store
already at the current version is left untouched.
"""
from __future__ import annotations

import datetime as _dt
import os
import uuid
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from schemas import COLUMN_NAMES, SCHEMA_VERSION, annotation_schema
from store.atomic import atomic_write_parquet
from store.errors import StoreError
from store.manifest import SHARD_DIR, locked, read_manifest, utc_now, write_manifest
from store.orphans import COMPACT_PREFIX, compaction_lock, delete_retired, require_compaction_lock, retire
from store.sidecar import COLUMN as SIDECAR_COLUMN
from store.sidecar import write_sidecar
from store.writer import parquet_options, storage_table


def _nulls_like(lists: pa.ChunkedArray) -> pa.Array:
    """A list<string> column of one null per element of ``lists`` (a list column, one per attempt)."""
    arr = lists.combine_chunks()
    offsets = arr.offsets
    return pa.ListArray.from_arrays(offsets, pa.nulls(len(arr.values), pa.string()))


def upgrade_table(table: pa.Table, version: int, dim: int, encoder_id: str) -> pa.Table:
    """``table`` (rows of schema ``version``) as rows of the current schema."""
    if version < 2:
        n = table.num_rows
        table = table.append_column("image_policy", pa.array(["frame"] * n, pa.string()))
        table = table.append_column("strategy_finish", _nulls_like(table.column("strategy_raw")))
        table = table.append_column("command_finish", _nulls_like(table.column("command_raw")))
    schema = annotation_schema(dim, encoder_id)
    cols = [table.column(f.name).cast(f.type) for f in schema]
    return storage_table(pa.Table.from_arrays(cols, schema=schema))


def upgrade(root: str | os.PathLike, *, rows_per_row_group: int = 65536) -> dict[str, Any]:
    """Rewrite the store at ``root`` in the current schema (see the module docstring); what was done."""
    root = Path(root)
    if read_manifest(root, allow_older=True) is None:
        raise StoreError(f"{root}: no store to upgrade")
    with compaction_lock(root) as got:
        require_compaction_lock(got, root)
        with locked(root):
            manifest = read_manifest(root, allow_older=True)
            before = manifest.schema_version
            if before == SCHEMA_VERSION:
                return {"store": str(root), "from_version": before, "to_version": SCHEMA_VERSION, "rewritten_shards": 0,
                        "rows": sum(e["rows"] for e in manifest.shards)}
            stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
            new_entries: list[dict[str, Any]] = []
            try:
                for i, entry in enumerate(manifest.shards):
                    table = upgrade_table(pq.read_table(root / entry["file"]), before, manifest.embedding_dim,
                                          manifest.encoder_id)
                    if table.num_rows != entry["rows"]:
                        raise StoreError(f"{root / entry['file']}: {table.num_rows} rows, the manifest says {entry['rows']}")
                    name = f"{SHARD_DIR}/{COMPACT_PREFIX}v{SCHEMA_VERSION}-{stamp}-{i:06d}.parquet"
                    path = atomic_write_parquet(table.select(list(COLUMN_NAMES)), root / name, overwrite=False,
                                                **parquet_options(table.schema, rows_per_row_group))
                    new = {k: v for k, v in entry.items() if k not in ("file", "size", "sidecar")}
                    new.update(file=name, size=path.stat().st_size, upgraded_at=utc_now())
                    new_entries.append(new)
                    new["sidecar"] = write_sidecar(root, name, table.column(SIDECAR_COLUMN), manifest.embedding_dim)
            except BaseException:
                for e in new_entries:
                    for f in (e["file"], (e.get("sidecar") or {}).get("file")):
                        if f:
                            (root / f).unlink(missing_ok=True)
                raise
            retired = retire(root, manifest.shards)
            manifest.shards = new_entries
            manifest.retired = manifest.retired + retired
            manifest.schema_version = SCHEMA_VERSION
            for info in manifest.annotation_sets.values():
                info.setdefault("image_policy", "frame")
            write_manifest(root, manifest)
        delete_retired(root, retired)
    return {"store": str(root), "from_version": before, "to_version": SCHEMA_VERSION,
            "rewritten_shards": len(new_entries), "rows": sum(e["rows"] for e in new_entries)}


__all__ = ["upgrade", "upgrade_table"]
