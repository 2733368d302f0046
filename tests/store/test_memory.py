"""store.memory: the feature side table, nearest-frame search against a float64 brute force, the
annotations it returns, edge cases (ties, zero vectors, wrong sizes, unannotated keys) and faiss indexes."""
from __future__ import annotations

import json
import multiprocessing as mp

import numpy as np
import pytest
from store_rows import ENCODER, expected_choices, expected_embedding, make_table

from schemas import onehot
from store import StoreWriter, open_store
from store.memory import FeatureDimError, MemoryBuffer, add_features, load_features
from store.vectors import exact_topk, normalise_rows

DIM = 8  # strategy embedding size
F = 12  # environment feature size
KEYS = [f"frame{i:04d}" for i in range(300)]


def brute_force(stored: np.ndarray, queries: np.ndarray) -> np.ndarray:
    """Cosine similarities in float64, (B, N)."""
    s = stored.astype(np.float64)
    q = np.atleast_2d(queries).astype(np.float64)
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return q @ s.T


def clustered(n: int, dim: int, seed: int, centres: int = 20) -> np.ndarray:
    """Feature vectors around a few centres, like frames of recurring situations."""
    rng = np.random.default_rng(seed)
    c = rng.standard_normal((centres, dim))
    return (c[rng.integers(0, centres, n)] + 0.3 * rng.standard_normal((n, dim))).astype(np.float32)


@pytest.fixture(scope="module")
def filled(tmp_path_factory):
    """A store with annotations for KEYS and features for KEYS in two parts."""
    root = tmp_path_factory.mktemp("mem")
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r").write(make_table(KEYS, DIM, invalid=["frame0007"]))
    feats = clustered(len(KEYS), F, seed=1)
    add_features(root, KEYS[:100], feats[:100])
    add_features(root, KEYS[100:], feats[100:])
    return root, feats


def test_side_table_round_trip(filled):
    root, feats = filled
    manifest = json.loads((root / "features" / "default" / "manifest.json").read_text())
    assert manifest["dim"] == F and manifest["feature_set"] == "default" and manifest["rows"] == len(KEYS)
    assert len(manifest["parts"]) == 2
    keys, got = load_features(root)
    assert keys.tolist() == KEYS and got.dtype == np.float32
    np.testing.assert_array_equal(got, feats)


def test_nearest_single_and_batch_match_brute_force(filled):
    root, feats = filled
    buf = MemoryBuffer.open(root)
    queries = clustered(9, F, seed=2)
    ref = brute_force(feats, queries)
    one = buf.nearest(queries[0])
    assert one.keys.shape == (1, 1) and one.similarities.shape == (1, 1)
    assert one.keys[0, 0] == KEYS[int(np.argmax(ref[0]))]
    batch = buf.nearest(queries, k=5)
    assert batch.keys.shape == (9, 5)
    for b in range(9):
        expect = np.sort(ref[b])[::-1][:5]
        np.testing.assert_allclose(batch.similarities[b], expect, atol=1e-5)
        rows = [KEYS.index(k) for k in batch.keys[b]]
        np.testing.assert_allclose(ref[b, rows], batch.similarities[b], atol=1e-5)  # the keys carry those scores
    assert (np.diff(batch.similarities, axis=1) <= 1e-7).all()


def test_annotations_of_neighbours_match_store(filled):
    root, feats = filled
    buf = MemoryBuffer.open(root)
    res = buf.nearest(feats[[3, 7, 150]], k=2)
    assert res.keys[:, 0].tolist() == [KEYS[3], KEYS[7], KEYS[150]]  # a stored vector finds itself
    with open_store(root) as st:
        ref = st.lookup(res.keys.reshape(-1).tolist(), columns=["strategy_embedding", "command_onehot", "command_index"])
    np.testing.assert_array_equal(res.annotations["strategy_embedding"].reshape(-1, DIM), ref["strategy_embedding"])
    np.testing.assert_array_equal(res.annotations["command_index"].reshape(-1, 4), ref["command_index"])
    assert res.annotations["strategy_embedding"].shape == (3, 2, DIM)
    k = KEYS[150]
    assert res.annotations["strategy_text"][2, 0] == f"Drive carefully near {k}."
    np.testing.assert_array_equal(res.annotations["strategy_embedding"][2, 0], expected_embedding(k, DIM))
    np.testing.assert_array_equal(res.annotations["command_onehot"][2, 0], onehot(expected_choices(k)))
    # an invalid annotation stays searchable and says so
    assert not res.annotations["strategy_valid"][1, 0] and res.annotations["strategy_text"][1, 0] is None


def test_chunked_search_equals_one_block():
    rng = np.random.default_rng(3)
    m = normalise_rows(rng.standard_normal((5000, 16)), "m")
    q = normalise_rows(rng.standard_normal((6, 16)))
    for k in (1, 4, 5000):
        rows_a, sc_a = exact_topk(m, q, k)
        rows_b, sc_b = exact_topk(m, q, k, block_bytes=6 * 4 * 333)  # ~333-row chunks
        np.testing.assert_allclose(sc_a, sc_b, atol=1e-6)
        np.testing.assert_allclose(np.take_along_axis(q @ m.T, rows_b, 1), sc_b, atol=1e-6)
    assert exact_topk(m, q, 9999)[0].shape == (6, 5000)  # k beyond N gives N


def test_ties_and_k_beyond_size(tmp_path):
    StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r").write(make_table(["a", "b", "c"], DIM))
    v = np.array([[1, 0, 0], [2, 0, 0], [0, 1, 0]], dtype=np.float32)  # a and b point the same way
    add_features(tmp_path, ["a", "b", "c"], v)
    buf = MemoryBuffer.open(tmp_path)
    res = buf.nearest(np.array([3, 0, 0], dtype=np.float32), k=2)
    assert sorted(res.keys[0].tolist()) == ["a", "b"]
    np.testing.assert_allclose(res.similarities[0], [1, 1], atol=1e-6)
    assert buf.nearest(np.ones(3, np.float32), k=10).keys.shape == (1, 3)


