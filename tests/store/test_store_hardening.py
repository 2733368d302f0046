"""Store faults from the hardening review (issue 8): a deleted lock file under parallel writers,
sidecars changed in place, queries that try to write files, JSON of every DuckDB type, killed
compactions, a store path that is a file, hand-edited manifests. Real processes, real files."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from store_rows import ENCODER, expected_embedding, make_table, write_small_store
from typer.testing import CliRunner

from annotate.cli import app
from store import StoreError, StoreWriter, compact, open_store, pending
from store.dataloader import AnnotationDataset
from store.manifest import LOCK_NAME, read_manifest
from store.orphans import compaction_lock

TESTS = Path(__file__).resolve().parents[1] / "fixtures"  # the helpers (store_rows.py) its subprocesses import
DIM = 8

_WRITER = textwrap.dedent("""
    import sys
    import pyarrow as pa
    sys.path.insert(0, {tests!r})
    from store import StoreWriter
    from store_rows import ENCODER, make_table
    root, run_id, shards, rows = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    base = make_table([f"seed{{i}}" for i in range(rows)], {dim})
    w = StoreWriter(root, embedding_dim={dim}, encoder_id=ENCODER, run_id=run_id)
    for s in range(shards):
        w.write(base.set_column(0, "key", pa.array([f"{{run_id}}-{{s}}-{{i}}" for i in range(rows)])))
