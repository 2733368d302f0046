"""Memory buffer for closed-loop driving: reuse the annotations of the most similar stored frame.

The paper's appendix runs the VLM offline: each stored frame keeps an *environment feature vector*
next to its strategy text and command features; at run time the planner looks up the stored frame
whose features are most similar (cosine) to the current one and reuses its annotations, so no VLM
runs in the loop.

Layout (a side table of the annotation store, keyed by the same frame keys)::

    STORE/features/<feature_set>/manifest.json       {"format": "realad-features", "manifest_version",
                                                      "feature_set", "dim", "parts": [...], "rows"}
    STORE/features/<feature_set>/part-000001-<id>.parquet   columns key: string, features: float32[F]

Each :func:`add_features` call writes one part with :func:`store.atomic.atomic_write_parquet`, then
replaces the manifest with :func:`store.atomic.atomic_write_bytes` under a file lock, so a reader sees
the old or the new set of parts, never half a part. A key added again is replaced (the last part that
holds it wins). Readers list parts from the manifest, never by glob.

Defined behaviour at the edges:

- a zero (or non-finite) feature vector has no cosine similarity: :func:`add_features` refuses it,
  and :meth:`MemoryBuffer.nearest` refuses a zero query, each naming the row;
- a stored feature whose key the annotation store lacks (for the chosen annotation set) cannot give
  annotations to reuse, so it is left out of the search and listed in :attr:`MemoryBuffer.unannotated`
  (a warning says how many); frames whose annotation is present but invalid stay searchable and come
  back with their ``strategy_valid`` / ``command_valid`` flags.

Search is exact by default: rows are L2-normalised once at open into one float32 matrix, a query is
one matmul plus an ``argmax`` (k=1) or ``argpartition`` (k>1), done over row chunks so the score block
stays under :data:`store.vectors.SCORE_BLOCK_BYTES` for a 1M x 256 buffer and any batch. With ``faiss`` installed
(the optional extra ``faiss``) an index ``faiss-flat`` / ``faiss-hnsw`` / ``faiss-ivf`` can be used
instead; :meth:`MemoryBuffer.recall` measures an approximate index against exact search.
"""
from __future__ import annotations

import json
import os
import re
import uuid
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from store.atomic import atomic_write_bytes, atomic_write_parquet
from store.errors import FeatureError, StoreError
from store.manifest import FEATURES_DIR, MANIFEST_NAME, FeatureManifest, locked, read_feature_manifest
from store.reader import open_store
from store.vectors import exact_topk, normalise_rows

INDEXES = ("exact", "faiss-flat", "faiss-hnsw", "faiss-ivf")
#: Default annotation columns returned with each neighbour.
DEFAULT_COLUMNS = ("strategy_text", "strategy_embedding", "command_onehot", "command_index",
                   "strategy_valid", "command_valid")
#: Rows per Parquet row group of a feature part: reads decode row groups in parallel.
ROWS_PER_ROW_GROUP = 65536

_FEATURE_SET_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


class FeatureDimError(FeatureError):
    """Feature vectors whose size differs from the feature set's recorded size."""


class FeatureSetNotFoundError(FeatureError, FileNotFoundError):
    """No feature set of that name in the store (``add_features`` writes one)."""


class FaissUnavailable(StoreError, ImportError):
    """``index='faiss-*'`` without the optional ``faiss`` extra installed."""


def _feature_dir(store_path: str | os.PathLike, feature_set: str) -> Path:
    if not isinstance(feature_set, str) or not _FEATURE_SET_RE.match(feature_set):
        raise FeatureError(f"feature_set must match {_FEATURE_SET_RE.pattern} (a folder name), got {feature_set!r}")
    return Path(store_path) / FEATURES_DIR / feature_set


