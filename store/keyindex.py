"""Key -> row index over millions of keys without millions of Python strings.

Keys are held as one numpy array of fixed-width bytes (zero-padded to a multiple of 8 bytes, at
most 4096 bytes) and indexed by a 64-bit hash of those bytes, sorted once (numpy sorts uint64 fast); a lookup hashes the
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

#: Odd 64-bit weights (fixed seed: the index is rebuilt per process, so only determinism matters).
_WEIGHTS = np.random.default_rng(0x5EED).integers(0, 2**63, 512, dtype=np.uint64) * np.uint64(2) + np.uint64(1)


def key_width(arrays: Sequence[pa.Array]) -> int:
    """Byte width (multiple of 8, at least 8) that holds the longest key of ``arrays``."""
    longest = max((pc.max(pc.binary_length(a)).as_py() or 0 for a in arrays if len(a)), default=0)
    if longest > 8 * len(_WEIGHTS):
        raise ValueError(f"a stored key is {longest} bytes long; keys longer than {8 * len(_WEIGHTS)} bytes are not supported")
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


def encode_query(keys: Sequence[str], width: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Query keys as ``S{width}`` plus the mask of keys short enough to be stored (None: all are);
    a longer key is never truncated into a match.

    ASCII keys convert in C (numpy encodes them while building the array); others go key by key.
    """
    try:
        fixed = np.array(keys, dtype=f"S{width}")
    except UnicodeEncodeError:
        enc = [str(k).encode() for k in keys]
    else:
        if not len(keys) or max(map(len, keys)) <= width:
            return fixed, None
        enc = [str(k).encode() for k in keys]
    fits = np.fromiter((len(e) <= width for e in enc), dtype=bool, count=len(enc))
    return np.array([e if ok else b"" for e, ok in zip(enc, fits)], dtype=f"S{width}"), fits


def hash_fixed(keys: np.ndarray) -> np.ndarray:
    """64-bit hash of each fixed-width key: its 8-byte words times fixed odd constants, summed mod 2^64.

    One matrix-vector product, so hashing a batch costs microseconds. Distinct keys of equal width
    collide only if a weighted sum of their word differences vanishes mod 2^64; the index checks
    the bytes of every match and falls back to exact keys if stored keys ever collide.
    """
    n = keys.shape[0]
    words = np.ascontiguousarray(keys).view(np.uint64).reshape(n, -1)
    return words @ _WEIGHTS[: words.shape[1]]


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
        self._starts: np.ndarray | None = None
        if self.hashed and self._codes.size:
            # bucket table over the top bits of the sorted hashes (about 2 buckets per key): most
            # lookups hit their key at the bucket's first position with two memory reads instead of
            # a binary search's ~20; the rest (absent keys, crowded buckets) fall back to the search
            bits = max(1, int(np.ceil(np.log2(self._codes.size))) + 1)
            self._shift = np.uint64(64 - bits)
            bounds = np.arange(2 ** bits, dtype=np.uint64) << self._shift
            self._starts = np.searchsorted(self._codes, bounds).astype(np.int32 if self._codes.size < 2**31 else np.int64)
            np.minimum(self._starts, self._codes.size - 1, out=self._starts)

    def __len__(self) -> int:
        """Number of distinct keys."""
        return int(self._rows.size)

    def find(self, keys: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """Rows of ``keys`` (0 where absent) and the mask of keys present, in the order given."""
        q, fits = encode_query(keys, self.width)
        if len(self._rows) == 0 or q.size == 0:
            return np.zeros(q.size, dtype=np.int64), np.zeros(q.size, dtype=bool)
        if self._starts is not None:
            codes = hash_fixed(q)
            pos = self._starts[codes >> self._shift]
            hit = self._codes[pos] == codes
            if not hit.all():
                miss = np.flatnonzero(~hit)
                pos = pos.astype(np.int64)
                pos[miss] = np.minimum(np.searchsorted(self._codes, codes[miss]), self._codes.size - 1)
                hit[miss] = self._codes[pos[miss]] == codes[miss]
        else:
            codes = q
            pos = np.minimum(np.searchsorted(self._codes, codes), self._codes.size - 1)
            hit = self._codes[pos] == codes
        rows = self._rows[pos]
        present = hit & (self.keys[rows] == q)
        if fits is not None:
            present &= fits
        if not present.all():
            rows[~present] = 0
        return rows, present

    def stored_keys(self) -> np.ndarray:
        """Distinct stored keys (``S{width}``), one per winning row."""
        return self.keys[self._rows]
