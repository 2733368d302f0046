"""`realad query | show | stats | export | store compact` on a real store (CliRunner, one real subprocess)."""
from __future__ import annotations

import csv
import datetime as dt
import io
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from store_rows import ENCODER, expected_choices, expected_embedding, make_rows, make_table, set_fields
from typer.testing import CliRunner

from annotate.cli import app
from schemas import annotation_schema, rows_to_table
from store import StoreWriter, open_store

DIM = 8
KEYS = [f"scene-{i:03d}" for i in range(20)]
INVALID = ["scene-004", "scene-011"]
SID = set_fields()["annotation_set"]
SID2 = set_fields(model_id="other/model")["annotation_set"]
T0 = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)
runner = CliRunner()


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("store")
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS, DIM, invalid=INVALID, created_at=T0))
    retry = make_rows(["scene-004"], DIM, invalid=["scene-004"], created_at=T0 + dt.timedelta(days=1))
    retry[0].update(strategy_raw=["", " ", "Slow down."], strategy_seeds=[None, 7, 8], strategy_attempts=3,
                    strategy_error="too short", error="backend timeout")
    w.write(rows_to_table(retry, DIM, ENCODER))
    w.write(make_table(KEYS[:5], DIM, salt="m2", model_id="other/model", created_at=T0))
    return root


@pytest.fixture
def root(pristine, tmp_path) -> Path:
    shutil.copytree(pristine, tmp_path / "s")
    return tmp_path / "s"


def ok(args):
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    return res


def fails(args, *needles):
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    assert "Traceback" not in res.output and res.stderr.startswith("error: ")
    for n in needles:
        assert n in res.stderr, res.stderr
    return res


def test_query_formats(root, tmp_path):
    sql = f"SELECT key, speed, strategy_embedding FROM annotations WHERE annotation_set = '{SID}' ORDER BY key LIMIT 3"
    rows = json.loads(ok(["query", str(root), sql, "--format", "json"]).stdout)
    assert [r["key"] for r in rows] == KEYS[:3] and rows[0]["speed"] == expected_choices(KEYS[0])["speed"]
    np.testing.assert_allclose(rows[1]["strategy_embedding"], expected_embedding(KEYS[1], DIM), rtol=1e-6)
    table = ok(["query", str(root), sql]).stdout
    assert "scene-002" in table and f"... ({DIM})]" in table and "(3 rows)" in table
    out = tmp_path / "q.csv"
    ok(["query", str(root), sql, "--format", "csv", "--out", str(out)])
    parsed = list(csv.DictReader(io.StringIO(out.read_text())))
    assert [r["key"] for r in parsed] == KEYS[:3] and len(json.loads(parsed[0]["strategy_embedding"])) == DIM


def test_show_lists_every_set_and_every_attempt(root):
    text = ok(["show", str(root), "scene-004"]).stdout
    assert text.count("== annotation set") == 3  # the retry, the shadowed first answer, the other model's
    assert f"== annotation set {SID} (current)" in text and f"== annotation set {SID} (shadowed by a newer row)" in text
    assert "attempt 3 (seed 8):\n      Slow down." in text and "attempt 1 (greedy)" in text
    assert "ERROR backend timeout" in text and "error: too short" in text and "other/model" in text
    rows = json.loads(ok(["show", str(root), "scene-004", "--json"]).stdout)
    assert [r["strategy_seeds"] for r in rows if r["annotation_set"] == SID] == [[None, 7, 8], [None, 7]]
    fails(["show", str(root), "nope"], "'nope' is not in store", "20 keys")


def test_stats(root):
    s = json.loads(ok(["stats", str(root), "--json"]).stdout)
    assert (s["rows"], s["shadowed"], s["keys"]) == (26, 1, 20)
    sets = {a["id"]: a for a in s["annotation_sets"]}
    a = sets[SID]
    assert (a["rows"], a["stored_rows"]) == (20, 21) and a["strategy_valid"] == pytest.approx(18 / 20) and a["errors"] == 1
    assert a["attempts"]["strategy_attempts"] == {"prompt": "paper_strategy", "histogram": {"1": 18, "2": 1, "3": 1}}
    speeds = [expected_choices(k)["speed"] for k in KEYS if k not in INVALID]
    assert a["commands"]["speed"] == {o: speeds.count(o) for o in ("ACCELERATE", "DECELERATE", "MAINTAIN_SPEED")} | {"(invalid)": 2}
    assert {"kind": "error", "message": "backend timeout", "count": 1} in a["failures"]
    assert {"kind": "command", "message": "no Direction Control line", "count": 2} in a["failures"]
    assert sets[SID2]["rows"] == 5 and s["shards"]["count"] == 3
    text = ok(["stats", str(root)]).stdout
    assert "most frequent failures" in text and "strategy 90.0%" in text and "other/model" in text


def test_export_jsonl_and_parquet(root, tmp_path):
    out = tmp_path / "e.jsonl"
    ok(["export", str(root), "--format", "jsonl", "--out", str(out), "--annotation-set", SID[:8]])
    rows = [json.loads(line) for line in out.read_text().splitlines()]
    assert [r["key"] for r in rows] == KEYS and {r["annotation_set"] for r in rows} == {SID}
    assert next(r for r in rows if r["key"] == "scene-004")["strategy_attempts"] == 3  # newest only
    pout = tmp_path / "e.parquet"
    ok(["export", str(root), "--format", "parquet", "--out", str(pout)])
    t = pq.read_table(pout)
    want = annotation_schema(DIM, ENCODER)
    assert t.num_rows == 25 and t.schema.equals(want) and t.schema.metadata == want.metadata
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".tmp-")] == []
    fails(["export", str(root), "--format", "xml", "--out", str(pout)], "--format")
    fails(["export", str(root), "--format", "jsonl", "--out", str(out), "--annotation-set", "zzz"], "not in store")


def test_store_compact(root):
    res = json.loads(ok(["store", "compact", str(root)]).stdout)
    assert res["dropped_rows"] == 1 and res["rows_after"] == 25
    assert open_store(root).sql("SELECT count(*) AS n FROM annotations_all")["n"][0].as_py() == 25


def test_errors_exit_2_without_traceback(root, tmp_path):
    fails(["query", str(root), "SELEC nonsense"], "query failed")
    fails(["query", str(tmp_path / "nowhere"), "SELECT 1"], "no such store")
    fails(["query", str(root), "SELECT 1", "--format", "yaml"], "--format")
    fails(["stats", str(tmp_path)], "no manifest.json")
    fails(["store", "compact", str(tmp_path / "nowhere")], "no store to compact")


def test_real_subprocess(root):
    exe = Path(sys.executable).with_name("realad")
    env = {**os.environ, "PYTHONWARNINGS": "error::DeprecationWarning"}
    res = subprocess.run([str(exe), "query", str(root), "SELECT count(DISTINCT key) AS n FROM annotations", "--format", "json"],
                         capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == [{"n": 20}]
    res = subprocess.run([str(exe), "show", str(root), "missing-key"], capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith("error: ") and "Traceback" not in res.stderr
