"""Near-duplicate strategies: which stored embeddings have another within cosine >= 0.98.

Never an N x N matrix: rows are compared in blocks of :data:`_BLOCK` against the matrix, so
at most one (block, U) slab of scores exists at once. Callers pass one embedding per *distinct* strategy text (identical texts are
exact duplicates, found by hashing before this), which is what keeps a collapsed store cheap.

- up to :data:`EXACT_MAX` distinct vectors: exact, every pair is looked at (blockwise);
- above: random-hyperplane LSH (SimHash, Charikar 2002): :data:`LSH_TABLES` tables of
  :data:`LSH_BITS` sign bits; vectors that share a table's code are verified exactly, so a pair is
  never reported wrongly, and a pair at cosine 0.98 (angle 11.5 deg) shares one table's code with
  probability (1 - 0.2003 / pi) ** 20 = 0.27, at least one of 24 tables with probability 0.9994. A
  code shared by more than :data:`BUCKET_CAP` vectors is verified against a seeded sample of
  that many (said in the result: ``capped_buckets``).

Cost: exact, U**2 * D / 2 multiply-adds (5,000 x 384: 1e10, about a second here); LSH, U * D * 480 for the
codes plus the verified candidates.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from store.errors import BadArgumentError
from store.memory import normalise_rows

THRESHOLD = 0.98
EXACT_MAX = 5_000
LSH_BITS = 20
LSH_TABLES = 24
BUCKET_CAP = 2048
_BLOCK = 1024
_SMALL = 8  # buckets up to this size are verified pair by pair, vectorised
_BATCH_CELLS = 1 << 22  # scores per batched product of same-size buckets (16 MB)


@dataclass
class NearDuplicates:
    """Per row: the most similar other row (-1: none at or above the threshold) and its cosine."""

    neighbour: np.ndarray  # int64 (U,)
    similarity: np.ndarray  # float32 (U,)
    method: str  # "exact" | "lsh"
    capped_buckets: int = 0

    @property
    def has(self) -> np.ndarray:
        return self.neighbour >= 0


def near_duplicates(emb: np.ndarray, threshold: float = THRESHOLD, *, exact_max: int = EXACT_MAX,
                    seed: int = 0, overwrite: bool = False) -> NearDuplicates:
    """For each row of ``emb`` (U, D) its nearest other row at cosine >= ``threshold`` (see the module doc).

    ``overwrite=True``: ``emb`` (float32) may be normalised in place, block by block, so that a
    large one is not copied (2M x 384 float32 is 3 GB)."""
    u = len(emb)
    neighbour = np.full(u, -1, dtype=np.int64)
    similarity = np.zeros(u, dtype=np.float32)
    if u < 2:
        return NearDuplicates(neighbour, similarity, "exact")
    if overwrite and emb.dtype == np.float32 and emb.flags.writeable and emb.flags.c_contiguous:
        x = emb
        try:
            for start in range(0, u, 1 << 16):
                x[start:start + (1 << 16)] = normalise_rows(x[start:start + (1 << 16)], "stored embedding")
        except BadArgumentError:  # say which rows of the whole (the scaled ones are still not zero)
            normalise_rows(x, "stored embedding")
            raise
    else:
        x = normalise_rows(emb, "stored embedding")
    if u <= exact_max:
        for start in range(0, u, _BLOCK):
            sims = x[start:start + _BLOCK] @ x.T  # one (block, U) slab of scores at a time
            n = len(sims)
            sims[np.arange(n), np.arange(start, start + n)] = -2.0  # not the row itself
            best = np.argmax(sims, axis=1)
            sim = sims[np.arange(n), best]
            hit = sim >= threshold
            neighbour[start:start + n] = np.where(hit, best, -1)
            similarity[start:start + n] = np.where(hit, sim, 0.0)
        return NearDuplicates(neighbour, similarity, "exact")
    rng = np.random.default_rng(seed)
    capped = 0
    weights = 1 << np.arange(LSH_BITS, dtype=np.int64)

    def keep(rows: np.ndarray, others: np.ndarray, sims: np.ndarray) -> None:
        """Record (row -> other, sim) where sim reaches the threshold and beats the row's best so far."""
        ok = sims >= threshold
        rows, others, sims = rows[ok], others[ok], sims[ok]
        o = np.argsort(sims, kind="stable")  # ascending: for a row listed twice the larger sim is written last
        rows, others, sims = rows[o], others[o], sims[o]
        better = sims > similarity[rows]
        neighbour[rows[better]] = others[better]
        similarity[rows[better]] = sims[better]

    for _ in range(LSH_TABLES):
        planes = rng.standard_normal((x.shape[1], LSH_BITS)).astype(np.float32)
        codes = np.empty(u, dtype=np.int64)
        for start in range(0, u, 1 << 16):
            codes[start:start + (1 << 16)] = ((x[start:start + (1 << 16)] @ planes) > 0) @ weights
        order = np.argsort(codes, kind="stable")
        sorted_codes = codes[order]
        cuts = np.flatnonzero(np.diff(sorted_codes)) + 1
        starts, ends = np.concatenate([[0], cuts]), np.concatenate([cuts, [u]])
        sizes = ends - starts
        # small buckets, all at once: the pairs (i, i + k) of the sorted order that share a code
        small = np.repeat(sizes <= _SMALL, sizes)
        for k in range(1, _SMALL):
            same = (sorted_codes[k:] == sorted_codes[:-k]) & small[k:]
            i, j = order[:-k][same], order[k:][same]
            for c in range(0, len(i), 1 << 16):
                a, b = i[c:c + (1 << 16)], j[c:c + (1 << 16)]
                sims = np.einsum("ij,ij->i", x[a], x[b])
                keep(np.concatenate([a, b]), np.concatenate([b, a]), np.concatenate([sims, sims]))
        # larger buckets up to BUCKET_CAP: all pairs, the buckets of one size stacked into one batched product
        # (a Python step per bucket was 53 s of a 2M-strategy store's 89)
        mid = (sizes > _SMALL) & (sizes <= BUCKET_CAP)
        for size in np.unique(sizes[mid]):
            first = starts[sizes == size]
            per = max(1, _BATCH_CELLS // (int(size) * int(size)))
            for c in range(0, len(first), per):
                members = order[first[c:c + per, None] + np.arange(size)]  # (buckets, size)
                xs = x[members]
                sims = xs @ xs.transpose(0, 2, 1)
                sims[:, np.arange(size), np.arange(size)] = -2.0
                best = np.argmax(sims, axis=2)
                got = np.take_along_axis(sims, best[:, :, None], axis=2)[:, :, 0]
                keep(members.ravel(), np.take_along_axis(members, best, axis=1).ravel(), got.ravel())
        for a, b in zip(starts[sizes > BUCKET_CAP], ends[sizes > BUCKET_CAP]):
            members = order[a:b]
            pool = members if len(members) <= BUCKET_CAP else rng.choice(members, BUCKET_CAP, replace=False)
            capped += len(members) > BUCKET_CAP
            for c in range(0, len(members), _BLOCK):
                block = members[c:c + _BLOCK]
                sims = x[block] @ x[pool].T
                sims[block[:, None] == pool[None, :]] = -2.0
                best = np.argmax(sims, axis=1)
                keep(block, pool[best], sims[np.arange(len(block)), best])
    return NearDuplicates(neighbour, similarity, "lsh", capped)


__all__ = ["BUCKET_CAP", "EXACT_MAX", "LSH_BITS", "LSH_TABLES", "NearDuplicates", "THRESHOLD", "near_duplicates"]
