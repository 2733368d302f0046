"""StoreWriter, pending and compact on real Parquet + DuckDB, with real concurrent and killed processes."""
from __future__ import annotations

import datetime as dt
import os
import random
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_rows import ENCODER, expected_embedding, make_rows, make_table, set_fields

import store.compaction as store_compact
from schemas import META_SCHEMA_VERSION, SCHEMA_VERSION, rows_to_table
from store import StoreMismatchError, StoreWriter, compact, open_store, pending
from store.manifest import read_manifest

DIM = 8
TESTS = Path(__file__).resolve().parents[1] / "fixtures"  # the helpers (store_rows.py) its subprocesses import
T0 = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)


def keys(a: int, b: int, prefix: str = "k") -> list[str]:
    return [f"{prefix}{i:05d}" for i in range(a, b)]


def writer(root, run_id="r1", **kw) -> StoreWriter:
    return StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id=run_id, **kw)


def folder_state(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_write_commits_whole_shard_with_manifest_entry(tmp_path):
    root = tmp_path / "new" / "store"  # created on first write
    w = writer(root, rows_per_row_group=100)
    name = w.write(make_table(keys(0, 250), DIM))
    assert name == "shards/part-r1-000000.parquet"
    m = read_manifest(root)
    assert (m.embedding_dim, m.encoder_id, m.schema_version) == (DIM, ENCODER, SCHEMA_VERSION)
    (entry,) = m.shards
    path = root / name
    assert entry["rows"] == 250 and entry["run_id"] == "r1" and entry["chunk"] == 0
    assert entry["size"] == path.stat().st_size
    sid = set_fields()["annotation_set"]
    assert entry["sets"] == {sid: 250} and m.annotation_sets[sid]["model_id"] == "test/model"
    pf = pq.ParquetFile(path)
    assert pf.num_row_groups == 3
    assert pf.schema_arrow.metadata[META_SCHEMA_VERSION] == str(SCHEMA_VERSION).encode()
    cols = {pf.metadata.row_group(0).column(i).path_in_schema: pf.metadata.row_group(0).column(i)
            for i in range(pf.metadata.num_columns)}
    vectors = {"strategy_embedding.list.element", "command_probs.list.element"}
    assert all(c.compression == ("UNCOMPRESSED" if p in vectors else "ZSTD") for p, c in cols.items())
    assert not any(cols[p].is_stats_set or cols[p].has_dictionary_page for p in vectors)
    assert cols["model_id"].has_dictionary_page and not cols["image_path"].has_dictionary_page
    # the embedding sidecar: listed with its size, exactly rows x D float32, the stored values (zeros if null)
    assert sorted(p.name for p in (root / "shards").iterdir()) == ["part-r1-000000.emb.f32", "part-r1-000000.parquet"]
    side = entry["sidecar"]
    assert side["file"] == "shards/part-r1-000000.emb.f32" and side["shape"] == [250, DIM]
    assert side["size"] == (root / side["file"]).stat().st_size == 250 * DIM * 4
    raw = np.fromfile(root / side["file"], dtype="<f4").reshape(250, DIM)
    np.testing.assert_array_equal(raw, np.stack([expected_embedding(k, DIM) for k in keys(0, 250)]))


def test_write_accepts_row_dicts_and_skips_empty(tmp_path):
    w = writer(tmp_path)
    assert w.write(make_rows(keys(0, 3), DIM)) == "shards/part-r1-000000.parquet"
    assert w.write(make_table([], DIM)) is None
    assert len(read_manifest(tmp_path).shards) == 1


def test_rerun_with_same_run_id_never_overwrites(tmp_path):
    writer(tmp_path).write(make_table(keys(0, 5), DIM))
    writer(tmp_path).write(make_table(keys(5, 10), DIM))
    orphan = tmp_path / "shards" / "part-r1-000007.parquet"  # a shard whose run died before its manifest entry
    orphan.write_bytes(b"leftover of a killed run")
    name = writer(tmp_path).write(make_table(keys(10, 15), DIM))
    assert name == "shards/part-r1-000008.parquet"
    assert orphan.read_bytes() == b"leftover of a killed run"
    files = [s["file"] for s in read_manifest(tmp_path).shards]
    assert files == ["shards/part-r1-000000.parquet", "shards/part-r1-000001.parquet", name]
    assert open_store(tmp_path).sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == 15


def _newer_schema(table: pa.Table) -> pa.Table:
    md = dict(table.schema.metadata)
    md[META_SCHEMA_VERSION] = str(SCHEMA_VERSION + 1).encode()
    return table.replace_schema_metadata(md)


@pytest.mark.parametrize("make, both", [
    (lambda: make_table(keys(0, 3), 16), ("16", "8")),
    (lambda: make_table(keys(0, 3), DIM, encoder_id="other/encoder"), ("other/encoder", ENCODER)),
    (lambda: _newer_schema(make_table(keys(0, 3), DIM)), (str(SCHEMA_VERSION + 1), str(SCHEMA_VERSION))),
    (lambda: make_table(keys(0, 3), DIM).replace_schema_metadata(None), ("schema version",)),
])
def test_mismatched_rows_are_refused_before_anything_is_written(tmp_path, make, both):
    w = writer(tmp_path)
    w.write(make_table(keys(100, 102), DIM))
    before = folder_state(tmp_path)
    with pytest.raises(StoreMismatchError) as err:
        w.write(make())
    assert all(v in str(err.value) for v in both), str(err.value)
    assert folder_state(tmp_path) == before


def test_encoder_column_must_match_store(tmp_path):
    w = writer(tmp_path)
    rows = make_rows(keys(0, 2), DIM, encoder_id="sneaky/encoder")
    table = rows_to_table(rows, DIM, ENCODER)  # metadata says ENCODER, the column does not
    with pytest.raises(StoreMismatchError, match="sneaky/encoder"):
        w.write(table)
    assert not tmp_path.joinpath("manifest.json").exists()


def test_writer_for_other_dim_or_encoder_is_refused_on_open(tmp_path):
    writer(tmp_path).write(make_table(keys(0, 2), DIM))
    with pytest.raises(StoreMismatchError, match="embedding size 16 .* store's 8"):
        StoreWriter(tmp_path, embedding_dim=16, encoder_id=ENCODER, run_id="r2")
    with pytest.raises(StoreMismatchError, match="'x/y' .* 'test/encoder'"):
        StoreWriter(tmp_path, embedding_dim=DIM, encoder_id="x/y", run_id="r2")
    with pytest.raises(ValueError, match="run_id"):
        StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="../escape")


