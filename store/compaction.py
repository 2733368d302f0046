"""Rewrite a store without its shadowed rows (older answers for a (key, annotation set)).

Shards that hold shadowed rows, and shards smaller than a row group (many small writes make
DuckDB slow), are merged into new shards of up to ``rows_per_shard`` rows, each with its embedding
sidecar (``store.sidecar``); other shards stay as they are. Order of the swap: write the new shards
and their sidecars -> replace the manifest under the store lock
(the rewritten entries replaced in place, entries that writers appended meanwhile kept after
them) -> delete the old shards and sidecars. A crash at any step leaves a consistent store; readers that opened
the old manifest keep working until the old files are deleted. Nothing but shadowed rows is dropped.
Temp files that killed writers left behind (``.tmp-*``) are removed once they are an hour old
(a live writer's temp file is younger than that).
"""
from __future__ import annotations

import datetime as _dt
import os
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from store.atomic import TEMP_PREFIX, TEMP_SUFFIX, atomic_write_parquet
from store.errors import StoreError
from store.manifest import SHARD_DIR, locked, read_manifest, utc_now, write_manifest
from store.reader import Store
from store.sidecar import COLUMN as SIDECAR_COLUMN
from store.sidecar import listed_file, sidecar_file, write_sidecar
from store.shards import Shard, load_contents
from store.writer import parquet_options, set_infos, storage_table


def _shadowed_rows(store: Store) -> dict[str, np.ndarray]:
    """Row numbers of the shadowed rows in each shard that has some."""
    t = store.sql("SELECT shard, list(shard_row ORDER BY shard_row) AS rows FROM annotations_all "
                  "WHERE shadowed GROUP BY shard")
    return {s: np.asarray(r, dtype=np.int64) for s, r in zip(t.column("shard").to_pylist(), t.column("rows").to_pylist())}


STALE_TEMP_S = 3600.0


def _remove_stale_temps(root: Path, older_than_s: float = STALE_TEMP_S) -> int:
    """Delete temp files of dead writers (older than ``older_than_s``) in the store; how many."""
    removed = 0
    now = time.time()
    for folder in (root, root / SHARD_DIR):
        if not folder.is_dir():
            continue
        for p in folder.iterdir():
            if p.name.startswith(TEMP_PREFIX) and p.name.endswith(TEMP_SUFFIX) and now - p.stat().st_mtime > older_than_s:
                p.unlink(missing_ok=True)
                removed += 1
    return removed


def compact(root: str | os.PathLike, *, skip_bad: bool = False, rows_per_shard: int = 131072,
            rows_per_row_group: int = 65536) -> dict[str, Any]:
    """Compact the store at ``root``; returns what was done (shards/rows before and after, dropped rows).

    With ``skip_bad`` bad shards are left as they are (listed, untouched, reported in ``skipped``)
    and only the good ones are compacted; a corrupt manifest is never compacted.
    """
    root = Path(root)
    contents = load_contents(root, skip_bad=skip_bad)
    if contents is None:
        raise StoreError(f"{root}: no store to compact")
    store = Store(root, contents)
    try:
        shadowed = _shadowed_rows(store)
    finally:
        store.close()
    removed_temps = _remove_stale_temps(root)
    small = [s for s in contents.shards if s.rows < rows_per_row_group]
    rewrite = [s for s in contents.shards if s.file in shadowed or (len(small) > 1 and s in small)]
    report = {"shards_before": len(contents.shards), "rows_before": sum(s.rows for s in contents.shards),
              "dropped_rows": int(sum(len(v) for v in shadowed.values())), "rewritten_shards": len(rewrite),
              "skipped": contents.skipped, "removed_temp_files": removed_temps}
    if not rewrite:
        return {**report, "shards_after": report["shards_before"], "rows_after": report["rows_before"]}
    new_entries = _write_merged(root, rewrite, shadowed, contents.manifest.embedding_dim, rows_per_shard,
                                rows_per_row_group)
    old = {s.file for s in rewrite}
    committed = False
    try:
        with locked(root):
            current = read_manifest(root)
            listed = {e["file"] for e in current.shards} if current else set()
            if current is None or not old <= listed:
                raise StoreError(f"{root}: the manifest changed during compaction (another compaction?); nothing changed")
            first = min(i for i, e in enumerate(current.shards) if e["file"] in old)
            kept = [e for e in current.shards if e["file"] not in old]
            before = sum(1 for e in current.shards[:first] if e["file"] not in old)
            current.shards = kept[:before] + new_entries + kept[before:]
            write_manifest(root, current)
            committed = True
    finally:
        if not committed:
            _remove(root, new_entries)
    _remove(root, [s.entry for s in rewrite])
    return {**report, "shards_after": len(current.shards), "rows_after": sum(e["rows"] for e in current.shards)}


def _remove(root: Path, entries: list[dict[str, Any]]) -> None:
    """Delete the shards of manifest ``entries`` and their sidecars (named in the entry or by the shard)."""
    for e in entries:
        for file in {e["file"], sidecar_file(e["file"]), listed_file(e) or e["file"]}:
            (root / file).unlink(missing_ok=True)


def _write_merged(root: Path, shards: list[Shard], shadowed: dict[str, np.ndarray], dim: int, rows_per_shard: int,
                  rows_per_row_group: int) -> list[dict[str, Any]]:
    """Write the kept rows of ``shards`` (in order) as new shards; their manifest entries."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]
    entries: list[dict[str, Any]] = []
    pending: list[pa.Table] = []
    run_ids: set[str] = set()
    buffered = 0

    def flush() -> None:
        nonlocal pending, buffered, run_ids
        table = pa.concat_tables(pending, promote_options="default")
        name = f"{SHARD_DIR}/compact-{stamp}-{len(entries):06d}.parquet"
        path = atomic_write_parquet(table, root / name, overwrite=False, **parquet_options(table.schema, rows_per_row_group))
        entry = {"file": name, "rows": table.num_rows, "run_id": "compact", "run_ids": sorted(run_ids),
                 "created_at": utc_now(), "size": path.stat().st_size, "sets": set_infos(table)[1]}
        entries.append(entry)  # listed before the sidecar exists, so a failure below removes both
        entry["sidecar"] = write_sidecar(root, name, table.column(SIDECAR_COLUMN), dim)
        pending, buffered, run_ids = [], 0, set()

    try:
        for shard in shards:
            table = storage_table(pq.read_table(shard.path))
            drop = shadowed.get(shard.file)
            if drop is not None and drop.size:
                keep = np.ones(table.num_rows, dtype=bool)
                keep[drop] = False
                table = table.filter(pa.array(keep))
            run_ids.update(r for r in [shard.entry.get("run_id"), *shard.entry.get("run_ids", [])] if r and r != "compact")
            while table.num_rows:
                take = min(table.num_rows, rows_per_shard - buffered)
                pending.append(table.slice(0, take))
                buffered += take
                table = table.slice(take)
                if buffered >= rows_per_shard:
                    flush()
        if buffered:
            flush()
    except BaseException:
        _remove(root, entries)
        raise
    return entries