def test_bad_queries_and_features(filled, tmp_path):
    root, feats = filled
    buf = MemoryBuffer.open(root)
    with pytest.raises(FeatureDimError, match=r"\(12,\) or \(B, 12\).*\(5,\)"):
        buf.nearest(np.ones(5, np.float32))
    with pytest.raises(ValueError, match=r"query row\(s\) \[1\] are zero"):
        buf.nearest(np.stack([feats[0], np.zeros(F, np.float32)]))
    with pytest.raises(ValueError, match="k must be"):
        buf.nearest(feats[0], k=0)
    before = (root / "features" / "default" / "manifest.json").read_text()
    with pytest.raises(FeatureDimError, match="stores 12-d vectors"):
        add_features(root, ["x"], np.ones((1, 13), np.float32))
    assert (root / "features" / "default" / "manifest.json").read_text() == before
    StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r").write(make_table(["x", "y"], DIM))
    with pytest.raises(ValueError, match=r"all-zero feature rows at \[1\] \(keys \['y'\]\)"):
        add_features(tmp_path, ["x", "y"], np.array([[1, 0], [0, 0]], np.float32))
    with pytest.raises(ValueError, match="NaN"):
        add_features(tmp_path, ["x"], np.array([[np.nan, 1]], np.float32))
    with pytest.raises(ValueError, match="duplicate key 'x'"):
        add_features(tmp_path, ["x", "x"], np.ones((2, 2), np.float32))
    with pytest.raises(ValueError, match="2 keys but 3"):
        add_features(tmp_path, ["x", "y"], np.ones((3, 2), np.float32))
    with pytest.raises(FeatureDimError, match="2-D"):
        add_features(tmp_path, ["x"], np.ones(2, np.float32))
    with pytest.raises(ValueError, match="feature_set must match"):
        add_features(tmp_path, ["x"], np.ones((1, 2), np.float32), feature_set="../escape")
    with pytest.raises(FileNotFoundError, match="no feature set 'other'"):
        MemoryBuffer.open(tmp_path, feature_set="other")
    with pytest.raises(ValueError, match="index must be one of"):
        MemoryBuffer.open(root, index="annoy")
    assert not (tmp_path / "features" / "default" / "manifest.json").exists()  # nothing was written


def test_readding_a_key_replaces_it(tmp_path):
    StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r").write(make_table(["a", "b"], DIM))
    add_features(tmp_path, ["a", "b"], np.array([[1, 0], [0, 1]], np.float32), feature_set="bev")
    add_features(tmp_path, ["a"], np.array([[0, 1]], np.float32), feature_set="bev")
    keys, feats = load_features(tmp_path, "bev")
    assert keys.tolist() == ["b", "a"] and feats.tolist() == [[0, 1], [0, 1]]


def test_features_without_annotations_are_left_out(tmp_path):
    StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r").write(make_table(["a", "b"], DIM))
    add_features(tmp_path, ["a", "ghost", "b"], np.array([[1, 0], [1, 0.01], [0, 1]], np.float32))
    with pytest.warns(UserWarning, match="1 of 3 feature keys have no annotation"):
        buf = MemoryBuffer.open(tmp_path)
    assert buf.unannotated == ["ghost"] and len(buf) == 2
    assert buf.nearest(np.array([1, 0.01], np.float32)).keys[0, 0] == "a"


def _add_many(root: str, worker: int) -> None:
    for j in range(5):
        add_features(root, [f"w{worker}-{j}"], np.full((1, 4), worker + 1.0 + j, np.float32), feature_set="conc")


def test_concurrent_writers_lose_nothing(tmp_path):
    procs = [mp.get_context("fork").Process(target=_add_many, args=(str(tmp_path), w)) for w in range(3)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    keys, _ = load_features(tmp_path, "conc")
    assert sorted(keys.tolist()) == sorted(f"w{w}-{j}" for w in range(3) for j in range(5))


def test_exact_recall_is_one(filled):
    assert MemoryBuffer.open(filled[0]).recall(sample=50, k=3) == 1.0


@pytest.mark.parametrize("index", ["faiss-flat", "faiss-hnsw", "faiss-ivf"])
def test_faiss_indexes(filled, index):
    pytest.importorskip("faiss")
    root, feats = filled
    exact = MemoryBuffer.open(root)
    approx = MemoryBuffer.open(root, index=index, nlist=8, nprobe=8)
    q = clustered(20, F, seed=4)
    a, e = approx.nearest(q, k=3), exact.nearest(q, k=3)
    if index in ("faiss-flat", "faiss-ivf"):  # flat is exact; IVF probing every list is too
        np.testing.assert_allclose(a.similarities, e.similarities, atol=1e-5)
    assert approx.recall(sample=100, k=1) >= 0.9
    assert a.annotations["strategy_embedding"].shape == (20, 3, DIM)


def test_part_that_disagrees_with_its_manifest(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    part = add_features(tmp_path, ["a"], np.ones((1, 2), np.float32))
    pq.write_table(pa.table({"key": ["a"], "features": pa.FixedSizeListArray.from_arrays(pa.array([1.0, 2.0, 3.0], pa.float32()), 3)}), part)
    with pytest.raises(FeatureDimError, match=rf"{part.name}: holds features of type .*3.*manifest says 2-d"):
        load_features(tmp_path)
    part.write_bytes(b"not parquet")
    with pytest.raises(ValueError, match=rf"{part.name}: unreadable feature part"):
        load_features(tmp_path)
