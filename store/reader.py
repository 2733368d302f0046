"""Read a store: SQL through DuckDB, and fast key lookups into numpy for planner dataloaders.

Opening reads the manifest and checks each listed shard's footer (never globbing the folder, so a
half-written or foreign file is never seen) and writes nothing. The DuckDB connection is opened
lazily and reopened in a forked child (DuckDB is not fork-safe); lookups use numpy arrays loaded
once per annotation set, indexed by :class:`store.keyindex.KeyIndex`.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Iterable, Sequence

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas import CATEGORIES, ONEHOT_SIZE, PROB_SIZE
from store.errors import AnnotationSetError, MissingKeysError, StoreError
from store.keyindex import KeyIndex, arrow_to_fixed, key_width
from store.manifest import MANIFEST_NAME, Manifest
from store.shards import Shard, StoreContents, load_contents
from store.views import create_views

#: What :meth:`Store.lookup` returns by default ("present" is always added).
DEFAULT_LOOKUP_COLUMNS: tuple[str, ...] = (
    "strategy_embedding", "command_onehot", "command_index", "strategy_valid", "command_valid")

#: Stored columns lookup can load: numpy dtype and per-row shape (``None`` = the embedding size).
_ARRAY_COLUMNS: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "strategy_embedding": (np.float32, (None,)),
    "command_onehot": (np.int8, (ONEHOT_SIZE,)),
    "command_probs": (np.float32, (PROB_SIZE,)),
    "strategy_valid": (np.bool_, ()),
    "command_valid": (np.bool_, ()),
    "strategy_attempts": (np.int16, ()),
    "command_attempts": (np.int16, ()),
}
#: Columns computed from stored ones: command_index (N, 4) int8 = option index per category, -1 if none.
_DERIVED = {"command_index": "command_onehot"}
LOOKUP_COLUMNS: tuple[str, ...] = (*_ARRAY_COLUMNS, *_DERIVED, "key", "present")

# DuckDB connections inherited across fork must never be used or destroyed in the child.
_INHERITED: list[Any] = []


def _command_index(onehot: np.ndarray) -> np.ndarray:
    """(N, 12) one-hot -> (N, 4) int8 option index per category (-1 where the category has no slot set)."""
    groups = onehot.reshape(onehot.shape[0], len(CATEGORIES), -1)
    idx = groups.argmax(axis=2).astype(np.int8)
    idx[groups.max(axis=2) <= 0] = -1
    return idx


def _fill(out: np.ndarray, chunk: pa.Array, mask: np.ndarray | None) -> None:
    """Copy one Arrow column chunk (rows selected by ``mask``) into ``out``; nulls become zeros."""
    n = len(chunk)
    valid = np.ones(n, dtype=bool) if chunk.null_count == 0 else chunk.is_valid().to_numpy(zero_copy_only=False)
    if pa.types.is_fixed_size_list(chunk.type):
        width = chunk.type.list_size
        child = chunk.values.slice(chunk.offset * width, n * width)
        if child.null_count:  # Parquet marks the slots of null lists as null too
            child = child.fill_null(0)
        vals = child.to_numpy(zero_copy_only=False)
        vals = vals.reshape(n, width)
    elif pa.types.is_list(chunk.type) or pa.types.is_large_list(chunk.type):
        width = out.shape[1]
        vals = np.zeros((n, width), dtype=out.dtype)
        vals[valid] = pc.list_flatten(chunk).to_numpy(zero_copy_only=False).reshape(-1, width)
    else:
        vals = chunk.to_numpy(zero_copy_only=False)
    if mask is not None:
        vals, valid = vals[mask], valid[mask]
    out[...] = vals
    if not valid.all():
        out[~valid] = 0


class _SetArrays:
    """One annotation set's rows in numpy, in load order (manifest order, then row order)."""

    def __init__(self, set_id: str, shards: list[Shard]) -> None:
        self.set_id = set_id
        self.shards = [s for s in shards if s.sets.get(set_id)]
        self.rows = sum(s.sets[set_id] for s in self.shards)
        self.arrays: dict[str, np.ndarray] = {}
        self._index: KeyIndex | None = None

    def _chunks(self, columns: list[str]) -> Iterable[tuple[dict[str, pa.Array], np.ndarray | None]]:
        """Row groups of the set's shards: the columns asked for and the mask of this set's rows."""
        for shard in self.shards:
            mixed = shard.sets[self.set_id] != shard.rows
            pf = pq.ParquetFile(shard.path)
            read = columns + (["annotation_set"] if mixed and "annotation_set" not in columns else [])
            for rg in range(pf.num_row_groups):
                tbl = pf.read_row_group(rg, columns=read)
                mask = None
                if mixed:
                    mask = pc.equal(tbl.column("annotation_set").cast(pa.string()), self.set_id)
                    mask = mask.combine_chunks().to_numpy(zero_copy_only=False)
                yield {c: tbl.column(c).combine_chunks() for c in columns}, mask

    def index(self) -> KeyIndex:
        """The key index (built on first use): newest-wins by created_at, then load order."""
        if self._index is None:
            keys: list[pa.Array] = []
            created = np.empty(self.rows, dtype=np.int64)
            pos = 0
            for cols, mask in self._chunks(["key", "created_at"]):
                k = cols["key"] if mask is None else cols["key"].filter(pa.array(mask))
                keys.append(k)
                _fill(created[pos:pos + len(k)], cols["created_at"].cast(pa.int64()), mask)
                pos += len(k)
            width = key_width(keys)
            fixed = np.empty(self.rows, dtype=f"S{width}")
            pos = 0
            for k in keys:
                fixed[pos:pos + len(k)] = arrow_to_fixed(k, width)
                pos += len(k)
            del keys
            order = None if self.rows < 2 or bool((np.diff(created) >= 0).all()) else created
            self._index = KeyIndex(fixed, order)
        return self._index

    def array(self, column: str, embedding_dim: int) -> np.ndarray:
        """The whole set's values of a stored column (loaded on first use into one buffer)."""
        if column not in self.arrays:
            dtype, shape = _ARRAY_COLUMNS[column]
            shape = tuple(embedding_dim if s is None else s for s in shape)
            out = np.empty((self.rows, *shape), dtype=dtype)
            pos = 0
            for cols, mask in self._chunks([column]):
                n = len(cols[column]) if mask is None else int(mask.sum())
                _fill(out[pos:pos + n], cols[column], mask)
                pos += n
            self.arrays[column] = out
        return self.arrays[column]