def test_newest_wins_by_created_at_then_shard_then_row(tmp_path):
    w = writer(tmp_path)
    w.write(make_table(["a", "b", "c"], DIM, salt="first", created_at=T0 + dt.timedelta(hours=1)))
    w.write(make_table(["a"], DIM, salt="older", created_at=T0))  # later shard, older answer: loses
    w.write(make_table(["b"], DIM, salt="tie", created_at=T0 + dt.timedelta(hours=1)))  # tie: later shard wins
    dup = make_rows(["c", "c"], DIM, salt="dup", created_at=T0 + dt.timedelta(hours=2))
    dup[1].update(strategy_text="last row of the shard", strategy_attempts=3)
    w.write(dup)
    st = open_store(tmp_path)
    cur = {r["key"]: r["strategy_text"] for r in st.sql("SELECT key, strategy_text FROM annotations").to_pylist()}
    assert cur == {"a": "Drive carefully near afirst.", "b": "Drive carefully near btie.", "c": "last row of the shard"}
    assert st.sql("SELECT count(*) AS n FROM annotations_all WHERE shadowed")["n"][0].as_py() == 4
    assert st.lookup(["c"], columns=["strategy_attempts"])["strategy_attempts"].tolist() == [3]
    got = st.lookup(["a", "b"])["strategy_embedding"]
    np.testing.assert_array_equal(got, np.stack([expected_embedding("a", DIM, "first"), expected_embedding("b", DIM, "tie")]))


def test_compact_drops_only_shadowed_rows_and_keeps_answers(tmp_path):
    w = writer(tmp_path)
    w.write(make_table(keys(0, 60), DIM, invalid=keys(0, 3)))
    w.write(make_table(keys(40, 100), DIM, salt="v2"))
    w.write(make_table(keys(0, 30), DIM, model_id="other/model"))
    stray = tmp_path / "shards" / ".tmp-deadbeef-part.parquet.partial"
    stray.write_bytes(b"temp file of a writer that may still be running")
    dead = tmp_path / "shards" / ".tmp-cafe-part.parquet.partial"
    dead.write_bytes(b"temp file of a writer killed two hours ago")
    os.utime(dead, (time.time() - 7200, time.time() - 7200))
    foreign = tmp_path / "shards" / "someone-elses.parquet"
    foreign.write_bytes(b"not ours")
    st = open_store(tmp_path)
    query = "SELECT * EXCLUDE (created_at) FROM annotations ORDER BY key, annotation_set"
    before = st.sql(query)
    sid = set_fields()["annotation_set"]
    look_before = st.lookup(keys(0, 100), annotation_set=sid)
    old_files = [s.path for s in st.shards]
    report = compact(tmp_path, rows_per_row_group=1000)
    assert report["rows_before"] == 150 and report["dropped_rows"] == 20 and report["rows_after"] == 130
    assert report["removed_temp_files"] == 1 and not dead.exists() and foreign.exists()
    st2 = open_store(tmp_path)
    assert st2.sql(query).equals(before)
    assert st2.sql("SELECT count(*) AS n FROM annotations_all WHERE shadowed")["n"][0].as_py() == 0
    look_after = st2.lookup(keys(0, 100), annotation_set=sid)
    for k in look_before:
        np.testing.assert_array_equal(look_before[k], look_after[k])
    assert not any(p.exists() for p in old_files) and stray.exists()
    assert compact(tmp_path, rows_per_row_group=1000)["rewritten_shards"] == 0


