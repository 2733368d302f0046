"""``embed(text)`` in SQL and ``Store.search`` / ``realad search``, against a brute-force cosine over the
stored vectors; the encoder is the store's own (found through its run records), loaded only when used,
and refused with one clear line when it is not available.

The store's embeddings are made here by a tiny offline encoder (tests/fixtures/tiny_encoder.py) loaded with
sentence-transformers directly, not through the project's code, so the oracle is independent."""
from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pytest
from store_rows import expected_choices, make_rows
from tiny_encoder import build_tiny_encoder, phrase
from typer.testing import CliRunner

from annotate.cli import app
from schemas import rows_to_table
from store import StoreWriter, open_store
from store.encoder import encoder_id_for
from store.errors import EncoderUnavailableError

runner = CliRunner()
KEYS = [f"frame{i:03d}" for i in range(48)]
INVALID = ["frame007", "frame030"]
QUERY = "a pedestrian crosses in front"


def texts_for(keys):
    return {k: phrase(i, 7) for i, k in enumerate(keys)}


@pytest.fixture(scope="module")
def store_path(tmp_path_factory, tiny_encoder_dir, tiny_encoder_st):
    """A store as `realad annotate --encoder tiny-encoder` leaves it: rows embedded by that encoder and
    a run record naming the encoder's folder (annotate writes ``encoder.describe()`` there)."""
    root = tmp_path_factory.mktemp("store")
    enc_id = encoder_id_for(str(tiny_encoder_dir))
    dim = tiny_encoder_st.get_embedding_dimension()
    texts = texts_for(KEYS)
    rows = make_rows(KEYS, dim, invalid=INVALID, encoder_id=enc_id)
    valid = [r for r in rows if r["key"] not in INVALID]
    vecs = tiny_encoder_st.encode([texts[r["key"]] for r in valid], normalize_embeddings=True)
    for r, v in zip(valid, vecs):
        r.update(strategy_text=texts[r["key"]], strategy_raw=[texts[r["key"]]], strategy_embedding=v)
    StoreWriter(root, embedding_dim=dim, encoder_id=enc_id, run_id="r1").write(rows_to_table(rows, dim, enc_id))
    (root / "runs").mkdir()
    (root / "runs" / "r1.json").write_text(json.dumps(
        {"status": "finished", "encoder": {"id": enc_id, "dim": dim, "path": str(tiny_encoder_dir)}}))
    return root


def brute_force(store_path, tiny_encoder_st, text, k, where="TRUE"):
    """Top-k (key, cosine) by numpy over the vectors as stored, read through plain SQL."""
    with open_store(store_path) as st:
        t = st.sql(f"SELECT key, strategy_embedding FROM annotations WHERE strategy_embedding IS NOT NULL AND ({where})")
    keys = t.column("key").to_pylist()
    m = np.stack([np.asarray(v, dtype=np.float32) for v in t.column("strategy_embedding").to_pylist()])
    q = tiny_encoder_st.encode([text], normalize_embeddings=True)[0]
    cos = (m @ q) / (np.linalg.norm(m, axis=1) * np.linalg.norm(q))
    order = np.argsort(-cos, kind="stable")[:k]
    return [keys[i] for i in order], cos[order]


def test_embed_in_sql_orders_like_brute_force(store_path, tiny_encoder_st):
    want_keys, want_cos = brute_force(store_path, tiny_encoder_st, QUERY, 5)
    assert len(set(np.round(want_cos, 5))) == 5  # distinct scores: the order is well defined
    with open_store(store_path) as st:
        assert st.encoder._encoder is None
        st.sql("SELECT count(*) FROM annotations")
        assert st.encoder._encoder is None  # a query without embed() loads nothing
        got = st.sql("SELECT key, strategy_text, array_cosine_similarity(strategy_embedding, embed($q)) AS sim "
                     "FROM annotations ORDER BY sim DESC NULLS LAST LIMIT 5", {"q": QUERY})
        assert st.encoder._encoder is not None
    assert got.column("key").to_pylist() == want_keys
    np.testing.assert_allclose(got.column("sim").to_numpy(), want_cos, rtol=1e-5, atol=1e-6)


def test_embed_over_a_column_gives_the_stored_vectors(store_path, tiny_encoder_st):
    """embed(strategy_text) over every row reproduces what the encoder stored; NULL text gives NULL."""
    with open_store(store_path) as st:
        t = st.sql("SELECT key, strategy_embedding AS stored, embed(strategy_text) AS again FROM annotations ORDER BY key")
    stored, again = t.column("stored").to_pylist(), t.column("again").to_pylist()
    for key, a, b in zip(t.column("key").to_pylist(), stored, again):
        if key in INVALID:
            assert a is None and b is None
        else:
            np.testing.assert_allclose(b, a, atol=1e-5)


