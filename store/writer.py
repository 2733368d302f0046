"""Append annotation rows to a store, one whole shard per write, and record it in the manifest.

A write is: check the rows against the store (embedding size, encoder, schema version, columns)
-> write the shard under a temp name -> hard-link it to its final name (never replacing a file)
-> write its embedding sidecar (``store.sidecar``: a raw float32 read cache) the same way
-> under the store lock, re-read the manifest, append the shard's entry, replace the manifest.
A crash at any point leaves the manifest listing only whole shards with whole sidecars; a shard
or sidecar that a killed writer left unlisted is ignored by readers.
"""
from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

from schemas import (
    COLUMN_NAMES,
    META_ENCODER_ID,
    META_SCHEMA_VERSION,
    SCHEMA_VERSION,
    SET_COLUMNS,
    annotation_schema,
    rows_to_table,
    schema_embedding_dim,
)
from store.atomic import atomic_write_parquet
from store.errors import BadArgumentError, StoreError, StoreMismatchError
from store.manifest import SHARD_DIR, Manifest, locked, read_manifest, utc_now, write_manifest
from store.sidecar import COLUMN as SIDECAR_COLUMN
from store.sidecar import sidecar_file, write_sidecar

#: Columns that identify an annotation set; the manifest keeps them per set id (schemas.SET_COLUMNS).
SET_INFO_COLUMNS: tuple[str, ...] = SET_COLUMNS

_RUN_ID_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def shard_name(run_id: str, chunk: int) -> str:
    """Deterministic file name (relative to the store) of chunk ``chunk`` of run ``run_id``."""
    return f"{SHARD_DIR}/part-{run_id}-{chunk:06d}.parquet"


def _leaf_paths(field: pa.Field) -> list[str]:
    """Parquet column paths of a field's leaves as pyarrow names them (``emb.list.element``)."""
    t = field.type
    if pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t):
        return [f"{field.name}.list.{p}" for p in _leaf_paths(t.value_field.with_name("element"))]
    if pa.types.is_struct(t):
        return [f"{field.name}.{p}" for p in (q for i in range(t.num_fields) for q in _leaf_paths(t.field(i)))]
    return [field.name]


#: Float vector columns: stored uncompressed (zstd saved 7% on unit-norm embeddings, measured
#: here, 0.931 of raw, and cost a third of the write time), without statistics or dictionary.
UNCOMPRESSED_COLUMNS: tuple[str, ...] = ("strategy_embedding", "command_probs")


def parquet_options(schema: pa.Schema, rows_per_row_group: int) -> dict[str, Any]:
    """How shards are encoded (shared by the writer and compaction).

    zstd for every column but the float vectors (:data:`UNCOMPRESSED_COLUMNS`); dictionary encoding
    only for the dictionary-typed columns (repeated ids); statistics only on the columns queries
    filter on; row groups of tens of thousands of rows, since DuckDB parallelises over row groups
    and tiny ones are several times slower. Float columns use plain encoding: measured here on
    200k x 384 unit-norm float32, byte_stream_split gave the same size under zstd and made reading
    twice as slow. Measured on 100k bench rows: the write takes 0.5x the time of ``write_table``'s
    defaults (zstd on the embeddings: 0.85x) for a file 1% smaller than the defaults' (8% larger
    than with zstd on the embeddings).
    """
    compression = {p: "none" if f.name in UNCOMPRESSED_COLUMNS else "zstd" for f in schema for p in _leaf_paths(f)}
    return {
        "compression": compression,
        "use_dictionary": [f.name for f in schema if pa.types.is_dictionary(f.type)],
        "row_group_size": int(rows_per_row_group),
        "write_statistics": ["key", "annotation_set", "created_at", "run_id"],
        "store_schema": True,
    }


def storage_table(table: pa.Table) -> pa.Table:
    """``table`` with the fixed-size list columns' values declared non-null, as shards store them.

    The annotation schema lets list values be null; Parquet then keeps a definition level per
    float and pyarrow decodes embeddings about 30% slower (measured here: 65k x 384, 0.52 s vs
    0.37 s). Values are never null (null vectors are null lists), so shards declare them so.
    """
    fields = []
    for f in table.schema:
        t = f.type
        if pa.types.is_fixed_size_list(t) and t.value_field.nullable:
            t = pa.list_(t.value_field.with_nullable(False), t.list_size)
        fields.append(f.with_type(t))
    schema = pa.schema(fields, metadata=table.schema.metadata)
    if schema.equals(table.schema):
        return table
    try:
        return table.cast(schema)
    except (pa.ArrowInvalid, pa.ArrowTypeError) as exc:
        raise StoreError(f"a vector column holds null values inside a vector: {exc}") from exc