def _check_features(keys: Sequence[str], features: np.ndarray, dim: int | None) -> np.ndarray:
    """Validate keys and the (N, F) matrix; return the matrix as C-contiguous float32."""
    arr = np.asarray(features)
    if arr.ndim != 2:
        raise FeatureDimError(f"features must be a 2-D array (N, F), got shape {arr.shape}")
    if len(keys) != arr.shape[0]:
        raise FeatureError(f"{len(keys)} keys but {arr.shape[0]} feature rows")
    if dim is not None and arr.shape[1] != dim:
        raise FeatureDimError(f"features have {arr.shape[1]} columns but this feature set stores {dim}-d vectors")
    if arr.shape[1] == 0:
        raise FeatureDimError("features must have at least one column")
    arr = np.ascontiguousarray(arr, dtype=np.float32)
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise FeatureError(f"feature rows with NaN/inf at {np.flatnonzero(bad)[:5].tolist()} (keys {[keys[i] for i in np.flatnonzero(bad)[:5]]})")
    zero = ~(arr != 0).any(axis=1)
    if zero.any():
        raise FeatureError(f"all-zero feature rows at {np.flatnonzero(zero)[:5].tolist()} (keys {[keys[i] for i in np.flatnonzero(zero)[:5]]}): "
                         "a zero vector has no cosine similarity")
    for i, k in enumerate(keys):
        if not isinstance(k, str) or not k:
            raise FeatureError(f"key {i} must be a non-empty str, got {k!r}")
    if len(set(keys)) != len(keys):
        seen: set[str] = set()
        dup = next(k for k in keys if k in seen or seen.add(k))  # type: ignore[func-returns-value]
        raise FeatureError(f"duplicate key {dup!r} in one add_features call")
    return arr


def add_features(store_path: str | os.PathLike, keys: Sequence[str], features: np.ndarray,
                 feature_set: str = "default") -> Path:
    """Store one environment feature vector per key in the store's ``features/<feature_set>`` table.

    The first call fixes the feature set's size F; later calls with another size raise
    :class:`FeatureDimError` before anything is written. Returns the written part's path.
    """
    keys = [str(k) if isinstance(k, np.str_) else k for k in keys]
    folder = _feature_dir(store_path, feature_set)
    with locked(folder):
        manifest = read_feature_manifest(folder)
        arr = _check_features(keys, features, manifest.dim if manifest else None)
        n, dim = arr.shape
        manifest = manifest or FeatureManifest(feature_set=feature_set, dim=dim)
        name = f"part-{len(manifest.parts) + 1:06d}-{uuid.uuid4().hex[:8]}.parquet"
        table = pa.table({
            "key": pa.array(keys, type=pa.string()),
            "features": pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), dim),
        }, metadata={b"realad.feature_set": feature_set.encode(), b"realad.feature_dim": str(dim).encode()})
        # plain-encoded floats under zstd: dictionary encoding and byte_stream_split only slow reads
        # down for float vectors (measured here on 100k x 256: 0.56 s vs 0.90 s, same size)
        path = atomic_write_parquet(table, folder / name, compression="zstd", use_dictionary=False,
                                    row_group_size=ROWS_PER_ROW_GROUP)
        manifest.parts.append({"file": name, "rows": n})
        manifest.rows += n
        atomic_write_bytes(folder / MANIFEST_NAME, json.dumps(manifest.to_json(), indent=1).encode())
    return path


def _read_parts(folder: Path, parts: list[dict], dim: int) -> tuple[pa.Array, np.ndarray]:
    """Keys (Arrow) and the (N, dim) float32 matrix of the listed parts, in order, copied once."""
    tables = []
    for part in parts:
        path = folder / part["file"]
        try:
            table = pq.read_table(path)  # row groups decode in parallel
        except (OSError, pa.ArrowInvalid) as exc:
            raise FeatureError(f"{path}: unreadable feature part ({exc})") from exc
        ftype = table.schema.field("features").type
        if not pa.types.is_fixed_size_list(ftype) or ftype.list_size != dim:
            raise FeatureDimError(f"{path}: holds features of type {ftype}, the manifest says {dim}-d vectors")
        tables.append(table)
    feats = np.empty((sum(t.num_rows for t in tables), dim), dtype=np.float32)
    pos = 0
    for table in tables:
        for chunk in table.column("features").chunks:
            n = len(chunk)
            feats[pos:pos + n] = chunk.flatten().to_numpy(zero_copy_only=False).reshape(n, dim)
            pos += n
    keys = pa.concat_arrays([t.column("key").combine_chunks() for t in tables]) if tables else pa.array([], pa.string())
    return keys, feats