""").format(tests=str(TESTS), dim=DIM)


def _writer(root: Path, run_id: str, shards: int, rows: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", _WRITER, str(root), run_id, str(shards), str(rows)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow  # two writer processes and a thread deleting the lock, for seconds
def test_deleting_the_lock_file_during_two_parallel_writers_loses_no_shard(tmp_path):
    shards, rows = 80, 2
    stop = threading.Event()
    deletions = [0]

    def delete_lock_forever() -> None:  # a person or a cleanup job removing a "stale" lock, over and over
        while not stop.is_set():
            try:
                os.unlink(tmp_path / LOCK_NAME)
                deletions[0] += 1
            except FileNotFoundError:
                pass

    deleter = threading.Thread(target=delete_lock_forever, daemon=True)
    deleter.start()
    procs = [_writer(tmp_path, f"w{i}", shards, rows) for i in range(2)]
    try:
        for p in procs:
            _, err = p.communicate(timeout=300)
            assert p.returncode == 0, err
    finally:
        stop.set()
        deleter.join()
        for p in procs:
            if p.poll() is None:
                p.kill()
    assert deletions[0] > 50, "the lock was hardly deleted: the test did not test what it claims"
    on_disk = sorted(f"shards/{n}" for n in os.listdir(tmp_path / "shards") if n.endswith(".parquet"))
    listed = sorted(s["file"] for s in read_manifest(tmp_path).shards)
    assert len(on_disk) == 2 * shards
    assert listed == on_disk  # every committed shard is listed
    with open_store(tmp_path) as st:
        got = st.sql("SELECT count(*) AS r, count(DISTINCT key) AS k FROM annotations_all").to_pylist()[0]
    assert got["r"] == got["k"] == 2 * shards * rows


# -- a store path that is a file; hand-edited manifest entries (item 9) --------------------------------

runner = CliRunner()


@pytest.fixture()
def small_store(tmp_path) -> Path:
    return write_small_store(tmp_path / "store", DIM)


def _one_error_line(result) -> str:
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.output, result.output
    return lines[0]


@pytest.mark.parametrize("command", [["query", "{p}", "SELECT 1"], ["stats", "{p}"], ["store", "compact", "{p}"],
                                     ["export", "{p}", "--format", "jsonl", "--out", "{o}"]])
def test_a_store_path_that_is_a_file_is_named_as_such(tmp_path, command):
    path = tmp_path / "not-a-store.parquet"
    path.write_bytes(b"PAR1 whatever")
    args = [a.format(p=path, o=tmp_path / "out.jsonl") for a in command]
    line = _one_error_line(runner.invoke(app, args))
    assert f"{path} is a file, expected a store folder" in line and "--skip-bad" not in line
    with pytest.raises(StoreError, match="is a file, expected a store folder"):
        StoreWriter(path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1").write(make_table(["a"], DIM))
    with pytest.raises(StoreError, match="is a file, expected a store folder"):
        pending(path, ["a"], "set")


@pytest.mark.parametrize("field, value, says", [
    ("sets", {"id": "24"}, "field 'sets' must map annotation set ids to row counts"),
    ("sets", ["x"], "field 'sets' must map"),
    ("rows", "10", "field 'rows' must be a row count"),
    ("rows", True, "field 'rows' must be a row count"),
    ("size", -3, "field 'size' must be an integer >= 0"),
    ("run_id", 7, "field 'run_id' must be a string"),
    ("file", None, "field 'file' must be a file name"),
])
def test_an_ill_typed_manifest_entry_gets_one_line_naming_manifest_entry_and_field(small_store, field, value, says):
    path = small_store / "manifest.json"
    doc = json.loads(path.read_text())
    doc["shards"][1][field] = value
    path.write_text(json.dumps(doc))
    for args in (["stats", str(small_store)], ["query", str(small_store), "SELECT count(*) FROM annotations"]):
        line = _one_error_line(runner.invoke(app, args))
        assert str(path) in line and "shard entry 1" in line and says in line, line


def test_an_ill_typed_annotation_set_record_gets_one_line(small_store):
    path = small_store / "manifest.json"
    doc = json.loads(path.read_text())
    sid = next(iter(doc["annotation_sets"]))
    doc["annotation_sets"][sid] = "model X"
    path.write_text(json.dumps(doc))
    line = _one_error_line(runner.invoke(app, ["stats", str(small_store)]))
    assert str(path) in line and f"annotation_sets entry {sid!r} is malformed" in line, line


# -- what `realad query` and `realad export` may touch (item 6) -----------------------------------------

def test_query_cannot_copy_into_the_store_nor_onto_its_shards(small_store):
    before = {p: p.read_bytes() for p in small_store.rglob("*") if p.is_file()}
    shard = sorted((small_store / "shards").glob("*.parquet"))[0]
    for sql in (f"COPY (SELECT 1 AS a) TO '{small_store / 'manifest.json'}' (FORMAT csv)",
                f"COPY (SELECT 1 AS a) TO '{shard}' (USE_TMP_FILE false)",  # an allowed (readable) path
                f"COPY annotations TO '{small_store / 'shards' / 'extra.parquet'}'",
                f"EXPORT DATABASE '{small_store / 'dump'}'",
                f"ATTACH '{small_store / 'x.db'}' AS x"):
        line = _one_error_line(runner.invoke(app, ["query", str(small_store), sql]))
        assert "--allow-files" in line, line
    assert {p: p.read_bytes() for p in small_store.rglob("*") if p.is_file()} == before
    ok = runner.invoke(app, ["query", str(small_store), "SELECT count(*) AS n FROM annotations", "--format", "csv"])
    assert ok.exit_code == 0 and ok.stdout == "n\n16\n"  # the store still works, and normal queries do


def test_query_reads_no_file_outside_the_store_and_downloads_no_extension(small_store, tmp_path):
    elsewhere = tmp_path / "elsewhere.csv"
    elsewhere.write_text("a\n1\n")
    for sql in ("SELECT * FROM read_csv('/etc/passwd')", f"SELECT * FROM '{elsewhere}'",
                "SELECT * FROM read_text('/etc/hostname')", "SELECT * FROM glob('/etc/*')",
                "SET enable_external_access = true", "INSTALL httpfs", "LOAD httpfs"):
        result = runner.invoke(app, ["query", str(small_store), sql])
        assert result.exit_code == 2 and "Traceback" not in result.output, (sql, result.output)
    ext_dir = Path.home() / ".duckdb" / "extensions"
    had = sorted(ext_dir.rglob("*")) if ext_dir.exists() else []
    result = runner.invoke(app, ["query", str(small_store), "SELECT * FROM 'https://127.0.0.1:9/x.parquet'"])
    line = _one_error_line(result)
    assert "httpfs" not in line.lower() or "disabled" in line.lower(), line
    assert (sorted(ext_dir.rglob("*")) if ext_dir.exists() else []) == had  # nothing was installed


def test_allow_files_lifts_the_confinement_for_copy(small_store, tmp_path):
    target = tmp_path / "copy.csv"
    result = runner.invoke(app, ["query", str(small_store), f"COPY (SELECT key FROM annotations ORDER BY key LIMIT 2) "
                                 f"TO '{target}' (FORMAT csv)", "--allow-files"])
    assert result.exit_code == 0, result.output
    assert target.read_text().splitlines() == ["key", "k0", "k1"]


def test_query_out_and_export_out_inside_the_store_are_refused(small_store, tmp_path):
    before = {p: p.read_bytes() for p in small_store.rglob("*") if p.is_file()}
    link = tmp_path / "innocent-looking"
    link.symlink_to(small_store / "shards")
    for out in (small_store / "manifest.json", small_store / "new.jsonl", link / "x.jsonl", small_store):
        line = _one_error_line(runner.invoke(app, ["export", str(small_store), "--format", "jsonl", "--out", str(out)]))
        assert "inside the store folder" in line
        line = _one_error_line(runner.invoke(app, ["query", str(small_store), "SELECT 1", "--out", str(out)]))
        assert "inside the store folder" in line
    assert {p: p.read_bytes() for p in small_store.rglob("*") if p.is_file()} == before
    ok = runner.invoke(app, ["export", str(small_store), "--format", "jsonl", "--out", str(tmp_path / "a.jsonl")])
    assert ok.exit_code == 0 and len((tmp_path / "a.jsonl").read_text().splitlines()) == 16


def test_python_api_sql_is_confined_too_unless_allowed(small_store, tmp_path):
    with open_store(small_store) as st:
        assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == 16
        with pytest.raises(StoreError, match="refused COPY"):
            st.sql(f"COPY (SELECT 1) TO '{tmp_path / 'x.csv'}'")
    with open_store(small_store, allow_files=True) as st:
        st.sql(f"COPY (SELECT 1 AS a) TO '{tmp_path / 'x.csv'}'")
    assert (tmp_path / "x.csv").read_text() == "a\n1\n"


# -- --format json for every DuckDB type (item 10) -----------------------------------------------------

_EVERY_TYPE = """SELECT 1.5 AS dec, 12::DECIMAL(10, 0) AS dec0, TIME '12:34:56.5' AS t, DATE '2026-03-01' AS d,
    TIMESTAMPTZ '2026-03-01 10:00:00+00' AS ts, TIMESTAMP_NS '2026-03-01 10:00:00.123456789' AS tsns,
    'ab\\x00'::BLOB AS b, INTERVAL 14 MONTH + INTERVAL 3 DAY + INTERVAL 90 MINUTE AS i, -INTERVAL 2 DAY AS ni,
    '00000000-0000-0000-0000-00000000002a'::UUID AS u, [1, 2] AS l, {'x': 1.5, 'y': 'nan'::DOUBLE} AS s,
    MAP {1: 'one'} AS m, 'nan'::DOUBLE AS nan, 'inf'::FLOAT AS inf, ['-inf'::DOUBLE, 0.25] AS fl,
    170141183460469231731687303715884105727::HUGEINT AS h, 'a'::ENUM('a', 'b') AS e, [0.5, 1.5]::FLOAT[2] AS arr,
    NULL AS nothing, 'x' AS v"""


def _strict(text: str):
    def refuse(token):
        raise ValueError(f"not JSON: {token}")
    return json.loads(text, parse_constant=refuse)


def test_query_json_is_strict_json_for_every_duckdb_type(small_store):
    result = runner.invoke(app, ["query", str(small_store), _EVERY_TYPE, "--format", "json"])
    assert result.exit_code == 0, result.output
    row, = _strict(result.stdout)
    assert row == {
        "dec": 1.5, "dec0": 12, "t": "12:34:56.500000", "d": "2026-03-01", "ts": "2026-03-01T10:00:00+00:00",
        "tsns": "2026-03-01T10:00:00.123456789", "b": "YWIA", "i": "P1Y2M3DT5400S", "ni": "-P2D",
        "u": "00000000-0000-0000-0000-00000000002a", "l": [1, 2], "s": {"x": 1.5, "y": None}, "m": {"1": "one"},
        "nan": None, "inf": None, "fl": [None, 0.25], "h": 170141183460469231731687303715884105727, "e": "a",
        "arr": [0.5, 1.5], "nothing": None, "v": "x"}
    for fmt in ("csv", "table"):  # the other formats print the same types without a traceback
        other = runner.invoke(app, ["query", str(small_store), _EVERY_TYPE, "--format", fmt])
        assert other.exit_code == 0 and "YWIA" in other.stdout, other.output


def test_export_jsonl_and_show_json_are_strict_json(small_store, tmp_path):
    out = tmp_path / "a.jsonl"
    assert runner.invoke(app, ["export", str(small_store), "--format", "jsonl", "--out", str(out)]).exit_code == 0
    rows = [_strict(line) for line in out.read_text().splitlines()]
    assert len(rows) == 16 and all(isinstance(r["created_at"], str) for r in rows)
    shown = runner.invoke(app, ["show", str(small_store), "k3", "--json"])
    assert shown.exit_code == 0 and _strict(shown.stdout)[0]["key"] == "k3"


# -- a sidecar changed in place never serves wrong values; `store verify` (item 5) -----------------------

KEYS = [f"k{i:04d}" for i in range(200)]


@pytest.fixture()
def blocky(tmp_path) -> Path:
    """200 rows in 4 row groups of 64, 64, 64, 8: a sidecar of 4 checksum blocks."""
    root = tmp_path / "store"
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1", rows_per_row_group=64).write(
        make_table(KEYS, DIM))
    return root


def _expected(keys) -> np.ndarray:
    return np.stack([expected_embedding(k, DIM) for k in keys])


def _change_in_place(path: Path, row: int, data: bytes = b"\x00\x00\x80\x7f") -> None:
    with open(path, "r+b") as fh:  # same size, same inode: only the bytes of one value change
        fh.seek(row * DIM * 4 + 4)
        fh.write(data)


def test_a_sidecar_changed_in_place_never_serves_wrong_values(blocky):
    side = blocky / read_manifest(blocky).shards[0]["sidecar"]["file"]
    _change_in_place(side, 5)  # row 5: not among the rows sampled at open (0, 13, 26, ...)
    assert np.isinf(np.fromfile(side, "<f4").reshape(-1, DIM)[5]).any()
    with pytest.warns(UserWarning, match="checksum mismatch"):
        with open_store(blocky) as st:
            got = st.lookup(KEYS)["strategy_embedding"]
            sql = np.array(st.sql("SELECT strategy_embedding FROM annotations ORDER BY key")
                           .column(0).to_pylist(), dtype=np.float32)
    np.testing.assert_array_equal(got, _expected(KEYS))
    np.testing.assert_array_equal(got, sql)  # lookups agree with the Parquet, the truth
    with pytest.warns(UserWarning, match="checksum mismatch"):
        items = AnnotationDataset(blocky, KEYS[:8])
    np.testing.assert_array_equal(np.stack([items[i]["strategy_embedding"] for i in range(8)]), _expected(KEYS[:8]))


def test_store_verify_names_a_changed_sidecar_and_fix_rewrites_it(blocky):
    side_file = read_manifest(blocky).shards[0]["sidecar"]["file"]
    assert runner.invoke(app, ["store", "verify", str(blocky)]).exit_code == 0
    _change_in_place(blocky / side_file, 150)
    result = runner.invoke(app, ["store", "verify", str(blocky)])
    assert result.exit_code == 1
    problems = [line for line in result.stdout.splitlines() if line.startswith("problem:")]
    assert problems == [f"problem: {side_file}: sidecar unusable: rows 128..192 changed since they were written "
                        "(checksum mismatch) (--fix repairs it)"], result.stdout
    fixed = runner.invoke(app, ["store", "verify", str(blocky), "--fix"])
    assert fixed.exit_code == 0 and f"fixed: {side_file}" in fixed.stdout, fixed.stdout
    assert runner.invoke(app, ["store", "verify", str(blocky)]).exit_code == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the rewritten sidecar is served again, without a warning
        with open_store(blocky) as st:
            assert st.shards[0].sidecar is not None
            np.testing.assert_array_equal(st.lookup(KEYS)["strategy_embedding"], _expected(KEYS))


def test_sidecars_without_checksums_are_not_served_until_verify_fix_adds_them(blocky):
    """Stores written before checksums: the sidecar could be changed and nothing would tell."""
    path = blocky / "manifest.json"
    doc = json.loads(path.read_text())
    del doc["shards"][0]["sidecar"]["checksum"]
    path.write_text(json.dumps(doc))
    with pytest.warns(UserWarning, match=r"1 embedding sidecar\(s\) .* without checksums .* store verify .* --fix"):
        with open_store(blocky) as st:
            assert st.shards[0].sidecar is None
            np.testing.assert_array_equal(st.lookup(KEYS)["strategy_embedding"], _expected(KEYS))
    result = runner.invoke(app, ["store", "verify", str(blocky)])
    assert result.exit_code == 1 and "written without checksums" in result.stdout
    assert runner.invoke(app, ["store", "verify", str(blocky), "--fix"]).exit_code == 0
    assert read_manifest(blocky).shards[0]["sidecar"]["checksum"]["block_rows"] == [64, 64, 64, 8]
    with open_store(blocky) as st:
        assert st.shards[0].sidecar is not None


def test_store_verify_reports_what_it_cannot_repair_one_line_each(blocky, tmp_path):
    StoreWriter(blocky, embedding_dim=DIM, encoder_id=ENCODER, run_id="r2").write(make_table(["x1", "x2"], DIM))
    StoreWriter(blocky, embedding_dim=DIM, encoder_id=ENCODER, run_id="r3").write(make_table(["y1"], DIM))
    entries = read_manifest(blocky).shards
    (blocky / entries[1]["file"]).unlink()
    data = bytearray((blocky / entries[2]["file"]).read_bytes())
    data[200:230] = b"\xff" * 30  # a damaged page, same size, footer intact
    (blocky / entries[2]["file"]).write_bytes(bytes(data))
    for args in (["store", "verify", str(blocky)], ["store", "verify", str(blocky), "--fix"]):
        result = runner.invoke(app, args)
        assert result.exit_code == 1
        problems = [line for line in result.stdout.splitlines() if line.startswith("problem:")]
        assert len(problems) == 2, result.stdout
        assert problems[0].startswith(f"problem: {entries[1]['file']}: listed in the manifest but missing")
        assert problems[1].startswith(f"problem: {entries[2]['file']}: ") and "(--fix" not in problems[1]
    line = _one_error_line(runner.invoke(app, ["store", "verify", str(tmp_path / "nowhere")]))
    assert "no such store" in line


# -- compaction leaves no orphans, even when SIGKILLed (item 11) -----------------------------------------

_COMPACT_CHILD = textwrap.dedent("""
    import os, sys, time, pathlib
    import store.compaction as c
    root, when = sys.argv[1], sys.argv[2]
    def pause(what):
        print(what, flush=True)
        time.sleep(600)  # the test SIGKILLs us here
    if when == "before-swap":
        real = c._write_merged
        def write_then_pause(*a, **kw):
            out = real(*a, **kw)
            pause("written")
        c._write_merged = write_then_pause
    else:  # "while-deleting": after the first old file is gone
        real_unlink = pathlib.Path.unlink
        def unlink_then_pause(self, *a, **kw):
            real_unlink(self, *a, **kw)
            if not self.name.startswith(".tmp-"):
                pause("deleting")
        pathlib.Path.unlink = unlink_then_pause
    c.compact(root, rows_per_row_group=1000)
    print("finished", flush=True)
