"""Read a store: SQL through DuckDB, and fast key lookups into numpy for planner dataloaders.

Opening reads the manifest and checks each listed shard's footer (never globbing the folder, so a
half-written or foreign file is never seen) and writes nothing. The DuckDB connection is opened
lazily and reopened in a forked child (DuckDB is not fork-safe); lookups use numpy arrays loaded
once per annotation set (:mod:`store.setarrays`), indexed by :class:`store.keyindex.KeyIndex`.
Embeddings load from the shards' raw float32 sidecars (:mod:`store.sidecar`, a read cache) where
those check out, else from the Parquet column; either way the values are the same.
"""
from __future__ import annotations

import os
import re
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas import CATEGORIES, OPTIONS
from store import sidecar
from store.confine import check_statements, confine, connect
from store.embedfn import StoreEncoder, uses_embed
from store.errors import (
    AnnotationSetError,
    BadArgumentError,
    MissingKeysError,
    PredicateError,
    StoreError,
    require_utf8,
)
from store.manifest import MANIFEST_NAME, Manifest, not_a_folder
from store.references import VIEW as REFERENCE_VIEW
from store.references import attach_reference
from store.reviews import VIEW as REVIEW_VIEW
from store.reviews import attach_reviews
from store.runs import embedding_origins, served_by
from store.selection import SET_ID_RE, enclosed, matching_sets, selected_keys
from store.setarrays import PACKED, PACKED_WIDTH, SPECS, Piece, SetArrays, fill_piece, packed_view
from store.shards import Shard, StoreContents, load_contents
from store.vectors import exact_topk, normalise_rows
from store.views import create_views
from store.writer import SET_INFO_COLUMNS

#: How :meth:`Store.lookup` (and the dataloader) treat keys the store lacks.
MISSING_POLICIES: tuple[str, ...] = ("error", "mask")

#: What :meth:`Store.lookup` returns by default ("present" is always added).
DEFAULT_LOOKUP_COLUMNS: tuple[str, ...] = (
    "strategy_embedding", "command_onehot", "command_index", "strategy_valid", "command_valid")

#: ``strategy_text`` comes back as a ``pyarrow.LargeStringArray`` (null where absent or no text).
LOOKUP_COLUMNS: tuple[str, ...] = (*SPECS, "strategy_text", "key", "present")


# DuckDB connections inherited across fork must never be used or destroyed in the child.
_INHERITED: list[Any] = []


