"""One annotation set's rows as numpy arrays, for :meth:`store.reader.Store.lookup` and the dataloader:
which columns there are (dtype, shape, the packed int8 block), where each row group of each shard
goes, and loading them (row groups in parallel; embeddings from the checked sidecars, else Parquet).
:mod:`store.reader` is the store's facade over it."""
from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas import CATEGORIES, ONEHOT_SIZE, PROB_SIZE
from store import sidecar
from store.arrays import fill
from store.errors import StoreError
from store.keyindex import KeyIndex
from store.shards import Shard

#: Columns lookup returns: numpy dtype and per-row shape (``None`` = the embedding size).
#: ``command_index`` is derived from ``command_onehot``: option index per category, -1 if none.
SPECS: dict[str, tuple[type, tuple[int | None, ...]]] = {
    "strategy_embedding": (np.float32, (None,)),
    "command_onehot": (np.int8, (ONEHOT_SIZE,)),
    "command_index": (np.int8, (len(CATEGORIES),)),
    "strategy_valid": (np.bool_, ()),
    "command_valid": (np.bool_, ()),
    "command_probs": (np.float32, (PROB_SIZE,)),
    "strategy_attempts": (np.int16, ()),
    "command_attempts": (np.int16, ()),
}
#: Small per-row columns held side by side in one int8 (N, 18) array, so that a lookup gathers
#: them in one pass over memory instead of four.
PACKED: dict[str, slice] = {
    "command_onehot": slice(0, ONEHOT_SIZE),
    "command_index": slice(ONEHOT_SIZE, ONEHOT_SIZE + len(CATEGORIES)),
    "strategy_valid": slice(ONEHOT_SIZE + len(CATEGORIES), ONEHOT_SIZE + len(CATEGORIES) + 1),
    "command_valid": slice(ONEHOT_SIZE + len(CATEGORIES) + 1, ONEHOT_SIZE + len(CATEGORIES) + 2),
}
PACKED_WIDTH = ONEHOT_SIZE + len(CATEGORIES) + 2
def packed_view(packed: np.ndarray, column: str) -> np.ndarray:
    """One column of a packed (N, 18) array (or of rows gathered from it), with its own dtype and shape."""
    part = packed[:, PACKED[column]]
    return part[:, 0].view(np.bool_) if SPECS[column][0] is np.bool_ else part


def command_index(onehot: np.ndarray) -> np.ndarray:
    """(N, 12) one-hot -> (N, 4) int8 option index per category (-1 where the category has no slot set)."""
    groups = onehot.reshape(onehot.shape[0], len(CATEGORIES), -1)
    idx = groups.argmax(axis=2).astype(np.int8)
    idx[groups.max(axis=2) <= 0] = -1
    return idx


@dataclass(frozen=True)
class Piece:
    """One row group of a shard: where its rows of the set go in the set's arrays."""

    path: Path
    row_group: int
    start: int  # the row group's first row in the shard
    offset: int
    rows: int
    mask: np.ndarray | None  # which of the row group's rows belong to the set (None: all)
    sidecar: Path | None  # the shard's checked embedding sidecar


def read_threads() -> int:
    """Row groups decoded at once: Parquet decodes one column chunk on one thread, so loading a
    single column is parallel only across row groups. Capped to bound the decoded pages in flight."""
    return max(1, min(len(os.sched_getaffinity(0)), 8))


def fill_piece(dest: np.ndarray, p: Piece, column: str, report: Callable[[str], None]) -> None:
    """Fill ``dest`` with a piece's values of ``column``: embeddings from its checked sidecar block when
    it has one (``report`` is told when that fails), else decoded from the Parquet row group."""
    if column == sidecar.COLUMN and p.sidecar is not None:
        try:
            if p.mask is None:
                sidecar.read_rows(p.sidecar, p.start, dest)
            else:
                whole = np.empty((len(p.mask), dest.shape[1]), dtype=dest.dtype)
                sidecar.read_rows(p.sidecar, p.start, whole)
                dest[...] = whole[p.mask]
            return
        except (OSError, sidecar.SidecarError) as exc:
            report(f"{p.sidecar.name}: {exc}; decoded {p.path.name} instead (same values, slower)")
    fill(dest, SetArrays._read(p, column), p.mask)