def test_compact_keeps_shards_appended_while_it_runs(tmp_path, monkeypatch):
    w = writer(tmp_path)
    w.write(make_table(keys(0, 10), DIM))
    w.write(make_table(keys(5, 15), DIM, salt="v2"))
    real = store_compact._write_merged

    def write_merged_then_another_writer_commits(*args, **kw):
        out = real(*args, **kw)
        writer(tmp_path, run_id="late").write(make_table(keys(0, 3), DIM, salt="late"))
        return out

    monkeypatch.setattr(store_compact, "_write_merged", write_merged_then_another_writer_commits)
    compact(tmp_path, rows_per_row_group=1000)
    files = [s["file"] for s in read_manifest(tmp_path).shards]
    assert files[-1] == "shards/part-late-000000.parquet" and files[0].startswith("shards/compact-")
    st = open_store(tmp_path)
    texts = st.sql("SELECT strategy_text FROM annotations WHERE key < 'k00003'")["strategy_text"].to_pylist()
    assert sorted(texts) == [f"Drive carefully near {k}late." for k in keys(0, 3)]
    assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == 15


def test_pending_keeps_order_and_reads_only_that_set(tmp_path):
    sid = set_fields()["annotation_set"]
    assert pending(tmp_path / "absent", ["x", "y"], sid) == ["x", "y"]
    w = writer(tmp_path)
    mixed = pa.concat_tables([make_table(keys(0, 5), DIM), make_table(keys(5, 10), DIM, model_id="m2")])
    w.write(mixed)
    w.write(make_table(keys(20, 25), DIM))
    ask = ["zz", "k00007", "k00003", "k00021", "k00009", "k00003", "aa"]
    assert pending(tmp_path, ask, sid) == ["zz", "k00007", "k00009", "aa"]
    other = set_fields(model_id="m2")["annotation_set"]
    assert pending(tmp_path, ask, other) == ["zz", "k00003", "k00021", "k00003", "aa"]
    assert pending(tmp_path, ask, "no-such-set") == ask


_CHILD_WRITER = textwrap.dedent("""
    import os, sys, time, pyarrow as pa
    sys.path.insert(0, {tests!r})
    from store import StoreWriter
    from store_rows import ENCODER, make_table
    root, run_id, shards, rows, dim = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5])
    pace = float(sys.argv[6]) if len(sys.argv) > 6 else 0.0  # seconds between shards
    # a file where a reader writes the rows it has seen: before its next shard the writer waits
    # (30 s at most) until the reader has seen this one, so the reader sees every stage however loaded
    seen_file = sys.argv[7] if len(sys.argv) > 7 else ""

    def seen():
        try:
            with open(seen_file) as f:
                return int(f.read() or 0)
        except (OSError, ValueError):
            return 0

    base = make_table([f"seed{{i}}" for i in range(rows)], dim)
    w = StoreWriter(root, embedding_dim=dim, encoder_id=ENCODER, run_id=run_id, rows_per_row_group=4096)
    for s in range(shards):
        keys = pa.array([f"{{run_id}}-{{s}}-{{i}}" for i in range(rows)])
        print("writing", s, flush=True)
        w.write(base.set_column(0, "key", keys))
        print("wrote", s, flush=True)
        time.sleep(pace)
        until = time.time() + 30
        while seen_file and seen() < (s + 1) * rows and time.time() < until:
            time.sleep(0.005)
""").format(tests=str(TESTS))


