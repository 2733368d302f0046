"""open_store / Store on real stores: DuckDB views, numpy lookups, coverage, read-only, fork safety."""
from __future__ import annotations

import multiprocessing as mp
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from store_rows import ENCODER, expected_choices, expected_embedding, make_table, set_fields

import store.keyindex as keyindex
from schemas import CATEGORIES, OPTIONS, choice_indices, onehot
from store import AnnotationSetError, MissingKeysError, StoreError, StoreWriter, open_store

DIM = 12
KEYS = [f"tok{i:04d}" for i in range(60)]
INVALID = ["tok0002", "tok0033"]
SID = set_fields()["annotation_set"]
SID2 = set_fields(model_id="other/model", command_mode="constrained")["annotation_set"]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("store")
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS[:30], DIM, invalid=INVALID))
    # a shard holding two annotation sets, and non-ASCII keys
    w.write(pa.concat_tables([make_table(KEYS[30:] + ["straße/ß_1"], DIM, invalid=INVALID),
                              make_table(KEYS[:10], DIM, salt="m2", model_id="other/model", command_mode="constrained")]))
    return root


def folder_state(root: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_views_type_the_arrays_and_answer_sql(root):
    st = open_store(root)
    types = {r["column_name"]: r["column_type"] for r in st.sql("DESCRIBE annotations").to_pylist()}
    assert types["strategy_embedding"] == f"FLOAT[{DIM}]" and types["command_onehot"] == "TINYINT[12]"
    sims = st.sql("SELECT a.key, array_cosine_similarity(a.strategy_embedding, b.strategy_embedding) AS s "
                  "FROM annotations a, annotations b WHERE a.annotation_set = $s AND b.annotation_set = $s "
                  "AND b.key = $k AND a.key IN ('tok0001', 'tok0040') ORDER BY a.key", {"s": SID, "k": "tok0001"})
    want = [1.0, float(expected_embedding("tok0040", DIM) @ expected_embedding("tok0001", DIM))]
    np.testing.assert_allclose(sims["s"].to_numpy(), want, rtol=1e-5)
    t = st.sql("SELECT annotation_set, count(*) AS n FROM annotations GROUP BY 1")
    counts = dict(zip(t["annotation_set"].to_pylist(), t["n"].to_pylist()))
    assert counts == {SID: 61, SID2: 10}
    assert "shadowed" in st.sql("SELECT * FROM annotations_all LIMIT 0").column_names
    assert st.sql("SELECT key FROM annotations WHERE key = ?", ["straße/ß_1"])["key"].to_pylist() == ["straße/ß_1"]
    with pytest.raises(StoreError, match="query failed"):
        st.sql("SELECT nope FROM annotations")


def test_lookup_returns_the_stored_arrays_in_key_order(root):
    st = open_store(root)
    ask = ["tok0040", "tok0002", "tok0001", "straße/ß_1", "tok0040"]
    got = st.lookup(ask, annotation_set=SID)
    assert got["strategy_embedding"].dtype == np.float32 and got["strategy_embedding"].shape == (5, DIM)
    assert got["command_onehot"].dtype == np.int8 and got["command_onehot"].shape == (5, 12)
    assert got["command_index"].shape == (5, 4)
    assert got["present"].all()
    for i, k in enumerate(ask):
        if k in INVALID:
            assert not got["strategy_valid"][i] and not got["command_valid"][i]
            assert not got["strategy_embedding"][i].any() and not got["command_onehot"][i].any()
            assert (got["command_index"][i] == -1).all()
            continue
        ch = expected_choices(k)
        np.testing.assert_array_equal(got["strategy_embedding"][i], expected_embedding(k, DIM))
        np.testing.assert_array_equal(got["command_onehot"][i], onehot(ch))
        assert tuple(got["command_index"][i]) == choice_indices(ch)
        assert [OPTIONS[c][j] for c, j in zip(CATEGORIES, got["command_index"][i])] == [ch[c] for c in CATEGORIES]
    other = st.lookup(["tok0001"], annotation_set=SID2[:6], columns=["strategy_embedding", "key"])
    np.testing.assert_array_equal(other["strategy_embedding"][0], expected_embedding("tok0001", DIM, "m2"))
    assert set(other) == {"strategy_embedding", "key", "present"} and list(other["key"]) == ["tok0001"]


def test_missing_keys_error_once_or_mask(root):
    st = open_store(root)
    ask = KEYS[:3] + [f"nope{i}" for i in range(7)]
    with pytest.raises(MissingKeysError) as err:
        st.lookup(ask, annotation_set=SID)
    msg = str(err.value)
    assert isinstance(err.value, KeyError)
    assert "7 of 10 keys" in msg and "'nope0'" in msg and "..." in msg and "other/model" in msg and "61 keys" in msg
    assert err.value.missing == ask[3:]
    got = st.lookup(ask, annotation_set=SID, missing="mask")
    assert got["present"].tolist() == [True] * 3 + [False] * 7
    assert not got["strategy_embedding"][3:].any() and (got["command_index"][3:] == -1).all()
    # a key longer than every stored key must not match a stored prefix of it
    assert not st.lookup(["tok00011111111111111111111"], annotation_set=SID, missing="mask")["present"][0]


def test_several_sets_need_a_choice(root):
    st = open_store(root)
    with pytest.raises(AnnotationSetError) as err:
        st.lookup(KEYS[:2])
    assert SID in str(err.value) and SID2 in str(err.value) and "constrained" in str(err.value)
    with pytest.raises(AnnotationSetError, match="not in store"):
        st.lookup(KEYS[:2], annotation_set="ffffffff")
    with pytest.raises(ValueError, match="cannot return"):
        st.lookup(KEYS[:2], annotation_set=SID, columns=["strategy_raw"])


def test_lookup_serves_strategy_text_of_the_chosen_row(root):
    st = open_store(root)
    got = st.lookup(["tok0040", "tok0002", "nope", "straße/ß_1", "tok0001"], annotation_set=SID, missing="mask",
                    columns=["strategy_text"])
    assert isinstance(got["strategy_text"], pa.LargeStringArray)
    assert got["strategy_text"].to_pylist() == ["Drive carefully near tok0040.", None, None,
                                                "Drive carefully near straße/ß_1.", "Drive carefully near tok0001."]
    other = st.lookup(["tok0001"], annotation_set=SID2, columns=["strategy_text"])  # the mixed shard's other set
    assert other["strategy_text"].to_pylist() == ["Drive carefully near tok0001m2."]


def test_coverage_and_annotation_sets(root):
    st = open_store(root)
    cov = st.coverage(KEYS[:20] + ["zzz"])
    assert cov == {SID: {"present": 20, "requested": 21, "stored": 61}, SID2: {"present": 10, "requested": 21, "stored": 10}}
    sets = {s["id"]: s for s in st.annotation_sets()}
    assert sets[SID2]["model_id"] == "other/model" and sets[SID2]["command_mode"] == "constrained"
    assert sets[SID]["rows"] == 61 and sets[SID]["shards"] == 2
    assert st.embedding_dim == DIM and st.encoder_id == ENCODER and len(st.manifest.shards) == 2


def test_reading_never_writes_into_the_store(root):
    before = folder_state(root)
    with open_store(root) as st:
        st.sql("SELECT count(*) FROM annotations_all")
        st.lookup(KEYS[:5], annotation_set=SID)
        st.coverage(KEYS)
    assert folder_state(root) == before


def test_stray_files_do_not_disturb_reads(root, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    shards = copy / "shards"
    (shards / ".tmp-0123-part-r1-000009.parquet.partial").write_bytes(b"PAR1 half a shard")
    (shards / "foreign.parquet").write_bytes(b"not parquet at all")
    (shards / "_meta.parquet").write_bytes(b"")
    (copy / "notes.txt").write_text("hello")
    st = open_store(copy)
    assert st.skipped == []
    assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == 71


def _child_query(st, q):
    q.put((st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py(),
           st.lookup(["tok0005"], annotation_set=SID)["strategy_embedding"][0].tolist()))


def test_store_used_after_fork_reopens_its_connection(root):
    st = open_store(root)
    assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == 71  # parent's connection is live
    st.lookup(["tok0001"], annotation_set=SID)  # and its arrays loaded
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child_query, args=(st, q))
    p.start()
    p.join(timeout=60)
    assert p.exitcode == 0, "child hung or failed using a store opened before fork"
    n, emb = q.get(timeout=5)
    assert n == 71 and np.allclose(emb, expected_embedding("tok0005", DIM))
    assert st._con_pid == os.getpid()


def test_only_exact_keys_match(root):
    """Keys that a fixed-width or hashed index could confuse with stored ones must stay absent."""
    st = open_store(root)
    ask = ["tok0040\x00", "tok004", "TOK0040", "tok0040 ", "tok0040" * 100, "straße/ß_1", b"tok0001", "strasse/ß_1"]
    got = st.lookup(ask, annotation_set=SID, missing="mask")
    assert got["present"].tolist() == [False, False, False, False, False, True, True, False]
    np.testing.assert_array_equal(got["strategy_embedding"][[5, 6]],
                                  np.stack([expected_embedding("straße/ß_1", DIM), expected_embedding("tok0001", DIM)]))
    assert not got["strategy_embedding"][[0, 1, 2, 3, 4, 7]].any()


def test_hash_collisions_never_return_a_wrong_row(root, monkeypatch):
    """A stand-in hash that sends every key to one slot: answers must stay exact."""
    monkeypatch.setattr(keyindex, "key_hashes", lambda keys: np.zeros(len(keys), dtype=np.int64))
    st = open_store(root)
    got = st.lookup(["tok0040", "nope", "tok0001", "tok0040\x00", "straße/ß_1"], annotation_set=SID, missing="mask")
    assert got["present"].tolist() == [True, False, True, False, True]
    np.testing.assert_array_equal(got["strategy_embedding"][[0, 2, 4]],
                                  np.stack([expected_embedding(k, DIM) for k in ("tok0040", "tok0001", "straße/ß_1")]))


def test_key_index_newest_wins_and_order(tmp_path):
    idx = keyindex.KeyIndex(["a", "b", "a", "c", "b"], order=np.array([5, 1, 3, 0, 2]))
    rows, present = idx.find(["a", "b", "c", "d"])
    assert rows[:3].tolist() == [0, 4, 3] and present.tolist() == [True, True, True, False]
    assert len(idx) == 3 and idx.shadowed == 2


def test_open_errors_name_the_path(tmp_path):
    with pytest.raises(StoreError, match="no such store"):
        open_store(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(StoreError, match="no manifest.json"):
        open_store(tmp_path / "empty")