def set_infos(table: pa.Table) -> tuple[dict[str, dict[str, Any]], dict[str, int]]:
    """Identity of each annotation set in ``table`` and its row count; one identity per set id."""
    cols = ["annotation_set", *SET_INFO_COLUMNS]
    plain = pa.table({c: table.column(c).cast(pa.string()) for c in cols})
    groups = plain.group_by(cols).aggregate([("annotation_set", "count")]).to_pylist()
    infos: dict[str, dict[str, Any]] = {}
    counts: dict[str, int] = {}
    for g in groups:
        sid = g["annotation_set"]
        info = {c: g[c] for c in SET_INFO_COLUMNS}
        if sid in infos and infos[sid] != info:
            raise StoreMismatchError(f"annotation set {sid} has two identities: {infos[sid]} and {info}")
        infos[sid] = info
        counts[sid] = counts.get(sid, 0) + g["annotation_set_count"]
    return infos, counts


def check_store_properties(manifest: Manifest, *, embedding_dim: int, encoder_id: str, where: str) -> None:
    """Raise :class:`StoreMismatchError` unless the store was made for this dim, encoder and schema."""
    if manifest.embedding_dim != embedding_dim:
        raise StoreMismatchError(f"{where}: embedding size {embedding_dim} does not match the store's {manifest.embedding_dim}")
    if manifest.encoder_id != encoder_id:
        raise StoreMismatchError(f"{where}: encoder id {encoder_id!r} does not match the store's {manifest.encoder_id!r}")
    if manifest.schema_version != SCHEMA_VERSION:
        raise StoreMismatchError(f"{where}: schema version {SCHEMA_VERSION} does not match the store's {manifest.schema_version}")