class Store:
    """A read-only view of a store folder. Use :func:`open_store`."""

    def __init__(self, root: Path, contents: StoreContents) -> None:
        self.root = root
        self.manifest: Manifest = contents.manifest
        self.shards: list[Shard] = contents.shards
        #: "file: reason" for each file left out under skip_bad.
        self.skipped: list[str] = contents.skipped
        self.embedding_dim: int = contents.manifest.embedding_dim
        self.encoder_id: str = contents.manifest.encoder_id
        self._con: duckdb.DuckDBPyConnection | None = None
        self._con_pid: int | None = None
        self._sets: dict[str, _SetArrays] = {}

    # -- SQL ---------------------------------------------------------------------------------------
    def connection(self) -> duckdb.DuckDBPyConnection:
        """This process's DuckDB connection with the views (opened on first use, again after fork)."""
        if self._con is None or self._con_pid != os.getpid():
            if self._con is not None:
                _INHERITED.append(self._con)  # the parent's: closing it here could hang
            con = duckdb.connect(":memory:")
            create_views(con, [str(s.path) for s in self.shards], [s.file for s in self.shards], self.embedding_dim)
            self._con, self._con_pid = con, os.getpid()
        return self._con

    def sql(self, query: str, params: Sequence[Any] | dict[str, Any] | None = None) -> pa.Table:
        """Run ``query`` over the views ``annotations`` / ``annotations_all``; the result as Arrow."""
        return self.sql_reader(query, params).read_all()

    def sql_reader(self, query: str, params: Sequence[Any] | dict[str, Any] | None = None,
                   batch_size: int = 65536) -> pa.RecordBatchReader:
        """Like :meth:`sql`, streamed in record batches (for exports larger than memory)."""
        try:
            rel = self.connection().sql(query, params=params)
            if rel is None:  # a statement without a result
                return pa.RecordBatchReader.from_batches(pa.schema([]), [])
            reader = rel.to_arrow_reader(batch_size)
        except duckdb.Error as exc:
            raise self._query_error(exc) from exc

        def batches() -> Iterable[pa.RecordBatch]:
            try:
                yield from reader
            except (duckdb.Error, pa.ArrowException) as exc:
                raise self._query_error(exc) from exc

        return pa.RecordBatchReader.from_batches(reader.schema, batches())

    def _query_error(self, exc: Exception) -> StoreError:
        """A DuckDB failure as a StoreError (naming a shard that vanished, e.g. by compaction)."""
        if isinstance(exc, (duckdb.IOException, pa.ArrowException)):
            missing = [s.file for s in self.shards if not s.path.exists()]
            if missing:
                return StoreError(f"{self.root}: shard {missing[0]} vanished since the store was opened "
                                  "(compacted meanwhile?); open the store again")
        return StoreError(f"query failed: {exc}")

    # -- annotation sets -----------------------------------------------------------------------------
    def annotation_sets(self) -> list[dict[str, Any]]:
        """Each annotation set with what identifies it (model, prompts, mode, encoder), its stored
        rows (shadowed ones included) and shards."""
        out = []
        for sid in self._set_ids():
            rows = sum(s.sets.get(sid, 0) for s in self.shards)
            n_shards = sum(1 for s in self.shards if s.sets.get(sid))
            out.append({"id": sid, **self.manifest.annotation_sets.get(sid, {}), "rows": rows, "shards": n_shards})
        return out

    def _set_ids(self) -> list[str]:
        seen: dict[str, None] = {}
        for s in self.shards:
            for sid, n in s.sets.items():
                if n:
                    seen.setdefault(sid)
        return list(seen)

    def _describe_sets(self) -> str:
        parts = []
        for info in self.annotation_sets():
            parts.append(f"{info['id']} (model {info.get('model_id')}, prompts {info.get('strategy_prompt_id')}/"
                         f"{info.get('command_prompt_id')}, mode {info.get('command_mode')}, {info['rows']} rows)")
        return "; ".join(parts) if parts else "none (the store is empty)"

    def resolve_set(self, annotation_set: str | None) -> str | None:
        """The annotation set id to use: the one given (a unique prefix works), or the only one.

        Returns None for an empty store; :class:`AnnotationSetError` lists the sets otherwise.
        """
        ids = self._set_ids()
        if annotation_set is None:
            if len(ids) <= 1:
                return ids[0] if ids else None
            raise AnnotationSetError(f"store {self.root} holds {len(ids)} annotation sets; choose one with "
                                     f"annotation_set=... / --annotation-set: {self._describe_sets()}")
        matches = [i for i in ids if i.startswith(annotation_set)]
        if annotation_set in ids:
            return annotation_set
        if len(matches) == 1:
            return matches[0]
        raise AnnotationSetError(f"annotation set {annotation_set!r} is {'ambiguous' if matches else 'not'} in store "
                                 f"{self.root}; sets: {self._describe_sets()}")

    def _arrays(self, set_id: str) -> _SetArrays:
        if set_id not in self._sets:
            self._sets[set_id] = _SetArrays(set_id, self.shards)
        return self._sets[set_id]

    # -- lookups -----------------------------------------------------------------------------------
    def lookup(self, keys: Sequence[str], columns: Sequence[str] | None = None, missing: str = "error",
               annotation_set: str | None = None) -> dict[str, np.ndarray]:
        """Arrays for ``keys`` in their order: ``strategy_embedding`` float32 (N, D), ``command_onehot``
        int8 (N, 12), ``command_index`` int8 (N, 4) (index into ``schemas.OPTIONS[cat]``, -1 when
        invalid), ``strategy_valid`` / ``command_valid`` bool (N,), ``present`` bool (N,); optionally
        ``command_probs``, ``*_attempts``, ``key``.

        ``missing="error"`` raises one :class:`MissingKeysError` for all absent keys;
        ``missing="mask"`` returns zeros for them and ``present`` False. The first call per set loads
        its columns into memory; later calls are numpy gathers.
        """
        if missing not in ("error", "mask"):
            raise ValueError(f"missing must be 'error' or 'mask', got {missing!r}")
        columns = list(DEFAULT_LOOKUP_COLUMNS if columns is None else columns)
        unknown = [c for c in columns if c not in LOOKUP_COLUMNS]
        if unknown:
            raise ValueError(f"lookup cannot return {unknown}; it returns {list(LOOKUP_COLUMNS)}")
        if isinstance(keys, str):
            raise TypeError("keys must be a sequence of keys, not one string")
        keys = list(keys) if not isinstance(keys, list) else keys
        sid = self.resolve_set(annotation_set)
        if sid is None:
            rows, present = np.zeros(len(keys), dtype=np.int64), np.zeros(len(keys), dtype=bool)
        else:
            rows, present = self._arrays(sid).index().find(keys)
        if missing == "error" and not present.all():
            self._raise_missing(keys, present, sid)
        out: dict[str, np.ndarray] = {}
        for col in columns:
            if col == "present":
                continue
            if col == "key":
                out["key"] = np.asarray(keys, dtype=object)
                continue
            src = _DERIVED.get(col, col)
            dtype, shape = _ARRAY_COLUMNS[src]
            if sid is None:
                full = np.zeros((0, *(self.embedding_dim if s is None else s for s in shape)), dtype=dtype)
                vals = np.zeros((len(keys), *full.shape[1:]), dtype=dtype)
            else:
                vals = self._arrays(sid).array(src, self.embedding_dim)[rows]
                if not present.all():
                    vals[~present] = 0
            if col == "command_index":
                vals = _command_index(vals)
                vals[~present] = -1
            out[col] = vals
        out["present"] = present
        return out

    def _raise_missing(self, keys: list[str], present: np.ndarray, sid: str | None) -> None:
        absent = [keys[i] for i in np.flatnonzero(~present)]
        first = ", ".join(repr(k) for k in absent[:5]) + (", ..." if len(absent) > 5 else "")
        where = f"annotation set {sid}" if sid else "the store (it is empty)"
        held = len(self._arrays(sid).index()) if sid else 0
        raise MissingKeysError(
            f"{len(absent)} of {len(keys)} keys are not in {where} of store {self.root}: {first}. "
            f"The set holds {held} keys; sets in the store: {self._describe_sets()}. "
            "Annotate the missing frames, choose another set, or pass missing='mask'.", absent)

    def coverage(self, keys: Sequence[str]) -> dict[str, dict[str, int]]:
        """Per annotation set: how many of ``keys`` it holds (``present``), of ``requested``, and
        how many distinct keys it stores (``stored``)."""
        keys = list(keys)
        out = {}
        for sid in self._set_ids():
            index = self._arrays(sid).index()
            _, present = index.find(keys)
            out[sid] = {"present": int(present.sum()), "requested": len(keys), "stored": len(index)}
        return out

    def close(self) -> None:
        """Drop the DuckDB connection (this process's only) and the loaded arrays."""
        if self._con is not None and self._con_pid == os.getpid():
            self._con.close()
        self._con = None
        self._sets.clear()

    def __enter__(self) -> "Store":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_store(path: str | os.PathLike, *, skip_bad: bool = False) -> Store:
    """Open the store at ``path`` read-only. Bad files raise :class:`StoreError` naming them;
    ``skip_bad=True`` leaves them out and lists them in ``Store.skipped``."""
    root = Path(path)
    if not root.is_dir():
        raise StoreError(f"{root}: no such store (folder does not exist)")
    contents = load_contents(root, skip_bad=skip_bad)
    if contents is None:
        raise StoreError(f"{root}: no {MANIFEST_NAME} in it: not a realad store, or one nothing was written to yet")
    return Store(root, contents)


def pending(root: str | os.PathLike, keys: Sequence[str], annotation_set: str, *, skip_bad: bool = False) -> list[str]:
    """The ``keys`` (order kept) that the store holds no row for in ``annotation_set``.

    Reads only the ``key`` (and, in shards holding several sets, ``annotation_set``) columns of the
    shards the manifest lists for that set. A store that does not exist yet has every key pending.
    """
    keys = list(keys)
    contents = load_contents(root, skip_bad=skip_bad)
    if contents is None or not keys:
        return keys
    done = [cols["key"] if mask is None else cols["key"].filter(pa.array(mask))
            for cols, mask in _SetArrays(annotation_set, contents.shards)._chunks(["key"])]
    if not done:
        return keys
    query = pa.array(keys, type=pa.string())
    stored = pa.concat_arrays([d.cast(pa.string()) for d in done])
    return query.filter(pc.invert(pc.is_in(query, value_set=stored))).to_pylist()