class SetArrays:
    """One annotation set's rows in numpy, in load order (manifest order, then row order)."""

    def __init__(self, set_id: str, shards: list[Shard], report: Callable[[str], None] = warnings.warn) -> None:
        """``report`` is told about each sidecar that failed while loading (its rows come from Parquet)."""
        self.set_id = set_id
        self.report = report
        self.shards = [s for s in shards if s.sets.get(set_id)]
        self.rows = sum(s.sets[set_id] for s in self.shards)
        self.arrays: dict[str, np.ndarray] = {}
        self._index: KeyIndex | None = None
        self._texts: pa.LargeStringArray | None = None
        self._pieces: list[Piece] | None = None

    def pieces(self) -> list[Piece]:
        """The set's row groups in load order, with their offsets (masks read for mixed shards)."""
        if self._pieces is None:
            pieces, offset = [], 0
            for shard in self.shards:
                md = pq.ParquetFile(shard.path).metadata
                mixed = shard.sets[self.set_id] != shard.rows
                start = 0
                for rg in range(md.num_row_groups):
                    mask = None
                    n = group_rows = md.row_group(rg).num_rows
                    if mixed:
                        col = pq.ParquetFile(shard.path).read_row_group(rg, columns=["annotation_set"]).column(0)
                        mask = pc.equal(col.cast(pa.string()), self.set_id).combine_chunks().to_numpy(zero_copy_only=False)
                        n = int(mask.sum())
                    if n:
                        pieces.append(Piece(shard.path, rg, start, offset, n, mask, shard.sidecar))
                        offset += n
                    start += group_rows
            if offset != self.rows:
                raise StoreError(f"annotation set {self.set_id}: shards hold {offset} rows, the manifest records {self.rows}")
            self._pieces = pieces
        return self._pieces

    def map(self, fn: Callable[[Piece], Any]) -> list[Any]:
        """``fn`` over every piece, several row groups at once; results in piece order."""
        pieces = self.pieces()
        if len(pieces) <= 1 or read_threads() == 1:
            return [fn(p) for p in pieces]
        with ThreadPoolExecutor(read_threads()) as pool:
            return list(pool.map(fn, pieces))

    @staticmethod
    def _read(piece: Piece, column: str) -> pa.Array:
        """One column of a piece, all rows of the row group."""
        col = pq.ParquetFile(piece.path).read_row_group(piece.row_group, columns=[column], use_threads=False).column(0)
        return col.combine_chunks()

    def read_keys(self, piece: Piece) -> pa.Array:
        """The keys of the set's rows in a piece."""
        k = self._read(piece, "key")
        return k if piece.mask is None else k.filter(pa.array(piece.mask))

    def index(self) -> KeyIndex:
        """The key index (built on first use): newest-wins by created_at, then load order."""
        if self._index is None:
            created = np.empty(self.rows, dtype=np.int64)

            def read(p: Piece) -> list[str]:
                fill(created[p.offset:p.offset + p.rows], self._read(p, "created_at").cast(pa.int64()), p.mask)
                return self.read_keys(p).cast(pa.string()).to_pylist()

            keys = [k for part in self.map(read) for k in part]
            order = None if self.rows < 2 or bool((np.diff(created) >= 0).all()) else created
            self._index = KeyIndex(keys, order)
            del keys
            pa.default_memory_pool().release_unused()
        return self._index

    def _load_piece(self, out: np.ndarray, p: Piece, column: str) -> None:
        """Fill the piece's slice of ``out``: embeddings from the sidecar when it has one, else Parquet."""
        fill_piece(out[p.offset:p.offset + p.rows], p, column, self.report)

    def _load(self, out: np.ndarray, column: str) -> None:
        """Fill ``out`` (rows of this set, load order) with a stored column, row groups in parallel."""
        self.map(lambda p: self._load_piece(out, p, column))

    def texts(self) -> pa.LargeStringArray:
        """The whole set's strategy texts, one Arrow array (64-bit offsets: no 2 GB limit)."""
        if self._texts is None:
            def read(p: Piece) -> pa.Array:
                t = self._read(p, "strategy_text")
                return (t if p.mask is None else t.filter(pa.array(p.mask))).cast(pa.large_string())

            parts = self.map(read)
            self._texts = pa.concat_arrays(parts) if parts else pa.array([], pa.large_string())
            pa.default_memory_pool().release_unused()
        return self._texts

    def packed(self) -> np.ndarray:
        """The (N, 18) int8 array of one-hot, command index and both validity flags (see PACKED)."""
        if "_packed" not in self.arrays:
            packed = np.zeros((self.rows, PACKED_WIDTH), dtype=np.int8)
            self._load(packed[:, PACKED["command_onehot"]], "command_onehot")
            for flag in ("strategy_valid", "command_valid"):
                self._load(packed[:, PACKED[flag].start], flag)
            step = 1 << 20  # derive the indices in slices: bounded temporaries
            for a in range(0, self.rows, step):
                packed[a:a + step, PACKED["command_index"]] = command_index(packed[a:a + step, PACKED["command_onehot"]])
            self.arrays["_packed"] = packed
            pa.default_memory_pool().release_unused()
        return self.arrays["_packed"]

    def array(self, column: str, embedding_dim: int) -> np.ndarray:
        """The whole set's values of a lookup column (loaded on first use into one buffer)."""
        if column in PACKED:
            return packed_view(self.packed(), column)
        if column not in self.arrays:
            dtype, shape = SPECS[column]
            out = np.empty((self.rows, *(embedding_dim if s is None else s for s in shape)), dtype=dtype)
            self._load(out, column)
            self.arrays[column] = out
            pa.default_memory_pool().release_unused()  # decoded pages would stay resident in Arrow's pool
        return self.arrays[column]


__all__ = ["PACKED", "PACKED_WIDTH", "SPECS", "Piece", "SetArrays", "command_index", "packed_view", "read_threads"]