def load_features(store_path: str | os.PathLike, feature_set: str = "default") -> tuple[np.ndarray, np.ndarray]:
    """All stored features of a feature set: ``(keys (N,) object, features (N, F) float32)``.

    Keys are unique; for a key stored more than once, the last part's vector is kept.
    """
    folder = _feature_dir(store_path, feature_set)
    manifest = read_feature_manifest(folder)
    if manifest is None:
        raise FeatureSetNotFoundError(f"{folder}: no feature set {feature_set!r} (add_features writes one)")
    keys, feats = _read_parts(folder, manifest.parts, manifest.dim)
    pa.default_memory_pool().release_unused()  # decoded Parquet pages, else kept resident by the pool
    if pc.count_distinct(keys).as_py() != len(keys):
        # a key stored more than once: keep its last row, the original order otherwise
        pos = pa.table({"key": keys, "pos": pa.array(np.arange(len(keys)))})
        keep = np.sort(pos.group_by("key").aggregate([("pos", "max")]).column("pos_max").to_numpy())
        keys, feats = keys.take(pa.array(keep)), feats[keep]
    return keys.to_numpy(zero_copy_only=False), feats


@dataclass
class NearestResult:
    """Neighbours of a batch of B queries (a single query is a batch of one).

    ``keys`` (B, k) object, ``similarities`` (B, k) float32 cosine in descending order, ``rows``
    (B, k) int64 rows of the buffer, ``annotations`` column name -> array shaped (B, k, ...).
    """

    keys: np.ndarray
    similarities: np.ndarray
    rows: np.ndarray
    annotations: dict[str, np.ndarray]