""")


def _killed_compaction(root: Path, when: str, sigkill) -> None:
    proc = subprocess.Popen([sys.executable, "-c", _COMPACT_CHILD, str(root), when], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline().strip()
        assert line in ("written", "deleting"), (line, proc.stderr.read() if proc.poll() is not None else "")
    finally:
        sigkill(proc.pid)
        proc.wait(timeout=30)
        proc.stdout.close()
        proc.stderr.close()


def _many_small_shards(root: Path) -> str:
    for i in range(4):
        StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id=f"r{i}").write(
            make_table([f"k{j}" for j in range(i * 10, i * 10 + 15)], DIM, salt=str(i)))
    return "SELECT key, annotation_set, strategy_text, strategy_embedding FROM annotations ORDER BY key"


def _listed_files(root: Path) -> set[str]:
    return {f for e in read_manifest(root).shards for f in (e["file"], e["sidecar"]["file"])}


def _shard_folder(root: Path) -> set[str]:
    return {f"shards/{n}" for n in os.listdir(root / "shards") if n != ".compact.lock"}


@pytest.mark.parametrize("when", ["before-swap", "while-deleting"])
@pytest.mark.parametrize("cleaner", ["compact", "verify --fix"])
def test_a_sigkilled_compaction_leaves_nothing_the_next_run_does_not_remove(tmp_path, when, cleaner, sigkill):
    query = _many_small_shards(tmp_path)
    with open_store(tmp_path) as st:
        before = st.sql(query)
    _killed_compaction(tmp_path, when, sigkill)
    leftovers = _shard_folder(tmp_path) - _listed_files(tmp_path)
    assert leftovers, "the kill left nothing behind: the test did not test what it claims"
    with open_store(tmp_path) as st:
        assert st.sql(query).equals(before)  # rows intact after the kill
    if cleaner == "compact":
        report = compact(tmp_path, rows_per_row_group=1000)
        assert set(report["removed_leftovers"]) == leftovers
    else:
        result = runner.invoke(app, ["store", "verify", str(tmp_path)])
        assert result.exit_code == 1 and all(f in result.stdout for f in leftovers), result.stdout
        assert runner.invoke(app, ["store", "verify", str(tmp_path), "--fix"]).exit_code == 0
        assert runner.invoke(app, ["store", "compact", str(tmp_path)]).exit_code == 0
    assert _shard_folder(tmp_path) == _listed_files(tmp_path)  # nothing unlisted is left
    assert read_manifest(tmp_path).retired == []
    with open_store(tmp_path) as st:
        assert st.sql(query).equals(before)
    assert "unlisted" not in runner.invoke(app, ["stats", str(tmp_path)]).stdout


def test_compaction_never_deletes_a_fresh_unlisted_writer_shard(tmp_path):
    """A live writer has written its shard and sidecar and not yet taken the lock to list them."""
    _many_small_shards(tmp_path)
    pending_shard = tmp_path / "shards" / "part-live-000000.parquet"
    pending_side = tmp_path / "shards" / "part-live-000000.emb.f32"
    pending_shard.write_bytes(b"a live writer's shard, about to be listed")
    pending_side.write_bytes(b"its sidecar")
    compact(tmp_path, rows_per_row_group=1000)
    assert pending_shard.exists() and pending_side.exists()
    result = runner.invoke(app, ["store", "verify", str(tmp_path), "--fix"])
    assert result.exit_code == 0 and pending_shard.exists() and "may belong to a live writer" in result.stdout
    old = time.time() - 2 * 3600  # the same files two hours later: their writer is gone
    for p in (pending_shard, pending_side):
        os.utime(p, (old, old))
    assert runner.invoke(app, ["store", "verify", str(tmp_path)]).exit_code == 1
    assert set(compact(tmp_path)["removed_leftovers"]) == {"shards/part-live-000000.parquet",
                                                           "shards/part-live-000000.emb.f32"}


def test_a_writer_whose_shard_was_removed_before_listing_fails_instead_of_listing_it(tmp_path, monkeypatch):
    import store.writer as writer_module
    real = writer_module.locked

    def cleanup_ran_while_waiting_for_the_lock(root):
        for p in (Path(root) / "shards").glob("part-r1-*.parquet"):
            p.unlink()  # as if a cleanup removed it while this writer stalled before the lock
        return real(root)

    monkeypatch.setattr(writer_module, "locked", cleanup_ran_while_waiting_for_the_lock)
    with pytest.raises(StoreError, match="vanished before it could be listed"):
        StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1").write(make_table(["a"], DIM))
    assert read_manifest(tmp_path) is None


def test_two_compactions_at_once_the_second_is_refused(tmp_path):
    _many_small_shards(tmp_path)
    with compaction_lock(tmp_path) as got:
        assert got
        line = _one_error_line(runner.invoke(app, ["store", "compact", str(tmp_path)]))
        assert "another compaction" in line
