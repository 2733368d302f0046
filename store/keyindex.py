"""Key -> row index over millions of keys without millions of Python strings.

Keys are held as one numpy array of fixed-width bytes (zero-padded to a multiple of 8 bytes) and
indexed by a 64-bit hash of those bytes, sorted once (numpy sorts uint64 fast); a lookup hashes the
batch's keys, ``np.searchsorted`` finds candidates and a byte comparison confirms them, so a hash
collision can never return a wrong row. If two different stored keys share a hash (about 1e-7 for
2M keys) the index sorts the key bytes themselves instead: slower to build, same answers.

Duplicate keys resolve newest-wins: the row with the greatest ``order`` value (caller's ranking,
e.g. created_at then load position) is the one a key maps to.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

_SEED = np.uint64(0x9E3779B97F4A7C15)
_MUL = np.uint64(0xFF51AFD7ED558CCD)
_SHIFT = np.uint64(33)


def key_width(arrays: Sequence[pa.Array]) -> int:
    """Byte width (multiple of 8, at least 8) that holds the longest key of ``arrays``."""
    longest = max((pc.max(pc.binary_length(a)).as_py() or 0 for a in arrays if len(a)), default=0)
    return max(8, -(-int(longest) // 8) * 8)


def arrow_to_fixed(arr: pa.Array, width: int) -> np.ndarray:
    """A string array as numpy ``S{width}`` (zero-padded); ASCII goes through Arrow, no Python objects."""
    if isinstance(arr, pa.ChunkedArray):
        arr = arr.combine_chunks()
    if arr.null_count:
        raise ValueError("keys must not be null")
    if len(arr) == 0:
        return np.zeros(0, dtype=f"S{width}")
    arr = arr.cast(pa.string())
    if pc.all(pc.string_is_ascii(arr)).as_py():
        padded = pc.utf8_rpad(arr, width=width, padding="\x00").cast(pa.binary()).cast(pa.binary(width))
        return np.frombuffer(padded.buffers()[1], dtype=f"S{width}", count=len(padded), offset=padded.offset * width).copy()
    return np.array([s.encode() for s in arr.to_pylist()], dtype=f"S{width}")


def encode_query(keys: Sequence[str], width: int) -> tuple[np.ndarray, np.ndarray]:
    """Query keys as ``S{width}`` plus a mask of keys too long to be stored (never truncated into a match)."""
    enc = [k.encode() for k in keys]
    fits = np.fromiter((len(e) <= width for e in enc), dtype=bool, count=len(enc))
    if not fits.all():
        enc = [e if ok else b"" for e, ok in zip(enc, fits)]
    return np.array(enc, dtype=f"S{width}"), fits


def hash_fixed(keys: np.ndarray) -> np.ndarray:
    """64-bit hash of each fixed-width key (a multiply-xorshift over its 8-byte words)."""
    n = keys.shape[0]
    words = np.ascontiguousarray(keys).view(np.uint64).reshape(n, -1)
    h = np.full(n, _SEED, dtype=np.uint64)
    for j in range(words.shape[1]):
        h ^= words[:, j]
        h *= _MUL
        h ^= h >> _SHIFT
    h *= _MUL
    h ^= h >> _SHIFT
    return h


class KeyIndex:
    """Maps keys to rows of arrays held in load order; newest-wins among duplicate keys."""

    def __init__(self, keys: np.ndarray, order: np.ndarray | None = None) -> None:
        """``keys``: ``S{width}`` array, one per row; ``order``: rank per row (larger = newer), or
        None when rows are already oldest-first."""
        self.keys = keys
        self.width = keys.dtype.itemsize
        n = keys.shape[0]
        rows = np.arange(n, dtype=np.int64) if order is None else np.argsort(order, kind="stable").astype(np.int64)
        self.hashed = True
        codes = hash_fixed(keys)[rows]
        o = np.argsort(codes, kind="stable")
        codes, rows = codes[o], rows[o]
        last = np.ones(n, dtype=bool)
        if n > 1:
            last[:-1] = codes[1:] != codes[:-1]
            dup = np.flatnonzero(~last[:-1]) if n > 1 else np.zeros(0, np.int64)
            if dup.size and (keys[rows[dup]] != keys[rows[dup + 1]]).any():
                self.hashed = False  # a real hash collision: index the bytes themselves
                o = np.argsort(keys[rows], kind="stable")
                rows = rows[o]
                codes = keys[rows]
                last[:-1] = codes[1:] != codes[:-1]
        self._codes = codes[last]
        self._rows = rows[last]
        self.shadowed = int(n - self._rows.size)

    def __len__(self) -> int:
        """Number of distinct keys."""
        return int(self._rows.size)

    def find(self, keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``keys`` (0 where absent) and the mask of keys present, in the order given."""
        q, fits = encode_query(keys, self.width)
        if len(self._rows) == 0 or q.size == 0:
            return np.zeros(q.size, dtype=np.int64), np.zeros(q.size, dtype=bool)
        codes = hash_fixed(q) if self.hashed else q
        pos = np.searchsorted(self._codes, codes)
        np.minimum(pos, self._codes.size - 1, out=pos)
        rows = self._rows[pos]
        present = (self._codes[pos] == codes) & fits
        present &= self.keys[rows] == q
        rows[~present] = 0
        return rows, present

    def stored_keys(self) -> np.ndarray:
        """Distinct stored keys (``S{width}``), one per winning row."""
        return self.keys[self._rows]
