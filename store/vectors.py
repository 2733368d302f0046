"""Cosine search over unit vectors, shared by the memory buffer (:mod:`store.memory`) and
``Store.search`` (:mod:`store.reader`): row normalisation and exact top-k by blocks of scores."""
from __future__ import annotations

import numpy as np

from store.errors import BadArgumentError

#: Upper bound of the (batch x rows) float32 score block held at once by exact search.
SCORE_BLOCK_BYTES = 64 << 20


def normalise_rows(x: np.ndarray, what: str = "query") -> np.ndarray:
    """Rows of ``x`` scaled to unit L2 norm (float32); a zero row raises :class:`BadArgumentError` naming it."""
    x = np.asarray(x, dtype=np.float32)
    norms = np.linalg.norm(x, axis=1, keepdims=True)
    zero = ~(norms[:, 0] > 0) | ~np.isfinite(norms[:, 0])
    if zero.any():
        raise BadArgumentError(f"{what} row(s) {np.flatnonzero(zero)[:5].tolist()} are zero or non-finite: no cosine similarity")
    return x / norms


def exact_topk(matrix: np.ndarray, queries: np.ndarray, k: int,
               block_bytes: int = SCORE_BLOCK_BYTES) -> tuple[np.ndarray, np.ndarray]:
    """Top-k inner products of each query against the rows of ``matrix`` (both float32, normalised).

    Returns ``(rows (B, k) int64, scores (B, k) float32)`` sorted by descending score. Work goes over
    row chunks so at most ``block_bytes`` of scores exist at once.
    """
    n = matrix.shape[0]
    b = queries.shape[0]
    k = min(k, n)
    chunk = max(k, min(n, block_bytes // (4 * max(b, 1))))
    best_rows = np.empty((b, 0), dtype=np.int64)
    best_scores = np.empty((b, 0), dtype=np.float32)
    for start in range(0, n, chunk):
        scores = queries @ matrix[start:start + chunk].T  # (B, c)
        if k == 1:
            idx = np.argmax(scores, axis=1)[:, None]
        elif k < scores.shape[1]:
            idx = np.argpartition(-scores, k - 1, axis=1)[:, :k]
        else:
            idx = np.broadcast_to(np.arange(scores.shape[1]), (b, scores.shape[1]))
        sc = np.take_along_axis(scores, idx, axis=1)
        if start == 0 and chunk >= n:
            best_rows, best_scores = idx.astype(np.int64), sc
            break
        best_rows = np.concatenate([best_rows, idx + start], axis=1)
        best_scores = np.concatenate([best_scores, sc], axis=1)
        if best_rows.shape[1] > k:
            keep = np.argpartition(-best_scores, k - 1, axis=1)[:, :k]
            best_rows = np.take_along_axis(best_rows, keep, axis=1)
            best_scores = np.take_along_axis(best_scores, keep, axis=1)
    order = np.argsort(-best_scores, axis=1, kind="stable")
    return np.take_along_axis(best_rows, order, axis=1), np.take_along_axis(best_scores, order, axis=1)


__all__ = ["SCORE_BLOCK_BYTES", "exact_topk", "normalise_rows"]