class Store:
    """A read-only view of a store folder. Use :func:`open_store`."""

    def __init__(self, root: Path, contents: StoreContents, *, allow_files: bool = False,
                 encoder: str | None = None, encoder_device: str = "cpu") -> None:
        self.root = root
        self.manifest: Manifest = contents.manifest
        self.shards: list[Shard] = contents.shards
        #: "file: reason" for each file left out under skip_bad.
        self.skipped: list[str] = contents.skipped
        self.embedding_dim: int = contents.manifest.embedding_dim
        self.encoder_id: str = contents.manifest.encoder_id
        self._con: duckdb.DuckDBPyConnection | None = None
        self._con_pid: int | None = None
        self._sets: dict[str, SetArrays] = {}
        self._ids: list[str] | None = None
        #: The store's own text encoder for embed() and search (found and loaded on first use).
        self.encoder = StoreEncoder(root, self.encoder_id, self.embedding_dim, spec=encoder, device=encoder_device)
        self._selections: dict[tuple[str, str], np.ndarray] = {}
        self._ref_columns: list[str] | None = None
        self._review_columns: list[str] | None = None
        self._searchable: dict[tuple[str, str | None], tuple[pa.Array, np.ndarray]] = {}
        #: False: SQL may only read the listed shards (``store.confine``); True lifts that.
        self.allow_files = allow_files

    # -- SQL ---------------------------------------------------------------------------------------
    def connection(self) -> duckdb.DuckDBPyConnection:
        """This process's DuckDB connection with the views (opened on first use, again after fork)."""
        if self._con is None or self._con_pid != os.getpid():
            if self._con is not None:
                _INHERITED.append(self._con)  # the parent's: closing it here could hang
            con, names = connect([str(s.path) for s in self.shards])  # shards read-only, through store.confine
            create_views(con, names, [s.file for s in self.shards], self.embedding_dim)
            self.encoder.register(con)  # embed(text): loads the encoder only when a query calls it
            self._ref_columns = attach_reference(con, self.root)  # view annotations_ref, if any
            base = REFERENCE_VIEW if self._ref_columns is not None else "annotations"
            self._review_columns = attach_reviews(con, self.root, base)  # view annotations_reviewed, if any
            confine(con, names, allow_files=self.allow_files)
            self._con, self._con_pid = con, os.getpid()
        return self._con

    def sql(self, query: str, params: Sequence[Any] | dict[str, Any] | None = None) -> pa.Table:
        """Run ``query`` over the views ``annotations`` / ``annotations_all``; the result as Arrow.

        A DuckDB query over the shards: milliseconds to seconds, not for per-item use (use
        :meth:`lookup`). ``embed(text)`` gives the store's own encoder's ``FLOAT[D]`` vector of a text,
        e.g. ``ORDER BY array_cosine_similarity(strategy_embedding, embed('...')) DESC``.
        """
        return self.sql_reader(query, params).read_all()

    def sql_reader(self, query: str, params: Sequence[Any] | dict[str, Any] | None = None,
                   batch_size: int = 65536) -> pa.RecordBatchReader:
        """Like :meth:`sql`, streamed in record batches (for exports larger than memory)."""
        require_utf8(query, "the SQL")
        if uses_embed(query):
            self.encoder.get()  # a missing encoder is one clear error, not a failure inside DuckDB
        try:
            check_statements(query, allow_files=self.allow_files)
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

    def execute(self, statement: str, params: Sequence[Any] | dict[str, Any] | None = None) -> None:
        """Run one statement of realad's own that keeps state in the session (``CREATE TEMP TABLE``,
        ``DROP``: :mod:`store.stats`, the report, ``realad eval``). Never pass user text here: it
        skips :func:`store.confine.check_statements` (the connection still opens no file)."""
        try:
            self.connection().execute(statement, params)
        except duckdb.Error as exc:
            raise self._query_error(exc) from exc

    def _query_error(self, exc: Exception) -> StoreError:
        """A DuckDB failure as a StoreError (naming a shard that vanished, e.g. by compaction)."""
        if isinstance(exc, (duckdb.Error, pa.ArrowException)):  # a vanished shard: I/O or permission error
            missing = [s.file for s in self.shards if not s.path.exists()]
            if missing:
                return StoreError(f"{self.root}: shard {missing[0]} vanished since the store was opened "
                                  "(compacted meanwhile?); open the store again")
        text = str(exc)
        if "while executing the UDF" in text:  # embed() failed inside DuckDB: its own reason
            return StoreError(f"query failed in embed(): {text.split('UDF:', 1)[-1].strip()}")
        return StoreError(f"query failed: {exc}")

    # -- annotation sets -----------------------------------------------------------------------------
    def annotation_sets(self) -> list[dict[str, Any]]:
        """Each annotation set with what identifies it (model, prompts, mode, encoder), its stored
        rows (shadowed ones included) and shards."""
        out = []
        origins = embedding_origins(self.root)
        for sid in self._set_ids():
            rows = sum(s.sets.get(sid, 0) for s in self.shards)
            n_shards = sum(1 for s in self.shards if s.sets.get(sid))
            info = {"id": sid, **self.manifest.annotation_sets.get(sid, {}), "rows": rows, "shards": n_shards}
            if sid in origins:  # written by `realad embed`: where its rows and embeddings came from
                info["embedded_from"] = origins[sid]
            out.append(info)
        return out

    def _set_ids(self) -> list[str]:
        """The sets with rows, in first-seen order (computed once: the shards of a Store never change)."""
        if self._ids is None:
            seen: dict[str, None] = {}
            for s in self.shards:
                for sid, n in s.sets.items():
                    if n:
                        seen.setdefault(sid)
            self._ids = list(seen)
        return self._ids

    @staticmethod
    def _describe_one(info: dict[str, Any]) -> str:
        return (f"{info['id']} (model {info.get('model_id')}, prompts {info.get('strategy_prompt_id')}/"
                f"{info.get('command_prompt_id')}, mode {info.get('command_mode')}, encoder {info.get('encoder_id')}, "
                f"{info['rows']} rows)")

    def _describe_sets(self) -> str:
        parts = [self._describe_one(info) for info in self.annotation_sets()]
        return "; ".join(parts) if parts else "none (the store is empty)"

    def resolve_set(self, annotation_set: str | None) -> str | None:
        """The annotation set id to use: the one given (a unique prefix works), or the only one.

        ``annotation_set`` may also be a DuckDB predicate over the sets' identity columns
        (``model_id``, ``backend``, ``command_mode``, ``strategy_prompt_id``, ``command_prompt_id``,
        ``encoder_id``, the prompts' ``*_sha256``, ``annotation_set``, ``rows``), e.g.
        ``"model_id LIKE '%Qwen2.5%' AND command_mode = 'constrained'"``: it must match exactly one
        set. Returns None for an empty store; :class:`AnnotationSetError` lists the candidates otherwise.
        """
        ids = self._set_ids()
        if annotation_set is not None and annotation_set not in ids and not SET_ID_RE.match(annotation_set):
            return self._set_by_predicate(annotation_set)
        if annotation_set is None or annotation_set in ids:
            if annotation_set is not None:
                return annotation_set
            if len(ids) <= 1:
                return ids[0] if ids else None
            raise AnnotationSetError(f"store {self.root} holds {len(ids)} annotation sets; choose one with "
                                     f"annotation_set=... / --annotation-set: {self._describe_sets()}")
        matches = [i for i in ids if i.startswith(annotation_set)]
        if len(matches) == 1:
            return matches[0]
        raise AnnotationSetError(f"annotation set {annotation_set!r} is {'ambiguous' if matches else 'not'} in store "
                                 f"{self.root}; sets: {self._describe_sets()}")

    def _set_by_predicate(self, predicate: str) -> str:
        sets = self.annotation_sets()
        try:
            matches = matching_sets(self.connection(), predicate, sets, SET_INFO_COLUMNS)
        except PredicateError:
            if re.fullmatch(r"[\w.:@/-]+", predicate):  # one word: meant as a set id, not a predicate
                raise AnnotationSetError(f"annotation set {predicate!r} is not in store {self.root} (ids are 16 hex "
                                         f"digits; a predicate works too); sets: {self._describe_sets()}") from None
            raise
        if len(matches) == 1:
            return matches[0]
        if matches:
            listed = "; ".join(self._describe_one(s) for s in sets if s["id"] in matches)
            raise AnnotationSetError(f"annotation_set={predicate!r} matches {len(matches)} annotation sets of store "
                                     f"{self.root}; it must pick exactly one: {listed}")
        raise AnnotationSetError(f"annotation_set={predicate!r} matches no annotation set of store {self.root}; "
                                 f"sets: {self._describe_sets()}")

    def _arrays(self, set_id: str) -> SetArrays:
        if set_id not in self._sets:
            self._sets[set_id] = SetArrays(set_id, self.shards, self._sidecar_failed)
        return self._sets[set_id]

    def _sidecar_failed(self, note: str) -> None:
        """A sidecar that passed the open-time check failed while loading: say so, once per note."""
        note = f"{note} (in store {self.root})"
        if note not in self.skipped:
            self.skipped.append(note)
            warnings.warn(note, stacklevel=2)

    # -- one key ---------------------------------------------------------------------------------------
    def get(self, key: str, annotation_set: str | None = None) -> list[dict[str, Any]]:
        """Everything stored for frame ``key`` (what ``realad show`` prints), one dict per row: every
        annotation set (or only ``annotation_set``: an id, a unique prefix or a predicate, as in
        :meth:`resolve_set`), older rows that a newer one shadows included (``shadowed`` true), newest
        first within a set. A row of a re-embedded set carries ``embedded_from``, a row of a served run
        ``served_by`` (the run records' provenance). A key not stored raises :class:`MissingKeysError`.

        One DuckDB query over the shards: for browsing, not per-item use (use :meth:`lookup`).
        """
        where, params = "key = $k", {"k": key}
        if annotation_set is not None:
            where, params = where + " AND annotation_set = $s", dict(params, s=self.resolve_set(annotation_set))
        rows = self.sql(f"SELECT * FROM annotations_all WHERE {where} "
                        "ORDER BY annotation_set, shadowed, created_at DESC", params).to_pylist()
        if not rows:
            n = self.sql("SELECT count(DISTINCT key) AS n FROM annotations").column("n")[0].as_py()
            in_set = f" (annotation set {params['s']})" if "s" in params else ""
            raise MissingKeysError(f"key {key!r} is not in store {self.root}{in_set} ({n} keys stored)", [key])
        origins, served = embedding_origins(self.root), served_by(self.root)
        for r in rows:
            if r["annotation_set"] in origins:
                r["embedded_from"] = origins[r["annotation_set"]]
            if r["run_id"] in served:
                r["served_by"] = served[r["run_id"]]
        return rows

    # -- embeddings by position ------------------------------------------------------------------------
    def embeddings_at(self, shards: Sequence[str], rows: Sequence[int]) -> np.ndarray:
        """The embeddings (N, D) float32 of the rows at (``shards[i]``, ``rows[i]``): a shard as the
        ``shard`` column of ``annotations_all`` names it, a row as its ``shard_row``; zeros for a null one.

        For a few rows of a big store (``annotate.quality``'s distinct strategies): no key index is
        built; only the row groups holding the rows are read, each as one checked sidecar block (or
        decoded from the Parquet where the shard has no usable sidecar).
        """
        out = np.zeros((len(rows), self.embedding_dim), dtype=np.float32)
        if not len(rows):
            return out
        by_file = {s.file: s for s in self.shards}
        shard_arr, row_arr = np.asarray(shards, dtype=object), np.asarray(rows, dtype=np.int64)
        for file in sorted(set(shard_arr.tolist())):
            shard = by_file.get(file)
            if shard is None:
                raise StoreError(f"embeddings_at: {file} is not a shard of store {self.root}")
            want = np.flatnonzero(shard_arr == file)
            md = pq.ParquetFile(shard.path).metadata
            starts = np.cumsum([0] + [md.row_group(g).num_rows for g in range(md.num_row_groups)])
            groups = np.searchsorted(starts, row_arr[want], side="right") - 1
            for g in np.unique(groups):
                start, n = int(starts[g]), int(starts[g + 1] - starts[g])
                block = np.zeros((n, self.embedding_dim), dtype=np.float32)
                fill_piece(block, Piece(shard.path, int(g), start, 0, n, None, shard.sidecar), sidecar.COLUMN,
                           self._sidecar_failed)
                pick = want[groups == g]
                out[pick] = block[row_arr[pick] - start]
        return out

    # -- lookups -----------------------------------------------------------------------------------
    def lookup(self, keys: Sequence[str], columns: Sequence[str] | None = None, missing: str = "error",
               annotation_set: str | None = None, where: str | None = None) -> dict[str, Any]:
        """Arrays for ``keys`` in their order: ``strategy_embedding`` float32 (N, D), ``command_onehot``
        int8 (N, 12), ``command_index`` int8 (N, 4) (index into ``schemas.OPTIONS[cat]``, -1 when
        invalid), ``strategy_valid`` / ``command_valid`` bool (N,), ``present`` bool (N,); optionally
        ``command_probs``, ``*_attempts``, ``key``, and ``strategy_text`` as a ``pyarrow.LargeStringArray``
        (null where absent or no text; no Python object per key).

        ``missing="error"`` raises one :class:`MissingKeysError` for all absent keys;
        ``missing="mask"`` returns zeros for them and ``present`` False. The first call per set loads
        its columns into memory; later calls are numpy gathers.

        ``where``: a DuckDB predicate over the ``annotations`` view (e.g. ``"command_valid AND
        strategy_attempts = 1"``), or over ``annotations_ref`` when the store holds reference commands
        (``store.references``: ``"direction = ref_direction"``) and ``annotations_reviewed`` when it keeps
        human reviews (``store.reviews``: ``"review_accepted"``); keys whose row fails it count as absent. It runs once per
        (set, predicate) and is kept as a mask over the set's rows, so later calls cost one more
        gather; a predicate DuckDB cannot run raises :class:`store.errors.PredicateError`.
        """
        if missing not in MISSING_POLICIES:
            raise BadArgumentError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")
        columns = list(DEFAULT_LOOKUP_COLUMNS if columns is None else columns)
        unknown = [c for c in columns if c not in LOOKUP_COLUMNS]
        if unknown:
            raise BadArgumentError(f"lookup cannot return {unknown}; it returns {list(LOOKUP_COLUMNS)}")
        if isinstance(keys, str):
            raise TypeError("keys must be a sequence of keys, not one string")
        keys = list(keys) if not isinstance(keys, list) else keys
        sid = self.resolve_set(annotation_set)
        if sid is None:
            rows, present = np.zeros(len(keys), dtype=np.int64), np.zeros(len(keys), dtype=bool)
        else:
            rows, present = self._arrays(sid).index().find(keys)
        stored = present
        if where is not None:
            present = present & self.selection(sid, where)[rows] if sid is not None else present
        if missing == "error" and not present.all():
            self._raise_missing(keys, present, sid, where=where, stored=stored)
        out: dict[str, Any] = {}
        absent = None if present.all() else ~present
        arrays = self._arrays(sid) if sid is not None else None
        if any(c in PACKED for c in columns):
            packed = arrays.packed()[rows] if arrays else np.zeros((len(keys), PACKED_WIDTH), dtype=np.int8)
            if absent is not None:
                packed[absent] = 0
                packed[absent, PACKED["command_index"]] = -1
        for col in columns:
            if col == "key":
                out["key"] = np.asarray(keys, dtype=object)
            elif col == "strategy_text":
                if arrays is None:
                    out[col] = pa.nulls(len(keys), pa.large_string())
                else:
                    out[col] = arrays.texts().take(pa.array(rows, mask=absent))
            elif col in PACKED:
                out[col] = np.ascontiguousarray(packed_view(packed, col))
            elif col != "present":
                if arrays is None:  # empty store: every key absent
                    dtype, shape = SPECS[col]
                    vals = np.zeros((len(keys), *(self.embedding_dim if s is None else s for s in shape)), dtype=dtype)
                else:
                    vals = arrays.array(col, self.embedding_dim)[rows]
                    if absent is not None:
                        vals[absent] = 0
                out[col] = vals
        out["present"] = present
        return out

    def _raise_missing(self, keys: list[str], present: np.ndarray, sid: str | None, *, where: str | None = None,
                       stored: np.ndarray | None = None) -> None:
        absent = [keys[i] for i in np.flatnonzero(~present)]
        first = ", ".join(repr(k) for k in absent[:5]) + (", ..." if len(absent) > 5 else "")
        in_set = f"annotation set {sid}" if sid else "the store (it is empty)"
        held = len(self._arrays(sid).index()) if sid else 0
        if where is not None and stored is not None:
            failing = int((stored & ~present).sum())
            raise MissingKeysError(
                f"{len(absent)} of {len(keys)} keys are not selected from {in_set} of store {self.root} "
                f"({len(absent) - failing} not stored, {failing} failing where={where!r}): {first}. "
                "Pass missing='mask' to serve them masked, or change the predicate.", absent)
        raise MissingKeysError(
            f"{len(absent)} of {len(keys)} keys are not in {in_set} of store {self.root}: {first}. "
            f"The set holds {held} keys; sets in the store: {self._describe_sets()}. "
            "Annotate the missing frames, choose another set, or pass missing='mask'.", absent)

    def selection(self, annotation_set: str | None, where: str) -> np.ndarray:
        """Bool mask over the rows of a set (load order, as :class:`KeyIndex` numbers them): True where
        the row is its key's current one and satisfies ``where``. One DuckDB query, then cached."""
        sid = self.resolve_set(annotation_set)
        if sid is None:
            return np.zeros(0, dtype=bool)
        if (sid, where) not in self._selections:
            keys = selected_keys(self.connection(), where, sid, relation=self._predicate_relation())
            arrays = self._arrays(sid)
            rows, found = arrays.index().find(keys.to_numpy(zero_copy_only=False))
            mask = np.zeros(arrays.rows, dtype=bool)
            mask[rows[found]] = True
            self._selections[(sid, where)] = mask
        return self._selections[(sid, where)]

    @property
    def reference_columns(self) -> list[str] | None:
        """The ``ref_*`` columns of the view ``annotations_ref`` (None: the store holds no reference)."""
        self.connection()
        return self._ref_columns

    @property
    def review_columns(self) -> list[str] | None:
        """The ``review_*`` columns of the view ``annotations_reviewed`` (None: the store keeps no reviews)."""
        self.connection()
        return self._review_columns

    def _predicate_relation(self) -> str:
        """What ``where=`` predicates run over: ``annotations``, joined to the reference and the reviews the
        store keeps (``store.references``, ``store.reviews``)."""
        if self.review_columns is not None:
            return REVIEW_VIEW
        return REFERENCE_VIEW if self.reference_columns is not None else "annotations"

    # -- search by meaning ---------------------------------------------------------------------------
    def _search_matrix(self, sid: str, where: str | None) -> tuple[pa.Array, np.ndarray]:
        """Keys and unit-row embedding matrix of the set's current rows that have an embedding."""
        if (sid, where) not in self._searchable:
            pred = "strategy_embedding IS NOT NULL" + (f" AND {enclosed(where, 'where')}" if where else "")
            keys = selected_keys(self.connection(), pred, sid, relation=self._predicate_relation())
            arrays = self._arrays(sid)
            rows, _ = arrays.index().find(keys.to_numpy(zero_copy_only=False))
            emb = arrays.array("strategy_embedding", self.embedding_dim)[rows]
            self._searchable[(sid, where)] = (keys, normalise_rows(emb, "stored embedding") if len(emb) else emb)
        return self._searchable[(sid, where)]

    def search(self, text: str, k: int = 5, *, annotation_set: str | None = None,
               where: str | None = None) -> pa.Table:
        """The ``k`` stored strategies nearest in meaning to ``text``, best first: ``rank``, ``key``,
        ``similarity`` (cosine), ``strategy_text``, the four commands, ``command_valid``.

        ``text`` is embedded with the store's own encoder (see :mod:`store.embedfn`); the search is the
        memory buffer's exact one (:func:`store.vectors.exact_topk`) over the current rows of the set
        that have an embedding (and satisfy ``where``, if given). The first search per set loads its
        embeddings; later ones cost one matrix-vector product.
        """
        if not isinstance(text, str) or not text.strip():
            raise BadArgumentError(f"search text must be a non-empty string, got {text!r}")
        require_utf8(text, "the search text")
        if not isinstance(k, int) or k < 1:
            raise BadArgumentError(f"k must be a positive integer, got {k!r}")
        sid = self.resolve_set(annotation_set)
        names = ["rank", "key", "similarity", "strategy_text", *CATEGORIES, "command_valid", "annotation_set"]
        if sid is None:
            return pa.table({n: pa.array([], pa.string()) for n in names})
        keys, matrix = self._search_matrix(sid, where)
        if len(keys) == 0:
            hit_rows, sims = np.zeros((1, 0), dtype=np.int64), np.zeros((1, 0), dtype=np.float32)
        else:
            query = normalise_rows(self.encoder.encode([text]), "query embedding")
            hit_rows, sims = exact_topk(matrix, query, k)
        hit_keys = keys.take(pa.array(hit_rows[0])).to_pylist()
        got = self.lookup(hit_keys, columns=["strategy_text", "command_index", "command_valid"], annotation_set=sid)
        cols: dict[str, Any] = {"rank": pa.array(np.arange(1, len(hit_keys) + 1), pa.int32()),
                                "key": pa.array(hit_keys, pa.string()), "similarity": pa.array(sims[0], pa.float32()),
                                "strategy_text": got["strategy_text"].cast(pa.string())}
        for j, cat in enumerate(CATEGORIES):
            cols[cat] = pa.array([OPTIONS[cat][i] if i >= 0 else None for i in got["command_index"][:, j].tolist()],
                                 pa.string())
        cols["command_valid"] = pa.array(got["command_valid"])
        cols["annotation_set"] = pa.array([sid] * len(hit_keys), pa.string())
        return pa.table(cols)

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
        self._selections.clear()
        self._searchable.clear()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_store(path: str | os.PathLike, *, skip_bad: bool = False, allow_files: bool = False,
               encoder: str | None = None, encoder_device: str = "cpu") -> Store:
    """Open the store at ``path`` read-only. Bad files raise :class:`StoreError` naming them;
    ``skip_bad=True`` leaves them out and lists them in ``Store.skipped``. Its SQL may only read the
    store's shards unless ``allow_files=True`` (:mod:`store.confine`). ``encoder`` names the folder
    of the store's text encoder for ``embed()`` / :meth:`Store.search` where the store's run records
    do not (see :mod:`store.embedfn`); nothing is loaded until one is used."""
    root = Path(path)
    if not root.is_dir():
        raise StoreError(not_a_folder(root))
    contents = load_contents(root, skip_bad=skip_bad)
    if contents is None:
        raise StoreError(f"{root}: no {MANIFEST_NAME} in it: not a realad store, or one nothing was written to yet")
    return Store(root, contents, allow_files=allow_files, encoder=encoder, encoder_device=encoder_device)


def pending(root: str | os.PathLike, keys: Sequence[str], annotation_set: str, *, skip_bad: bool = False) -> list[str]:
    """The ``keys`` (order kept) that the store holds no row for in ``annotation_set``.

    Reads only the ``key`` (and, in shards holding several sets, ``annotation_set``) columns of the
    shards the manifest lists for that set. A store that does not exist yet has every key pending.
    """
    keys = list(keys)
    contents = load_contents(root, skip_bad=skip_bad)
    if contents is None or not keys:
        return keys
    arrays = SetArrays(annotation_set, contents.shards)
    done = arrays.map(arrays.read_keys)
    if not done:
        return keys
    query = pa.array(keys, type=pa.string())
    stored = pa.concat_arrays([d.cast(pa.string()) for d in done])
    return query.filter(pc.invert(pc.is_in(query, value_set=stored))).to_pylist()