class StoreWriter:
    """Writes annotation rows into the store at ``root`` (created on the first write).

    ``run_id`` names this run's shards (``shards/part-<run_id>-<chunk>.parquet``); reopening with
    the same ``run_id`` continues after the highest chunk present, so a rerun never overwrites.
    Several writers (processes or machines) may write into one store at once.
    """

    def __init__(self, root: str | os.PathLike, *, embedding_dim: int, encoder_id: str, run_id: str,
                 rows_per_row_group: int = 65536) -> None:
        if not _RUN_ID_RE.match(run_id or ""):
            raise BadArgumentError(f"run_id {run_id!r} must be 1-128 characters of letters, digits, '.', '_', '-'")
        if int(embedding_dim) <= 0:
            raise BadArgumentError(f"embedding_dim must be positive, got {embedding_dim}")
        if rows_per_row_group <= 0:
            raise BadArgumentError(f"rows_per_row_group must be positive, got {rows_per_row_group}")
        self.root = Path(root)
        self.embedding_dim = int(embedding_dim)
        self.encoder_id = str(encoder_id)
        self.run_id = run_id
        self.rows_per_row_group = int(rows_per_row_group)
        self._schema = annotation_schema(self.embedding_dim, self.encoder_id)
        self._next_chunk: int | None = None
        manifest = read_manifest(self.root)
        if manifest is not None:
            check_store_properties(manifest, embedding_dim=self.embedding_dim, encoder_id=self.encoder_id,
                                   where=f"store {self.root}")

    # -- checks ----------------------------------------------------------------------------------
    def _conform(self, table: pa.Table | Iterable[Mapping[str, Any]]) -> pa.Table:
        """The rows as a table of the store's schema, or :class:`StoreMismatchError` naming both values."""
        if not isinstance(table, pa.Table):
            table = rows_to_table(list(table), self.embedding_dim, self.encoder_id)
        md = table.schema.metadata or {}
        if META_SCHEMA_VERSION not in md:
            raise StoreMismatchError("rows carry no schema version (build them with schemas.rows_to_table)")
        version = int(md[META_SCHEMA_VERSION])
        if version != SCHEMA_VERSION:
            raise StoreMismatchError(f"rows have schema version {version}, the store has schema version {SCHEMA_VERSION}")
        try:
            dim = schema_embedding_dim(table.schema)
        except (KeyError, ValueError) as exc:
            raise StoreMismatchError(f"rows record no embedding size: {exc}") from exc
        if dim != self.embedding_dim:
            raise StoreMismatchError(f"rows have embedding size {dim}, the store has embedding size {self.embedding_dim}")
        if META_ENCODER_ID in md and md[META_ENCODER_ID].decode() != self.encoder_id:
            raise StoreMismatchError(f"rows have encoder id {md[META_ENCODER_ID].decode()!r}, "
                                     f"the store has encoder id {self.encoder_id!r}")
        names = set(table.column_names)
        missing = [n for n in COLUMN_NAMES if n not in names]
        extra = sorted(names - set(COLUMN_NAMES))
        if missing or extra:
            raise StoreMismatchError(f"rows do not have the store's columns: missing {missing}, unknown {extra}")
        table = table.select(list(COLUMN_NAMES))
        for field in self._schema:
            have = table.schema.field(field.name).type
            if have != field.type:
                raise StoreMismatchError(f"column {field.name!r} has type {have}, the store has type {field.type}")
        encoders = [e for e in pc.unique(table.column("encoder_id").cast(pa.string())).to_pylist()]
        wrong = [e for e in encoders if e != self.encoder_id]
        if wrong:
            raise StoreMismatchError(f"rows have encoder id {wrong[0]!r}, the store has encoder id {self.encoder_id!r}")
        if table.column("key").null_count:
            raise StoreError("rows with a null key cannot be stored")
        return table.replace_schema_metadata(self._schema.metadata)

    @staticmethod
    def _check_sets(manifest: Manifest | None, infos: dict[str, dict[str, Any]]) -> None:
        for sid, info in infos.items():
            known = manifest.annotation_sets.get(sid) if manifest else None
            if known is not None and known != info:
                raise StoreMismatchError(f"annotation set {sid}: rows say {info}, the store says {known}")

    # -- chunks ------------------------------------------------------------------------------------
    def _highest_chunk(self, manifest: Manifest | None) -> int:
        """Highest chunk of this run in the manifest or on disk (-1 when none)."""
        prefix = f"part-{self.run_id}-"
        pattern = re.compile(re.escape(prefix) + r"(\d+)\.parquet$")
        names = [Path(s["file"]).name for s in (manifest.shards if manifest else [])]
        shard_dir = self.root / SHARD_DIR
        if shard_dir.is_dir():
            names += [n for n in os.listdir(shard_dir) if n.startswith(prefix)]
        chunks = [int(m.group(1)) for m in map(pattern.match, names) if m]
        return max(chunks, default=-1)

    # -- the write -----------------------------------------------------------------------------------
    def write(self, table: pa.Table | Iterable[Mapping[str, Any]]) -> str | None:
        """Commit ``table`` (or row dicts) as one shard; returns its file name, None for no rows.

        Nothing is written when the rows do not fit the store (:class:`StoreMismatchError`).
        """
        table = self._conform(table)
        if table.num_rows == 0:
            return None
        infos, counts = set_infos(table)
        manifest = read_manifest(self.root)
        if manifest is not None:
            check_store_properties(manifest, embedding_dim=self.embedding_dim, encoder_id=self.encoder_id,
                                   where=f"store {self.root}")
        self._check_sets(manifest, infos)
        if self._next_chunk is None:
            self._next_chunk = self._highest_chunk(manifest) + 1
        table = storage_table(table)
        opts = parquet_options(table.schema, self.rows_per_row_group)
        while True:
            name = shard_name(self.run_id, self._next_chunk)
            try:
                atomic_write_parquet(table, self.root / name, overwrite=False, **opts)
                break
            except FileExistsError:  # another writer with this run id took the chunk
                self._next_chunk += 1
        chunk = self._next_chunk
        self._next_chunk += 1
        path = self.root / name
        committed = False
        try:
            sidecar = write_sidecar(self.root, name, table.column(SIDECAR_COLUMN), self.embedding_dim)
            entry = {"file": name, "rows": table.num_rows, "run_id": self.run_id, "chunk": chunk,
                     "created_at": utc_now(), "size": path.stat().st_size, "sets": counts, "sidecar": sidecar}
            with locked(self.root):
                current = read_manifest(self.root)
                if current is None:
                    current = Manifest(embedding_dim=self.embedding_dim, encoder_id=self.encoder_id)
                else:  # the store may have been created by another writer meanwhile
                    check_store_properties(current, embedding_dim=self.embedding_dim, encoder_id=self.encoder_id,
                                           where=f"store {self.root}")
                    self._check_sets(current, infos)
                for file in (name, sidecar["file"]):  # a cleanup may delete unlisted files an hour old
                    if not (self.root / file).is_file():
                        raise StoreError(f"store {self.root}: {file} vanished before it could be listed (removed "
                                         "as a leftover after this writer stalled for over an hour?); the rows were "
                                         "not committed")
                current.shards.append(entry)
                for sid, info in infos.items():
                    current.annotation_sets.setdefault(sid, info)
                write_manifest(self.root, current)
                committed = True
        finally:
            if not committed:  # never listed: remove them so they are not mistaken for data
                path.unlink(missing_ok=True)
                (self.root / sidecar_file(name)).unlink(missing_ok=True)
        return name