def _spawn_writer(root, run_id, shards, rows, dim=DIM, pace=0.0, seen_file="", **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _CHILD_WRITER, str(root), run_id, str(shards), str(rows), str(dim),
                             str(pace), str(seen_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def test_two_writer_processes_lose_no_manifest_entries(tmp_path):
    procs = [_spawn_writer(tmp_path, f"w{i}", 25, 20) for i in range(2)]
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    m = read_manifest(tmp_path)
    assert sorted(s["file"] for s in m.shards) == sorted(f"shards/part-w{i}-{c:06d}.parquet" for i in range(2) for c in range(25))
    st = open_store(tmp_path)
    assert st.sql("SELECT count(DISTINCT key) AS n FROM annotations")["n"][0].as_py() == 2 * 25 * 20


_CHILD_READER = textwrap.dedent("""
    import os, sys, time
    from store import open_store, StoreError
    root, rows, final, until = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), time.time() + 90
    seen_file = sys.argv[4]
    print("polling", flush=True)
    seen = [0]
    while seen[-1] < final and time.time() < until:
        try:
            st = open_store(root)
        except StoreError as exc:
            if "no manifest.json" in str(exc):  # the writer has not committed its first shard yet
                continue
            raise
        n = st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py()
        listed = sum(s.rows for s in st.shards)
        assert n == listed and n % rows == 0, (n, listed)
        seen.append(n)
        st.close()
        with open(seen_file + ".tmp", "w") as f:  # tell the writer (whole, never half a number)
            f.write(str(n))
        os.replace(seen_file + ".tmp", seen_file)
    print(len(seen) - 1, len(set(seen)) - 1, seen[-1])
""")


@pytest.mark.slow  # a reader process polls while a writer process writes, for seconds
def test_reader_process_always_sees_whole_shards_while_a_writer_writes(tmp_path):
    rows, shards = 300, 40
    # the reader polls before the writer starts, and the writer waits before each next shard until
    # the reader has seen the last one, so the reader sees every stage of the store however fast or
    # loaded the machine is, while it keeps polling through the writes
    store_root, seen_file = tmp_path / "store", tmp_path / "seen"
    store_root.mkdir()
    reader_proc = subprocess.Popen([sys.executable, "-c", _CHILD_READER, str(store_root), str(rows), str(rows * shards),
                                    str(seen_file)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert reader_proc.stdout.readline().strip() == "polling"
    writer_proc = _spawn_writer(store_root, "live", shards, rows, seen_file=seen_file)
    out, err = reader_proc.communicate(timeout=120)  # the reader first: if it fails, its error is what to see
    assert reader_proc.returncode == 0, err
    _, err = writer_proc.communicate(timeout=120)
    assert writer_proc.returncode == 0, err
    polls, distinct, last = map(int, out.split())
    assert distinct == shards and polls >= shards, out  # it really watched the store grow, shard by shard
    assert last == rows * shards


def test_writer_killed_mid_shard_leaves_a_readable_store(tmp_path, sigkill):
    rng = random.Random(1234)
    rows, dim = 12000, 256  # ~12 MB shards: a write lasts long enough to be killed inside it
    def mid_write() -> list[str]:
        return [n for n in os.listdir(tmp_path / "shards") if n.startswith(".tmp-")]

    # four kills at random moments, and more (12 at most) until one has landed inside a write:
    # on a loaded machine a kill can miss its window, which says nothing of the store
    for attempt in range(12):
        if attempt >= 4 and mid_write():
            break
        proc = _spawn_writer(tmp_path, "victim", 50, rows, dim=dim)
        for _ in range(rng.randint(1, 3)):  # let it commit a shard or two, then kill it mid-write
            line = proc.stdout.readline()
            while line and not line.startswith("writing"):
                line = proc.stdout.readline()
        time.sleep(rng.uniform(0.005, 0.05))
        sigkill(proc.pid)
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()
        st = open_store(tmp_path)
        n = st.sql("SELECT count(*) AS n FROM annotations_all")["n"][0].as_py()
        assert n == sum(s.rows for s in st.shards) and n % rows == 0
        for s in st.shards:  # every listed shard is whole: its footer reads and matches the manifest
            assert pq.ParquetFile(s.path).metadata.num_rows == rows
    assert mid_write(), "no kill in 12 landed mid-write: the test did not test what it claims"
    chunks = [s["chunk"] for s in read_manifest(tmp_path).shards]
    assert chunks == sorted(chunks) and len(set(chunks)) == len(chunks)  # reruns never reused a chunk
    # the lock died with the writer: a new writer commits at once
    final = _spawn_writer(tmp_path, "victim", 1, rows, dim=dim)
    _, err = final.communicate(timeout=60)
    assert final.returncode == 0, err
    assert open_store(tmp_path).sql("SELECT count(*) AS n FROM annotations_all")["n"][0].as_py() % rows == 0
