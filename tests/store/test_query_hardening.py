"""What a store query may do (issue 18, items 1, 6, 7, 16, 19, 20): DuckDB's own parser decides
which statements run, the connection cannot open a local file whatever the text, no extension is
ever fetched, bad arguments get one line. Real DuckDB, real Parquet, real CLI, a real HTTP server."""
from __future__ import annotations

import http.server
import os
import random
import subprocess
import sys
import threading
from pathlib import Path

import pytest
from cli_checks import files_of, one_error_line
from store_rows import write_small_store
from typer.testing import CliRunner

from annotate.cli import app
from store import StoreError, open_store

runner = CliRunner()
DIM = 8
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def small_store(tmp_path) -> Path:
    return write_small_store(tmp_path / "store", DIM)




def _shard(root: Path) -> Path:
    return sorted((root / "shards").glob("*.parquet"))[0]


# -- item 1: EXPLAIN ANALYZE COPY rewrote a shard ----------------------------------------------------------

@pytest.mark.parametrize("template", [
    "EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
    "explain analyse COPY (SELECT 42 AS x) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
    "EXPLAIN (ANALYZE) COPY (SELECT 42 AS x) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
    "EXPLAIN /* note */ (ANALYZE, FORMAT json) COPY (SELECT 42 AS x) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
    "EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{dotdot}' (FORMAT csv, USE_TMP_FILE false)",
    "SELECT 1; EXPLAIN ANALYZE COPY (SELECT 42 AS x) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
    "COPY (PIVOT annotations ON speed USING count(*)) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
])
def test_explain_analyze_copy_cannot_rewrite_a_shard(small_store, template):
    shard = _shard(small_store)
    sql = template.format(shard=shard, dotdot=small_store / "shards" / ".." / "shards" / shard.name)
    before = files_of(small_store)
    line = one_error_line(runner.invoke(app, ["query", str(small_store), sql]))
    assert "refused" in line and "COPY" in line, line
    with open_store(small_store) as st, pytest.raises(StoreError, match="refused"):
        st.sql(sql)
    assert files_of(small_store) == before
    ok = runner.invoke(app, ["query", str(small_store), "SELECT count(*) AS n FROM annotations", "--format", "csv"])
    assert ok.exit_code == 0 and ok.stdout == "n\n16\n", ok.output


def test_the_connection_itself_cannot_write_or_list_local_files_whatever_the_text(small_store, tmp_path):
    """The statement check aside, the confined connection opens no local file: the shards are read
    through a read-only file system of ours, and DuckDB's LocalFileSystem is off."""
    shard, before = _shard(small_store), files_of(small_store)
    with open_store(small_store) as st:
        con = st.connection()  # bypasses check_statements on purpose
        for sql in (f"COPY (SELECT 42 AS x) TO '{shard}' (FORMAT csv, USE_TMP_FILE false)",
                    f"COPY (SELECT 42 AS x) TO 'realadstore://{shard}' (FORMAT csv, USE_TMP_FILE false)",
                    f"COPY (SELECT 1 AS x) TO '{tmp_path / 'x.csv'}'", f"SELECT * FROM glob('{small_store}/*')",
                    "SELECT * FROM read_text('realadstore:///etc/hostname')"):
            with pytest.raises(Exception) as exc:
                con.execute(sql)
            assert "ermission" in str(exc.value) or "read-only" in str(exc.value), (sql, exc.value)
        assert con.sql("SELECT count(*) FROM annotations").fetchall() == [(16,)]
    assert files_of(small_store) == before and not (tmp_path / "x.csv").exists()


@pytest.mark.parametrize("sql, rows", [
    ("SELECT count(*) AS n FROM annotations", 1), ("FROM annotations SELECT key LIMIT 3", 3), ("VALUES (1), (2)", 2),
    ("WITH a AS (SELECT key FROM annotations) SELECT count(*) FROM a", 1),
    ("EXPLAIN SELECT key FROM annotations", 1), ("EXPLAIN ANALYZE SELECT count(*) FROM annotations", 1),
    ("DESCRIBE annotations", None), ("SUMMARIZE SELECT speed FROM annotations", 1), ("SHOW TABLES", None),
    ("UNPIVOT (SELECT key, speed, direction FROM annotations) ON speed, direction INTO NAME c VALUE v", 32),
    ("SELECT 1 -- a trailing comment", 1),
])
def test_reading_statements_run(small_store, sql, rows):
    with open_store(small_store) as st:
        got = st.sql(sql)
    assert rows is None or got.num_rows == rows