class MemoryBuffer:
    """Nearest-frame search over a feature set, returning the stored annotations of the neighbours.

    Build with :meth:`open`. Holds numpy arrays (and a faiss index when asked for) but no open file
    or database handle: the store is read once at open and closed.
    """

    def __init__(self, keys: np.ndarray, matrix: np.ndarray, annotations: dict[str, np.ndarray], *,
                 feature_set: str, index: str = "exact", unannotated: Sequence[str] = (),
                 index_options: dict | None = None) -> None:
        if index not in INDEXES:
            raise FeatureError(f"index must be one of {INDEXES}, got {index!r}")
        self.keys = keys
        self.matrix = matrix
        self.annotations = annotations
        self.feature_set = feature_set
        self.dim = int(matrix.shape[1])
        self.index_kind = index
        self.unannotated = list(unannotated)
        self._faiss_index = _build_faiss(index, matrix, **(index_options or {})) if index != "exact" else None

    @classmethod
    def open(cls, store_path: str | os.PathLike, feature_set: str = "default", annotation_set: str | None = None,
             index: str = "exact", *, columns: Sequence[str] = DEFAULT_COLUMNS, **index_options) -> MemoryBuffer:
        """Load a feature set and the annotations of its keys (``annotation_set`` as in ``Store.lookup``).

        ``index_options`` go to the faiss index (``hnsw_m``, ``ef_search``, ``nlist``, ``nprobe``).
        """
        if index not in INDEXES:
            raise FeatureError(f"index must be one of {INDEXES}, got {index!r}")
        keys, feats = load_features(store_path, feature_set)
        with open_store(store_path) as store:
            looked = store.lookup(keys.tolist(), columns=list(columns), missing="mask", annotation_set=annotation_set)
        if "strategy_text" in looked:  # object array (None where no text), indexed like the others
            looked["strategy_text"] = looked["strategy_text"].to_numpy(zero_copy_only=False)
        pa.default_memory_pool().release_unused()
        present = looked.pop("present")
        unannotated = keys[~present].tolist()
        if unannotated:
            warnings.warn(f"memory buffer {feature_set!r}: {len(unannotated)} of {len(keys)} feature keys have no "
                          f"annotation in {store_path} (e.g. {unannotated[:3]}); they are left out of the search",
                          stacklevel=2)
        if not present.all():
            keys, feats = keys[present], feats[present]
            looked = {c: np.asarray(v)[present] for c, v in looked.items()}
        matrix = normalise_rows(feats, what="stored feature") if len(feats) else feats
        return cls(keys, matrix, looked, feature_set=feature_set, index=index, unannotated=unannotated,
                   index_options=index_options)

    def __len__(self) -> int:
        return int(self.matrix.shape[0])

    def _queries(self, features: np.ndarray) -> np.ndarray:
        q = np.asarray(features, dtype=np.float32)
        if q.ndim == 1:
            q = q[None, :]
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise FeatureDimError(f"query must have shape ({self.dim},) or (B, {self.dim}) for feature set "
                                  f"{self.feature_set!r}, got {np.asarray(features).shape}")
        return normalise_rows(q)

    def search(self, features: np.ndarray, k: int = 1, *, exact: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Rows (B, k) and cosine similarities (B, k) of the k nearest stored frames."""
        if k < 1:
            raise FeatureError(f"k must be >= 1, got {k}")
        if len(self) == 0:
            raise FeatureError(f"memory buffer {self.feature_set!r} holds no annotated frames")
        q = self._queries(features)
        if self._faiss_index is None or exact:
            return exact_topk(self.matrix, q, k)
        scores, rows = self._faiss_index.search(q, min(k, len(self)))
        return rows.astype(np.int64), scores.astype(np.float32)

    def nearest(self, features: np.ndarray, k: int = 1) -> NearestResult:
        """The k most similar stored frames of each query (shape (F,) or (B, F)) with their annotations."""
        rows, sims = self.search(features, k)
        safe = np.where(rows < 0, 0, rows)  # faiss marks "fewer than k found" with -1
        ann = {c: v[safe] for c, v in self.annotations.items()}
        keys = self.keys[safe]
        if (rows < 0).any():
            keys = np.where(rows < 0, None, keys)
        return NearestResult(keys=keys, similarities=sims, rows=rows, annotations=ann)

    def recall(self, sample: int = 256, k: int = 1, seed: int = 0, noise: float = 0.1) -> float:
        """recall@k of this buffer's index against exact search on ``sample`` queries.

        Queries are stored vectors plus Gaussian noise (relative scale ``noise``), a stand-in for a
        frame seen again under slightly different conditions. 1.0 for ``index="exact"``.
        """
        rng = np.random.default_rng(seed)
        n = len(self)
        picks = rng.choice(n, size=min(sample, n), replace=False)
        q = self.matrix[picks] + rng.standard_normal((len(picks), self.dim), dtype=np.float32) * (noise / np.sqrt(self.dim))
        exact_rows, _ = self.search(q, k, exact=True)
        approx_rows, _ = self.search(q, k)
        hits = sum(len(set(a.tolist()) & set(e.tolist())) for a, e in zip(approx_rows, exact_rows))
        return hits / exact_rows.size


def _build_faiss(kind: str, matrix: np.ndarray, *, hnsw_m: int = 32, ef_search: int = 64,
                 ef_construction: int = 80, nlist: int | None = None, nprobe: int = 16):
    """A faiss inner-product index over normalised rows (cosine); needs the optional ``faiss`` extra."""
    try:
        import faiss
    except ImportError as exc:
        raise FaissUnavailable(f"index={kind!r} needs faiss: pip install 'realad-annotate[faiss]' (or use index='exact')") from exc
    n, dim = matrix.shape
    if kind == "faiss-flat":
        idx = faiss.IndexFlatIP(dim)
    elif kind == "faiss-hnsw":
        idx = faiss.IndexHNSWFlat(dim, hnsw_m, faiss.METRIC_INNER_PRODUCT)
        idx.hnsw.efConstruction = ef_construction
        idx.hnsw.efSearch = ef_search
    else:  # faiss-ivf
        nlist = nlist or max(1, min(4096, int(4 * np.sqrt(max(n, 1)))))
        nlist = min(nlist, max(1, n))
        quantizer = faiss.IndexFlatIP(dim)
        idx = faiss.IndexIVFFlat(quantizer, dim, nlist, faiss.METRIC_INNER_PRODUCT)
        idx.train(matrix if n <= 64 * nlist else matrix[np.random.default_rng(0).choice(n, 64 * nlist, replace=False)])
        idx.nprobe = min(nprobe, nlist)
    if n:
        idx.add(matrix)
    return idx
