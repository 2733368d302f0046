"""Embedding sidecars (store.sidecar): written with every shard and by compaction, used by lookups,
and never trusted when missing, truncated, replaced or stray: lookups then decode Parquet, same answers."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import numpy as np
import pytest
from store_rows import ENCODER, expected_embedding, make_table

from store import StoreWriter, compact, open_store
from store.manifest import read_manifest

DIM = 8
TESTS = Path(__file__).resolve().parents[1] / "fixtures"  # the helpers (store_rows.py) its subprocesses import
KEYS = [f"k{i:04d}" for i in range(300)]
INVALID = ["k0003", "k0150"]
FIELDS = ("strategy_embedding", "command_onehot", "strategy_valid", "present")


def expected(keys: list[str]) -> np.ndarray:
    return np.stack([np.zeros(DIM, np.float32) if k in INVALID else expected_embedding(k, DIM) for k in keys])


@pytest.fixture
def root(tmp_path) -> Path:
    root = tmp_path / "store"
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1", rows_per_row_group=64)
    w.write(make_table(KEYS[:200], DIM, invalid=INVALID))
    w.write(make_table(KEYS[200:], DIM))
    return root


def lookup_all(root: Path) -> dict[str, np.ndarray]:
    st = open_store(root)
    got = st.lookup(KEYS + ["absent"], columns=list(FIELDS[:-1]), missing="mask")
    st.close()
    return got


def test_each_shard_gets_a_sidecar_holding_the_stored_vectors(root):
    entries = read_manifest(root).shards
    assert len(entries) == 2
    for entry, keys in zip(entries, (KEYS[:200], KEYS[200:])):
        side = entry["sidecar"]
        raw = np.fromfile(root / side["file"], dtype="<f4")
        assert side["size"] == raw.nbytes == len(keys) * DIM * 4
        np.testing.assert_array_equal(raw.reshape(len(keys), DIM), expected(keys))  # null vectors as zeros
    st = open_store(root)
    assert st.skipped == [] and all(s.sidecar is not None for s in st.shards)
    np.testing.assert_array_equal(st.lookup(KEYS)["strategy_embedding"], expected(KEYS))


def _damage(path: Path, how: str) -> None:
    if how == "missing":
        path.unlink()
    elif how == "truncated":
        os.truncate(path, path.stat().st_size - 4)
    elif how == "foreign":  # same size, other bytes: only the sampled-rows digest can tell
        path.write_bytes(np.random.default_rng(0).standard_normal(path.stat().st_size // 4).astype("<f4").tobytes())
    elif how == "longer":
        with open(path, "ab") as fh:
            fh.write(b"\0" * 4 * DIM)


@pytest.mark.parametrize("how", ["missing", "truncated", "foreign", "longer"])
def test_a_bad_sidecar_falls_back_to_parquet_with_identical_answers(root, how):
    want = lookup_all(root)
    side = root / read_manifest(root).shards[0]["sidecar"]["file"]
    _damage(side, how)
    with pytest.warns(UserWarning, match=side.name):
        st = open_store(root)
    assert len(st.skipped) == 1 and side.name in st.skipped[0] and "decode" in st.skipped[0]
    assert st.shards[0].sidecar is None and st.shards[1].sidecar is not None
    got = st.lookup(KEYS + ["absent"], columns=list(FIELDS[:-1]), missing="mask")
    for c in FIELDS:
        np.testing.assert_array_equal(got[c], want[c])
    assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == len(KEYS)  # SQL never used it


def test_a_manifest_record_that_disagrees_is_not_trusted(root):
    want = lookup_all(root)
    doc = json.loads((root / "manifest.json").read_text())
    doc["shards"][1]["sidecar"]["shape"] = [5, DIM]
    doc["shards"][0]["sidecar"] = "not a record"
    (root / "manifest.json").write_text(json.dumps(doc))
    with pytest.warns(UserWarning):
        st = open_store(root)
    assert len(st.skipped) == 2 and all(s.sidecar is None for s in st.shards)
    np.testing.assert_array_equal(st.lookup(KEYS + ["absent"], missing="mask")["strategy_embedding"],
                                  want["strategy_embedding"])


def test_a_sidecar_that_vanishes_after_open_falls_back_while_loading(root):
    want = lookup_all(root)
    st = open_store(root)
    (root / read_manifest(root).shards[1]["sidecar"]["file"]).unlink()
    with pytest.warns(UserWarning, match="decoded"):
        got = st.lookup(KEYS + ["absent"], missing="mask")
    np.testing.assert_array_equal(got["strategy_embedding"], want["strategy_embedding"])
    assert len(st.skipped) == 1


def test_stray_and_foreign_sidecar_files_are_ignored(root):
    want = lookup_all(root)
    (root / "shards" / "part-r1-000009.emb.f32").write_bytes(b"junk")  # no shard, not listed
    (root / "shards" / "part-zz-000000.emb.f32").write_bytes(os.urandom(4 * DIM * 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        st = open_store(root)
        got = st.lookup(KEYS + ["absent"], columns=list(FIELDS[:-1]), missing="mask")
    assert st.skipped == []
    for c in FIELDS:
        np.testing.assert_array_equal(got[c], want[c])
    # a writer whose next chunk name has a stray sidecar replaces it with its own
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="zz")
    assert w.write(make_table(["new0", "new1", "new2"], DIM)) == "shards/part-zz-000000.parquet"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        np.testing.assert_array_equal(open_store(root).lookup(["new2"])["strategy_embedding"], expected(["new2"]))


def test_compaction_writes_sidecars_for_its_shards_and_removes_the_old_ones(root):
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r2")
    w.write(make_table(KEYS[10:20], DIM, salt="new"))  # newer answers shadow 10 rows
    want = lookup_all(root)
    np.testing.assert_array_equal(want["strategy_embedding"][10:20], np.stack([expected_embedding(k, DIM, "new")
                                                                                for k in KEYS[10:20]]))
    old = [e["sidecar"]["file"] for e in read_manifest(root).shards]
    report = compact(root, rows_per_row_group=256)
    assert report["dropped_rows"] == 10
    entries = read_manifest(root).shards
    assert all("sidecar" in e for e in entries) and any(e["run_id"] == "compact" for e in entries)
    listed = {e["sidecar"]["file"] for e in entries}
    assert not any((root / f).exists() for f in old if f not in listed)
    for e in entries:
        assert (root / e["sidecar"]["file"]).stat().st_size == e["rows"] * DIM * 4
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        st = open_store(root)
        got = st.lookup(KEYS + ["absent"], columns=list(FIELDS[:-1]), missing="mask")
    assert st.skipped == [] and all(s.sidecar is not None for s in st.shards)
    for c in FIELDS:
        np.testing.assert_array_equal(got[c], want[c])


_KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, sys.argv[2])
    import store.writer
    from store import StoreWriter
    from store_rows import ENCODER, make_table
    real = store.writer.write_sidecar
    def write_then_die(*args, **kw):  # a real SIGKILL after the sidecar is published, before the manifest
        record = real(*args, **kw)
        os.kill(os.getpid(), signal.SIGKILL)
    store.writer.write_sidecar = write_then_die
    w = StoreWriter(sys.argv[1], embedding_dim=8, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(["dead0", "dead1"], 8))
""")


@pytest.mark.crash  # the writer SIGKILLs itself (no fixture can tell)
def test_sigkill_between_sidecar_and_manifest_leaves_a_readable_store(root):
    want = lookup_all(root)
    before = read_manifest(root).shards
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(root), str(TESTS)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    names = sorted(os.listdir(root / "shards"))
    assert "part-r1-000002.parquet" in names and "part-r1-000002.emb.f32" in names  # whole, but never listed
    assert read_manifest(root).shards == before
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        st = open_store(root)
        got = st.lookup(KEYS + ["dead0"], columns=list(FIELDS[:-1]), missing="mask")
    assert st.skipped == [] and not got["present"][-1]
    for c in FIELDS:
        np.testing.assert_array_equal(got[c][:-1], want[c][:-1])
    # a rerun of the run never reuses the dead chunk's names
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    assert w.write(make_table(["dead0"], DIM)) == "shards/part-r1-000003.parquet"
    np.testing.assert_array_equal(open_store(root).lookup(["dead0"])["strategy_embedding"], expected(["dead0"]))
