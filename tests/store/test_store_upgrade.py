"""``realad store upgrade`` (store.upgrade): a schema-1 store is refused with the command, then rewritten
to the current schema without losing or changing a row, its set ids kept."""
from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest
from store_rows import ENCODER, make_table
from typer.testing import CliRunner

from annotate.cli import app
from schemas import SCHEMA_VERSION
from store import StoreMismatchError, StoreWriter, open_store
from store.upgrade import upgrade

V2_COLUMNS = ("image_policy", "strategy_finish", "command_finish")


def make_v1_store(root, keys, dim=8):
    """A store as schema 1 wrote it: the current writer's shards without the columns schema 2 added."""
    w = StoreWriter(root, embedding_dim=dim, encoder_id=ENCODER, run_id="old")
    for part in (keys[: len(keys) // 2], keys[len(keys) // 2:]):
        w.write(make_table(part, dim, invalid=part[:1]))
    manifest = json.loads((root / "manifest.json").read_text())
    for e in manifest["shards"]:
        path = root / e["file"]
        t = pq.read_table(path)
        t = t.drop_columns(list(V2_COLUMNS)).replace_schema_metadata({**t.schema.metadata, b"realad.schema_version": b"1"})
        pq.write_table(t, path)
        e["size"] = path.stat().st_size
    manifest["schema_version"] = 1
    for info in manifest["annotation_sets"].values():
        info.pop("image_policy")
    (root / "manifest.json").write_text(json.dumps(manifest))


def test_an_older_store_is_refused_with_the_upgrade_command_then_upgraded_row_for_row(tmp_path):
    root = tmp_path / "store"
    keys = [f"k{i:03d}" for i in range(40)]
    make_v1_store(root, keys)
    with pytest.raises(StoreMismatchError, match=r"realad store upgrade .*store"):
        open_store(root)
    before = {}
    for e in json.loads((root / "manifest.json").read_text())["shards"]:
        for r in pq.read_table(root / e["file"]).to_pylist():
            before[r["key"]] = r
    sets_before = set(json.loads((root / "manifest.json").read_text())["annotation_sets"])
    run = CliRunner().invoke(app, ["store", "upgrade", str(root)])  # what the refusal names
    assert run.exit_code == 0, run.output
    done = json.loads(run.stdout)
    assert done["from_version"] == 1 and done["to_version"] == SCHEMA_VERSION
    assert done["rewritten_shards"] == 2 and done["rows"] == len(keys)
    with open_store(root) as st:
        assert {s["id"] for s in st.annotation_sets()} == sets_before
        assert all(s["image_policy"] == "frame" for s in st.annotation_sets())
        rows = st.sql("SELECT * EXCLUDE (strategy_embedding) FROM annotations ORDER BY key").to_pylist()
        emb = st.lookup(keys, columns=["strategy_embedding"], missing="mask")["strategy_embedding"]
    assert [r["key"] for r in rows] == keys
    for r in rows:
        old = before[r["key"]]
        assert all(r[c] == old[c] for c in old if c not in ("strategy_embedding", "created_at")), r["key"]
        assert r["image_policy"] == "frame"
        assert r["strategy_finish"] == [None] * len(r["strategy_raw"])
        assert r["command_finish"] == [None] * len(r["command_raw"])
    for i, k in enumerate(keys):
        if before[k]["strategy_embedding"] is not None:
            assert emb[i].tolist() == pytest.approx(before[k]["strategy_embedding"])
    # the old files are gone, the store takes new rows, and a second upgrade does nothing
    listed = {e["file"] for e in json.loads((root / "manifest.json").read_text())["shards"]}
    assert sorted(p.name for p in (root / "shards").glob("*.parquet")) == sorted(f.split("/")[-1] for f in listed)
    StoreWriter(root, embedding_dim=8, encoder_id=ENCODER, run_id="new").write(make_table(["z1"], 8))
    assert upgrade(root)["rewritten_shards"] == 0
    with open_store(root) as st:
        assert st.sql("SELECT count(*) AS n FROM annotations").column("n")[0].as_py() == len(keys) + 1
