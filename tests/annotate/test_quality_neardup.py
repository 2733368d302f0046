"""Near-duplicates (annotate.quality.neardup): the LSH search finds what the exact one does, never wrongly."""
from __future__ import annotations

import numpy as np
import pytest

from annotate.quality.neardup import near_duplicates
from store.errors import BadArgumentError


def _clusters(seed: int = 1, d: int = 48) -> np.ndarray:
    rng = np.random.default_rng(seed)
    base = rng.standard_normal((400, d)).astype(np.float32)
    base /= np.linalg.norm(base, axis=1, keepdims=True)
    near = base[rng.integers(0, 400, 3000)] + rng.normal(0, 0.02, (3000, d)).astype(np.float32)
    return np.concatenate([near, rng.standard_normal((1000, d)).astype(np.float32)])


def test_exact_search_finds_every_row_with_a_neighbour_at_the_threshold():
    x = _clusters()
    found = near_duplicates(x)
    assert found.method == "exact"
    u = x / np.linalg.norm(x, axis=1, keepdims=True)
    sims = u @ u.T
    np.fill_diagonal(sims, -1)
    assert (found.has == (sims.max(axis=1) >= 0.98)).all()
    hit = found.has
    assert np.allclose(found.similarity[hit], sims[np.flatnonzero(hit), found.neighbour[hit]], atol=1e-5)


def test_lsh_search_agrees_with_the_exact_one_and_never_reports_a_false_pair():
    x = _clusters(2)
    exact, lsh = near_duplicates(x), near_duplicates(x, exact_max=0)
    assert lsh.method == "lsh"
    assert not (lsh.has & ~exact.has).any()
    assert (lsh.has & exact.has).sum() >= 0.99 * exact.has.sum()
    assert (lsh.similarity[lsh.has] >= 0.98).all()


def test_normalising_in_place_finds_the_same_and_still_names_a_zero_row():
    x = _clusters(2)
    for exact_max in (5_000, 0):
        plain = near_duplicates(x, exact_max=exact_max)
        y = x.astype(np.float32).copy()
        inplace = near_duplicates(y, exact_max=exact_max, overwrite=True)
        assert (plain.neighbour == inplace.neighbour).all() and (plain.similarity == inplace.similarity).all()
    y = x.astype(np.float32).copy()
    y[len(y) - 1] = 0
    with pytest.raises(BadArgumentError, match=rf"\[{len(y) - 1}\]"):
        near_duplicates(y, overwrite=True)
