"""`realad embed`: a new store with the same rows embedded by another encoder, without the VLM.

Against the default encoder (same vectors as the source store, which that encoder made), against a
second encoder of another size (vectors recomputed by sentence-transformers directly), and a real
SIGKILL of a running `realad embed` subprocess followed by a rerun that completes the store with
every row exactly once."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from store_rows import make_rows, set_fields
from tiny_encoder import load_sentence_transformer, phrase
from typer.testing import CliRunner

from annotate.cli import app
from schemas import rows_to_table
from store import StoreWriter, open_store
from store.encoder import DEFAULT_ENCODER_ID, encoder_id_for, encoder_path
from store.manifest import read_manifest
from store.reembed import new_set_identity, reembed

runner = CliRunner()
SAME = ("key", "source", "image_path", "meta", "model_id", "backend", "command_mode", "strategy_prompt_id",
        "strategy_prompt_sha256", "command_prompt_id", "command_prompt_sha256", "strategy_text", "strategy_valid",
        "strategy_error", "direction", "lane", "speed", "emergency", "command_valid", "command_error",
        "command_onehot", "command_probs", "strategy_attempts", "command_attempts", "strategy_raw", "command_raw",
        "strategy_seeds", "command_seeds", "error", "run_id", "created_at")


def text_of(key: str) -> str:
    return phrase(int(key.split("-")[-1]))


def write_source(root: Path, keys, dim, encoder_id, encode, *, invalid=(), sets=(("vlm/a", "free"),)):
    """A store as annotate leaves it: each valid strategy embedded by ``encode`` (one shard per set)."""
    w = StoreWriter(root, embedding_dim=dim, encoder_id=encoder_id, run_id="annotate-1")
    for model_id, mode in sets:
        rows = make_rows(keys, dim, invalid=invalid, encoder_id=encoder_id, model_id=model_id, command_mode=mode)
        valid = [r for r in rows if r["strategy_valid"]]
        for r, v in zip(valid, encode([text_of(r["key"]) for r in valid])):
            r.update(strategy_text=text_of(r["key"]), strategy_raw=[text_of(r["key"])], strategy_embedding=v)
        w.write(rows_to_table(rows, dim, encoder_id))
    return root


def current(root) -> dict:
    with open_store(root) as st:
        return {(r["key"], r["model_id"], r["command_mode"]): r
                for r in st.sql("SELECT * FROM annotations").to_pylist()}


def test_default_encoder_gives_the_source_vectors(tmp_path):
    minilm = load_sentence_transformer(encoder_path("default"))
    keys = [f"tok-{i}" for i in range(30)]
    src = write_source(tmp_path / "src", keys, 384, DEFAULT_ENCODER_ID,
                       lambda t: minilm.encode(t, normalize_embeddings=True), invalid=["tok-4"])
    r = runner.invoke(app, ["embed", str(src), "--encoder", "default", "--out", str(tmp_path / "new"), "--quiet"])
    assert r.exit_code == 0, r.output
    old, new = current(src), current(tmp_path / "new")
    assert old.keys() == new.keys()
    for k, a in old.items():
        b = new[k]
        assert {c: a[c] for c in SAME} == {c: b[c] for c in SAME}  # the VLM's answers, untouched
        if a["strategy_embedding"] is None:
            assert b["strategy_embedding"] is None
        else:
            np.testing.assert_allclose(b["strategy_embedding"], a["strategy_embedding"], atol=2e-6)
        assert b["encoder_id"] == DEFAULT_ENCODER_ID and b["annotation_set"] != a["annotation_set"]
        assert b["annotation_set"] == new_set_identity(a, a["annotation_set"], DEFAULT_ENCODER_ID)["annotation_set"]


@pytest.mark.slow  # re-embeds two sets with a real (tiny) encoder, then checks every vector against it
def test_second_encoder_of_another_size(tmp_path, tiny_encoder_dir, tiny_encoder_st):
    keys = [f"tok-{i}" for i in range(40)]
    dim = 12  # the source's encoder (a stand-in id): what matters is that the new store is another size
    rng = np.random.default_rng(0)

    def fake(texts):
        v = rng.standard_normal((len(texts), dim)).astype(np.float32)
        return v / np.linalg.norm(v, axis=1, keepdims=True)

    src = write_source(tmp_path / "src", keys, dim, "test/encoder-12", fake, invalid=["tok-3", "tok-9"],
                       sets=(("vlm/a", "free"), ("vlm/a", "constrained")))
    out = tmp_path / "new"
    r = runner.invoke(app, ["embed", str(src), "--encoder", str(tiny_encoder_dir), "--out", str(out), "--quiet",
                            "--rows-per-shard", "16", "--batch-size", "8", "--json"])
    assert r.exit_code == 0, r.output
    summary = json.loads(r.stdout)
    enc_id = encoder_id_for(str(tiny_encoder_dir))
    assert summary["rows_written"] == 80 and summary["texts_embedded"] == 76 and summary["embedding_dim"] == 32
    st = open_store(out)
    assert st.encoder_id == enc_id and st.embedding_dim == 32
    old, new = current(src), current(out)
    assert old.keys() == new.keys()
    for k, b in new.items():
        if b["strategy_valid"]:
            want = tiny_encoder_st.encode([text_of(k[0])], normalize_embeddings=True)[0]
            np.testing.assert_allclose(b["strategy_embedding"], want, atol=1e-5)
        else:
            assert b["strategy_embedding"] is None
    # provenance: the run record, shown by stats and show
    origins = {s["id"]: s["embedded_from"] for s in st.annotation_sets()}
    src_sets = {set_fields(model_id="vlm/a", command_mode=m, encoder_id="test/encoder-12")["annotation_set"]
                for m in ("free", "constrained")}
    assert {o["annotation_set"] for o in origins.values()} == src_sets
    assert all(o["store"] == str(src.resolve()) and o["status"] == "finished" for o in origins.values())
    r = runner.invoke(app, ["stats", str(out)])
    assert r.exit_code == 0 and f"32-d by {enc_id}" in r.stdout
    assert r.stdout.count(f"embeddings re-made by `realad embed` run {summary['run_id']}: from store {src.resolve()}") == 2
    r = runner.invoke(app, ["show", str(out), "tok-1"])
    assert r.exit_code == 0 and r.stdout.count("embeddings re-made by `realad embed`") == 2
    r = runner.invoke(app, ["stats", str(out), "--json"])
    assert all(a["embedded_from"]["source_encoder_id"] == "test/encoder-12" for a in json.loads(r.stdout)["annotation_sets"])
    # a rerun finds nothing to do; one set only by predicate; refusals are one line, exit 2
    again = reembed(src, out, str(tiny_encoder_dir), progress=False)
    assert again.rows_written == 0 and again.skipped_done == 80
    one = reembed(src, tmp_path / "one", str(tiny_encoder_dir), annotation_set="command_mode = 'constrained'", progress=False)
    assert one.rows_written == 40 and len(open_store(tmp_path / "one").annotation_sets()) == 1
    for argv, msg in ((["--encoder", "default", "--out", str(out)], "holds embeddings by"),
                      (["--encoder", str(tiny_encoder_dir), "--out", str(src)], "is the source store itself"),
                      (["--encoder", str(tmp_path / "nope"), "--out", str(tmp_path / "x")], "not a local folder"),
                      (["--encoder", str(tiny_encoder_dir), "--out", str(tiny_encoder_dir)], "exists and is not a store"),
                      (["--encoder", str(tiny_encoder_dir), "--out", str(tmp_path / "x"), "--annotation-set", "backend = 'hf'"],
                       "matches 2 annotation sets")):
        r = runner.invoke(app, ["embed", str(src), *argv, "--quiet"])
        assert r.exit_code == 2 and r.stderr.startswith("error: ") and msg in r.stderr, (argv, r.output)
    assert not (tmp_path / "x").exists()


def test_sigkill_mid_run_then_rerun_completes_every_row_once(tmp_path, tiny_encoder_dir, tiny_encoder_st, sigkill):
    keys = [f"tok-{i}" for i in range(1200)]
    dim = 8

    def ones(texts):
        return np.tile(np.eye(dim, dtype=np.float32)[:1], (len(texts), 1))

    src = write_source(tmp_path / "src", keys, dim, "test/encoder-8", ones, invalid=["tok-7"])
    out = tmp_path / "new"
    argv = [sys.executable, "-m", "annotate.cli", "embed", str(src), "--encoder", str(tiny_encoder_dir), "--out", str(out),
            "--rows-per-shard", "20", "--quiet"]
    env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1")
    proc = subprocess.Popen(argv, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            m = read_manifest(out) if (out / "manifest.json").exists() else None
            if m is not None and len(m.shards) >= 3:
                break
            time.sleep(0.005)
        sigkill(proc.pid)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stderr.close()
    listed = len(read_manifest(out).shards)
    assert proc.returncode == -signal.SIGKILL and 3 <= listed < 60, (proc.returncode, listed)
    with open_store(out) as st:
        assert st.sql("SELECT count(*) AS n FROM annotations_all")["n"][0].as_py() == 20 * listed
    records = sorted((out / "runs").glob("*.json"))
    assert [json.loads(p.read_text())["status"] for p in records] == ["running"]  # the killed run is visible
    r = subprocess.run(argv, check=False, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert f"already stored {20 * listed}, written now {1200 - 20 * listed}" in r.stdout
    with open_store(out) as st:
        t = st.sql("SELECT key, count(*) AS n FROM annotations_all GROUP BY key")
        assert t.num_rows == 1200 and set(t.column("n").to_pylist()) == {1}  # every row exactly once
        sample = ["tok-0", "tok-599", "tok-1199"]
        got = st.lookup(sample)
        want = tiny_encoder_st.encode([text_of(k) for k in sample], normalize_embeddings=True)
        np.testing.assert_allclose(got["strategy_embedding"], want, atol=1e-5)
        origin = st.annotation_sets()[0]["embedded_from"]
        assert origin["status"] == "finished" and origin["annotation_set"] == set_fields(
            model_id="vlm/a", encoder_id="test/encoder-8")["annotation_set"]