def test_search_is_the_brute_force_top_k_with_commands(store_path, tiny_encoder_st):
    want_keys, want_cos = brute_force(store_path, tiny_encoder_st, QUERY, 4)
    with open_store(store_path) as st:
        hits = st.search(QUERY, 4)
        assert hits.column("key").to_pylist() == want_keys
        np.testing.assert_allclose(hits.column("similarity").to_numpy(), want_cos, rtol=1e-5, atol=1e-6)
        assert hits.column("rank").to_pylist() == [1, 2, 3, 4]
        texts = texts_for(KEYS)
        for row in hits.to_pylist():
            assert row["strategy_text"] == texts[row["key"]]
            assert {c: row[c] for c in ("direction", "lane", "speed", "emergency")} == expected_choices(row["key"])
        # k larger than the store: every row with an embedding, best first; invalid rows never appear
        everything = st.search(QUERY, 1000)
        assert everything.num_rows == len(KEYS) - len(INVALID)
        assert not set(everything.column("key").to_pylist()) & set(INVALID)
        assert (np.diff(everything.column("similarity").to_numpy()) <= 1e-7).all()
        # where= narrows the search like SQL does
        where = "direction = 'LEFT_TURN'"
        w_keys, _ = brute_force(store_path, tiny_encoder_st, QUERY, 3, where)
        narrowed = st.search(QUERY, 3, where=where)
        assert narrowed.column("key").to_pylist() == w_keys
        assert set(narrowed.column("direction").to_pylist()) == {"LEFT_TURN"}
        with pytest.raises(ValueError):
            st.search("", 3)
        with pytest.raises(ValueError):
            st.search(QUERY, 0)


def test_realad_search_lists_k_frames_best_first(store_path, tiny_encoder_st):
    want_keys, _ = brute_force(store_path, tiny_encoder_st, QUERY, 3)
    r = runner.invoke(app, ["search", str(store_path), QUERY, "-k", "3"])
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    assert lines[0].split() == ["rank", "key", "similarity", "direction", "lane", "speed", "emergency", "command_valid"]
    assert [ln.split()[1] for ln in lines[2:8:2]] == want_keys and lines[-1] == "(3 rows)"
    texts = texts_for(KEYS)
    assert [ln.strip() for ln in lines[3:9:2]] == [texts[k] for k in want_keys]  # each strategy whole, under its row
    r = runner.invoke(app, ["search", str(store_path), QUERY, "-k", "2", "--json"])
    assert r.exit_code == 0, r.output
    got = [json.loads(ln) for ln in r.stdout.splitlines()]
    assert [g["key"] for g in got] == want_keys[:2] and got[0]["similarity"] >= got[1]["similarity"]
    sql = f"SELECT key FROM annotations ORDER BY array_cosine_similarity(strategy_embedding, embed('{QUERY}')) DESC LIMIT 3"
    r = runner.invoke(app, ["query", str(store_path), sql, "--format", "csv"])
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[1:] == want_keys


def test_an_encoder_not_available_is_refused_in_one_line(store_path, tmp_path, tiny_encoder_dir):
    # the folder the run record names is gone (e.g. another machine): nothing else has that id
    moved = tmp_path / "store"
    import shutil

    shutil.copytree(store_path, moved)
    rec = json.loads((moved / "runs" / "r1.json").read_text())
    rec["encoder"]["path"] = str(tmp_path / "gone")
    (moved / "runs" / "r1.json").write_text(json.dumps(rec))
    with open_store(moved) as st:
        assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == len(KEYS)  # plain SQL still works
        with pytest.raises(EncoderUnavailableError, match="is not available locally"):
            st.sql(f"SELECT embed('{QUERY}')")
        with pytest.raises(EncoderUnavailableError):
            st.search(QUERY, 3)
    for argv in (["search", str(moved), QUERY], ["query", str(moved), "SELECT embed('x') AS v"]):
        r = runner.invoke(app, argv)
        assert r.exit_code == 2 and r.stderr.startswith("error: the text encoder of store")
        assert len(r.stderr.strip().splitlines()) == 1 and "--encoder FOLDER" in r.stderr
    # naming the folder works; naming another encoder (another id) is refused
    r = runner.invoke(app, ["search", str(moved), QUERY, "-k", "1", "--encoder", str(tiny_encoder_dir)])
    assert r.exit_code == 0, r.output
    other = build_tiny_encoder(tmp_path / "other-encoder", hidden=16)
    r = runner.invoke(app, ["search", str(moved), QUERY, "--encoder", str(other)])
    assert r.exit_code == 2 and "its embeddings were made by" in r.stderr


def test_embed_works_on_a_confined_connection(store_path):
    """The query connection is confined to the store's shards; embed() is a UDF and still works."""
    from store.confine import confine

    def external(con):
        return con.sql("SELECT current_setting('enable_external_access') AS v").fetchall()[0][0] not in (False, "false")

    with open_store(store_path) as st:
        con = st.connection()
        if external(con):  # a reader that does not confine its connection yet: confine it as store.confine does
            confine(con, [str(s.path) for s in st.shards])
        assert not external(con)
        v = st.sql("SELECT embed('keep the lane') AS v").column("v")[0].as_py()
    assert len(v) == st.embedding_dim and abs(np.linalg.norm(v) - 1) < 1e-5
    assert isinstance(pa.array([v]), pa.Array)
