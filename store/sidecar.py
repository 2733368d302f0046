"""The embedding read cache: a raw float32 copy of each shard's embeddings, next to the shard.

Why: decoding Parquet's ``list<float>`` embedding column (a repetition and a definition level per
value) is nearly all of the time it takes to open a store for lookups (measured here: about 15 us
per 384-d row, half a minute for 2M rows on 2 cores); reading the same values as raw bytes is a
copy out of the page cache.

Layout: ``shards/<shard name without .parquet>.emb.f32`` holds the shard's ``strategy_embedding``
column as rows x D little-endian float32 in C order (row i at byte i * D * 4), null vectors as
zeros (what ``Store.lookup`` returns for them); no header, exactly rows * D * 4 bytes.

The Parquet shard stays the source of truth: DuckDB reads only it, and nothing is ever computed
from a sidecar that the shard does not hold. The writer and compaction derive the sidecar from the
same table as the shard and publish it atomically (temp file, fsync, rename) after the shard and
before the manifest lists the shard; the shard's manifest entry records it::

    "sidecar": {"file": "shards/part-R-000003.emb.f32", "column": "strategy_embedding",
                "dtype": "<f4", "shape": [rows, D], "size": rows * D * 4, "sample_blake2b": "..."}

``sample_blake2b`` is a digest of up to 16 evenly spaced rows, so a file replaced by another of the
same size is noticed at open without reading it all. A reader uses a sidecar only when its entry,
size and sampled rows agree; otherwise (missing, truncated, replaced, a store written before
sidecars existed) it decodes the Parquet column instead - same answers, slower - and says so in
a warning and in ``Store.skipped``. Files in ``shards/`` that no manifest entry names are ignored.
"""
from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np
import pyarrow as pa

from store.arrays import fill, fixed_list_values
from store.atomic import atomic_write_with
from store.errors import StoreError

#: The column a sidecar holds, its on-disk dtype and the file name suffix.
COLUMN = "strategy_embedding"
DTYPE = "<f4"
SUFFIX = ".emb.f32"
_SAMPLE_ROWS = 16
_BLOCK_ROWS = 16384  # rows converted per write: bounded extra memory


class SidecarError(StoreError):
    """A sidecar that cannot be used (the reader falls back to the Parquet column)."""


def sidecar_file(shard_file: str) -> str:
    """The sidecar's name (relative to the store) for the shard ``shard_file``."""
    return shard_file.removesuffix(".parquet") + SUFFIX


def listed_file(entry: dict[str, Any]) -> str | None:
    """The sidecar file a shard's manifest entry names (None when it names none)."""
    record = entry.get("sidecar")
    return record["file"] if isinstance(record, dict) and isinstance(record.get("file"), str) else None


def _sample_rows(rows: int) -> np.ndarray:
    return np.unique(np.linspace(0, rows - 1, min(rows, _SAMPLE_ROWS)).astype(np.int64)) if rows else np.zeros(0, np.int64)


def _digest(sample: np.ndarray) -> str:
    return hashlib.blake2b(np.ascontiguousarray(sample, dtype=DTYPE).tobytes(), digest_size=16).hexdigest()


def write_sidecar(root: Path, shard_file: str, column: pa.ChunkedArray, dim: int) -> dict[str, Any]:
    """Write the sidecar of the shard ``shard_file`` from its embedding ``column``; its manifest record.

    Replaces a stray file of that name (the caller owns the shard name, so any file there is a
    leftover of a killed writer, never listed).
    """
    rows = len(column)
    name = sidecar_file(shard_file)

    def write(fh: BinaryIO) -> None:
        buf = np.empty((min(rows, _BLOCK_ROWS), dim), dtype=DTYPE)
        for chunk in column.chunks:
            if not chunk.null_count and pa.types.is_fixed_size_list(chunk.type) and len(chunk):
                vals = fixed_list_values(chunk)
                if vals.dtype == np.dtype(DTYPE) and vals.shape[1] == dim:  # the stored bytes as they are
                    fh.write(memoryview(vals).cast("B"))
                    continue
            for a in range(0, len(chunk), _BLOCK_ROWS):
                part = chunk.slice(a, _BLOCK_ROWS)
                block = buf[:len(part)]
                fill(block, part)
                fh.write(memoryview(block).cast("B"))

    path = atomic_write_with(root / name, write, overwrite=True)
    sample = np.empty((len(_sample_rows(rows)), dim), dtype=DTYPE)
    fill(sample, column.take(pa.array(_sample_rows(rows))).combine_chunks())
    return {"file": name, "column": COLUMN, "dtype": DTYPE, "shape": [rows, dim], "size": path.stat().st_size,
            "sample_blake2b": _digest(sample)}


def read_rows(path: Path, start: int, out: np.ndarray) -> None:
    """Fill ``out`` (C-contiguous float32, n x D) with rows ``start .. start+n`` of a sidecar."""
    view = memoryview(out).cast("B")
    offset = start * out.shape[1] * out.itemsize
    with open(path, "rb", buffering=0) as fh:
        got = 0
        while got < len(view):
            n = os.preadv(fh.fileno(), [view[got:]], offset + got)
            if n <= 0:
                raise SidecarError(f"{path.name}: ends after {offset + got} bytes")
            got += n


def check_sidecar(root: Path, entry: dict[str, Any], rows: int, dim: int) -> Path:
    """The usable sidecar path of a shard's manifest entry, or :class:`SidecarError` saying why not."""
    file = listed_file(entry)
    if file is None:
        raise SidecarError(f"{entry['file']}: malformed sidecar record {entry.get('sidecar')!r}")
    record = entry["sidecar"]
    if sys.byteorder != "little":
        raise SidecarError(f"{file}: little-endian float32, this machine is big-endian")
    if record.get("column") != COLUMN or record.get("dtype") != DTYPE or record.get("shape") != [rows, dim]:
        raise SidecarError(f"{file}: records column {record.get('column')!r}, dtype {record.get('dtype')!r}, "
                           f"shape {record.get('shape')}; expected {COLUMN!r}, {DTYPE!r}, {[rows, dim]}")
    path = (root / file).resolve()
    if root.resolve() not in path.parents:
        raise SidecarError(f"{file}: path leaves the store folder")
    expected = rows * dim * np.dtype(DTYPE).itemsize
    try:
        size = path.stat().st_size
    except FileNotFoundError:
        raise SidecarError(f"{file}: missing") from None
    if size != expected or record.get("size") != expected:
        raise SidecarError(f"{file}: {size} bytes, expected {expected} ({rows} x {dim} float32; "
                           f"the manifest records {record.get('size')}): truncated or replaced")
    idx = _sample_rows(rows)
    sample = np.empty((len(idx), dim), dtype=DTYPE)
    try:
        for i, r in enumerate(idx.tolist()):
            read_rows(path, r, sample[i:i + 1])
    except OSError as exc:
        raise SidecarError(f"{file}: unreadable ({exc})") from exc
    if _digest(sample) != record.get("sample_blake2b"):
        raise SidecarError(f"{file}: its sampled rows differ from those written with the shard (replaced?)")
    return path