@pytest.mark.parametrize("sql, kind", [
    ("CREATE TEMP TABLE t AS SELECT 1", "CREATE"), ("SET threads = 1", "SET"), ("PRAGMA version", "PRAGMA"),
    ("CALL pragma_version()", "CALL"), ("CHECKPOINT", "CALL"), ("INSERT INTO annotations SELECT * FROM annotations", "INSERT"),
    ("CREATE TABLE t AS PIVOT annotations ON speed USING count(*)", "CREATE (with a PIVOT inside)"),
    ("EXPLAIN CREATE TABLE t AS SELECT 1", "EXPLAIN of a CREATE"), ("VACUUM", "VACUUM"),
])
def test_statements_that_do_not_only_read_are_refused_in_one_line(small_store, sql, kind):
    line = one_error_line(runner.invoke(app, ["query", str(small_store), sql]))
    assert f"refused {kind} statement" in line and "--allow-files" in line, line


# -- item 20: PIVOT was a "MULTI statement"; UPDATE EXTENSIONS a "29 is not a valid StatementType" ------------

def test_pivot_runs(small_store):
    result = runner.invoke(app, ["query", str(small_store), "PIVOT annotations ON speed USING count(*)", "--format", "csv"])
    assert result.exit_code == 0, result.output
    header = result.stdout.splitlines()[0].split(",")
    assert "key" in header and len(result.stdout.splitlines()) == 17
    for sql in ("EXPLAIN PIVOT annotations ON speed USING count(*)",
                "SELECT count(*) AS n FROM (PIVOT annotations ON speed USING count(*) GROUP BY key)"):
        assert runner.invoke(app, ["query", str(small_store), sql]).exit_code == 0, sql


@pytest.mark.parametrize("allow", [[], ["--allow-files"]])
def test_update_extensions_gets_a_clear_refusal(small_store, allow):
    line = one_error_line(runner.invoke(app, ["query", str(small_store), "UPDATE EXTENSIONS", *allow]))
    assert "refused UPDATE_EXTENSIONS statement" in line and "StatementType" not in line, line


# -- item 6: the working directory's .tmp/ was allowed -----------------------------------------------------

def test_the_working_directorys_tmp_folder_is_not_reachable(small_store, tmp_path, monkeypatch):
    work = tmp_path / "work"
    (work / ".tmp").mkdir(parents=True)
    (work / ".tmp" / "x").write_text("secret")
    monkeypatch.chdir(work)
    for sql in ("SELECT content FROM read_text('.tmp/x')", "SELECT * FROM glob('.tmp/*')",
                "SELECT content FROM read_text('.tmp/x') UNION ALL SELECT 'y'"):
        result = runner.invoke(app, ["query", str(small_store), sql])
        assert result.exit_code == 2 and "secret" not in result.output and "x" not in result.stdout, (sql, result.output)
    with open_store(small_store) as st:
        con = st.connection()
        with pytest.raises(Exception):
            con.execute(f"COPY (SELECT 1 AS a) TO '{work / '.tmp' / 'out.csv'}'")
        assert con.sql("SELECT current_setting('temp_directory')").fetchall() == [("",)]
    assert sorted(p.name for p in (work / ".tmp").iterdir()) == ["x"]


# -- item 7: --allow-files sent INSTALL requests ---------------------------------------------------------

@pytest.fixture()
def http_server():
    """A local HTTP server that counts the requests it gets (stopped after the test)."""
    hits: list[str] = []

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802 (the stdlib's name)
            hits.append(self.path)
            self.send_response(404)
            self.end_headers()

        def log_message(self, *args):
            pass

    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}", hits
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


@pytest.mark.parametrize("allow", [[], ["--allow-files"]])
def test_no_extension_is_installed_or_loaded_in_any_mode(small_store, http_server, allow):
    url, hits = http_server
    for sql in (f"INSTALL httpfs FROM '{url}'", f"FORCE INSTALL httpfs FROM '{url}'", "INSTALL httpfs", "LOAD httpfs",
                "SELECT 1; INSTALL httpfs FROM '" + url + "'"):
        line = one_error_line(runner.invoke(app, ["query", str(small_store), sql, *allow]))
        assert "refused LOAD statement" in line and "extensions never install" in line, line
    result = runner.invoke(app, ["query", str(small_store), f"SELECT * FROM '{url}/x.parquet'", *allow])
    assert result.exit_code == 2
    assert hits == []
    with open_store(small_store, allow_files=bool(allow)) as st:
        settings = dict(st.connection().sql(
            "SELECT name, value FROM duckdb_settings() WHERE name IN ('autoinstall_known_extensions', "
            "'autoload_known_extensions', 'allow_extension_repositories', 'lock_configuration')").fetchall())
    assert settings == {"autoinstall_known_extensions": "false", "autoload_known_extensions": "false",
                        "allow_extension_repositories": "forbidden", "lock_configuration": "true"}


def test_shard_files_serve_right_bytes_to_threads_sharing_one_handle(tmp_path):
    """DuckDB calls seek then read on one handle from several threads: each keeps its own position."""
    from store.confine import ShardFiles

    data = os.urandom(1 << 20)
    (tmp_path / "s.parquet").write_bytes(data)
    fs = ShardFiles([str(tmp_path / "s.parquet")])
    fh = fs.open(ShardFiles.name_of(str(tmp_path / "s.parquet")), "rb")
    bad: list[int] = []

    def reader(seed: int) -> None:
        rng = random.Random(seed)
        for _ in range(2000):
            at, n = rng.randrange(len(data)), rng.randrange(1, 9000)
            fh.seek(at)
            if fh.read(n) != data[at:at + n]:
                bad.append(at)

    threads = [threading.Thread(target=reader, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert bad == []
    for mode in ("wb", "ab", "r+b"):
        with pytest.raises(PermissionError, match="read-only"):
            fs.open(ShardFiles.name_of(str(tmp_path / "s.parquet")), mode)
    with pytest.raises(PermissionError, match="not a shard"):
        fs.open(f"realadstore://{tmp_path / 'other.parquet'}", "rb")


# -- item 16: non-UTF-8 arguments got a TypeError ------------------------------------------------------

@pytest.mark.parametrize("args", [["query", "{store}", b"SELECT \xff"], ["search", "{store}", b"brake \xff"],
                                  ["search", "{store}", "brake", "--where", b"key = '\xfe'"]])
def test_non_utf8_arguments_get_one_line(small_store, args):
    argv = [a.replace("{store}", str(small_store)) if isinstance(a, str) else a for a in args]
    result = subprocess.run([sys.executable, "-c", "from annotate.cli import main; main()", *argv], capture_output=True,
                            env={**os.environ, "PYTHONPATH": str(ROOT), "HF_HUB_OFFLINE": "1"}, timeout=300)
    err = result.stderr.decode("utf-8", "replace").strip().splitlines()
    assert result.returncode == 2 and len(err) == 1 and "Traceback" not in err[0], result.stderr.decode("utf-8", "replace")
    assert "not valid UTF-8" in err[0] and ("0xff" in err[0] or "0xfe" in err[0]), err


# -- item 19: a predicate could leave its parentheses ---------------------------------------------------

@pytest.fixture()
def two_sets(tmp_path) -> Path:
    from store_rows import make_table

    from store import StoreWriter

    root = tmp_path / "two"
    w = StoreWriter(root, embedding_dim=DIM, encoder_id="test/encoder", run_id="r1")
    w.write(make_table([f"a{i}" for i in range(6)], DIM, model_id="model/A"))
    w.write(make_table([f"b{i}" for i in range(4)], DIM, model_id="model/B"))
    return root


@pytest.mark.parametrize("where", ["true) OR (true", "true) UNION SELECT key FROM annotations WHERE (true",
                                   "key = 'a1') OR (key <> ''", "true) --", "(true"])
def test_a_predicate_cannot_leave_its_parentheses(two_sets, where):
    from store.dataloader import AnnotationDataset
    from store.errors import PredicateError
    from store.selection import selected_keys

    with open_store(two_sets) as st:
        sid = st.resolve_set("model_id = 'model/A'")
        with pytest.raises(PredicateError, match="one boolean expression"):
            selected_keys(st.connection(), where, sid)
        with pytest.raises(PredicateError, match="one boolean expression"):
            st.lookup(["a1"], annotation_set=sid, where=where)
        with pytest.raises(PredicateError, match="one boolean expression"):
            st.resolve_set("model_id = 'model/A') OR (model_id <> ''")
    with pytest.raises(PredicateError, match="one boolean expression"):
        AnnotationDataset(two_sets, ["a1"], annotation_set=sid, where=where, missing="mask")
    line = one_error_line(runner.invoke(app, ["search", str(two_sets), "brake", "--annotation-set", sid, "--where", where]))
    assert "one boolean expression" in line, line


def test_a_balanced_predicate_selects_only_rows_of_its_set(two_sets):
    from store.selection import selected_keys

    with open_store(two_sets) as st:
        sid = st.resolve_set("model_id = 'model/A'")
        for where in ("(true) OR (true)", "key LIKE 'b%' OR true", "key IN (SELECT key FROM annotations_all)",
                      "true -- a trailing comment"):
            keys = sorted(selected_keys(st.connection(), where, sid).to_pylist())
            assert keys == [f"a{i}" for i in range(6)], (where, keys)
        assert st.lookup(["a1", "b1"], annotation_set=sid, where="key <> ')'", missing="mask")["present"].tolist() == [True, False]


def test_a_shard_removed_after_the_store_was_opened_is_named(small_store):
    with open_store(small_store) as st:
        assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == 16
        _shard(small_store).unlink()
        with pytest.raises(StoreError, match="vanished since the store was opened"):
            st.sql("SELECT count(*) AS n FROM annotations")
