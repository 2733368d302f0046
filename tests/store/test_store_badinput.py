"""Damaged stores: each bad file gives a clear error naming it; skip_bad / --skip-bad reads the rest."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from store_rows import ENCODER, make_table, set_fields
from typer.testing import CliRunner

from annotate.cli import app
from schemas import META_SCHEMA_VERSION, SCHEMA_VERSION
from store import BadShardError, MissingKeysError, StoreError, StoreMismatchError, StoreWriter, open_store, pending

DIM = 8
SHARD = "shards/part-r1-000001.parquet"
SID = set_fields()["annotation_set"]


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("pristine")
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    for s in range(3):
        w.write(make_table([f"k{s}-{i}" for i in range(10)], DIM))
    return root


@pytest.fixture
def root(pristine, tmp_path) -> Path:
    copy = tmp_path / "store"
    shutil.copytree(pristine, copy)
    return copy


def edit_manifest(root: Path, fn) -> None:
    path = root / "manifest.json"
    data = json.loads(path.read_text())
    fn(data)
    path.write_text(json.dumps(data))


def relist(root: Path, file: str) -> None:
    """Make the manifest's entry for ``file`` agree with the file's size and rows (a consistent lie)."""
    size, rows = (root / file).stat().st_size, pq.ParquetFile(root / file).metadata.num_rows

    def fix(data):
        for e in data["shards"]:
            if e["file"] == file:
                e["size"], e["rows"] = size, rows
    edit_manifest(root, fix)


def count(st) -> int:
    return st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py()


def truncate(root):
    p = root / SHARD
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])


def garbage_same_size(root):
    p = root / SHARD
    p.write_bytes(b"x" * p.stat().st_size)


def foreign_parquet(root):
    pq.write_table(pa.table({"key": [f"f{i}" for i in range(10)], "x": list(range(10))}), root / SHARD)
    relist(root, SHARD)


def newer_shard_schema(root):
    t = pq.read_table(root / SHARD)
    md = dict(t.schema.metadata)
    md[META_SCHEMA_VERSION] = str(SCHEMA_VERSION + 1).encode()
    pq.write_table(t.replace_schema_metadata(md), root / SHARD)
    relist(root, SHARD)


def other_dim_shard(root):
    pq.write_table(make_table([f"d{i}" for i in range(10)], 16), root / SHARD)
    relist(root, SHARD)


def missing(root):
    (root / SHARD).unlink()


def escaping_path(root):
    edit_manifest(root, lambda d: d["shards"][1].update(file="../../etc/passwd"))


@pytest.mark.parametrize("damage, reason", [
    (truncate, "truncated or replaced"),
    (garbage_same_size, "not a readable Parquet file"),
    (foreign_parquet, "foreign Parquet file"),
    (newer_shard_schema, f"schema version {SCHEMA_VERSION + 1}"),
    (other_dim_shard, "embedding size 16 differs from the store's 8"),
    (missing, "listed in the manifest but missing"),
    (escaping_path, "leaves the store folder"),
])
def test_bad_shard_is_named_and_skippable(root, damage, reason):
    damage(root)
    with pytest.raises(BadShardError) as err:
        open_store(root)
    assert reason in str(err.value) and "skip_bad" in str(err.value)
    with pytest.raises(BadShardError):
        pending(root, ["k0-1"], SID)
    st = open_store(root, skip_bad=True)
    assert len(st.skipped) == 1 and reason in st.skipped[0]
    assert count(st) == 20
    assert st.lookup(["k0-1", "k2-9"])["present"].all()
    assert pending(root, ["k0-1", "k1-1", "k2-1"], SID, skip_bad=True) == ["k1-1"]


@pytest.mark.parametrize("content", [b"{\"format\": \"realad-store\", \"shards\": [", b"\x00\xff garbage", b""])
def test_corrupt_manifest_is_named_and_recoverable(root, content):
    (root / "manifest.json").write_bytes(content)
    with pytest.raises(StoreError, match="manifest.json: corrupt manifest"):
        open_store(root)
    st = open_store(root, skip_bad=True)
    assert "manifest.json" in st.skipped[0] and "recovered" in st.skipped[0]
    assert count(st) == 30 and st.embedding_dim == DIM and st.encoder_id == ENCODER
    with pytest.raises(StoreError, match="corrupt manifest"):  # writers never replace what they cannot read
        StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r2")
    assert (root / "manifest.json").read_bytes() == content


def test_foreign_or_malformed_manifest(root):
    (root / "manifest.json").write_text(json.dumps({"hello": 1}))
    with pytest.raises(StoreError, match="not a realad store manifest"):
        open_store(root)
    edit_manifest_text = {"format": "realad-store", "manifest_version": 1, "schema_version": SCHEMA_VERSION, "embedding_dim": 8,
                          "encoder_id": ENCODER, "shards": [{"file": 3}]}
    (root / "manifest.json").write_text(json.dumps(edit_manifest_text))
    with pytest.raises(StoreError, match="shard entry 0 is malformed"):
        open_store(root)


def test_manifest_from_a_newer_version_is_refused_even_with_skip_bad(root):
    edit_manifest(root, lambda d: d.update(schema_version=SCHEMA_VERSION + 1))
    for skip in (False, True):
        with pytest.raises(StoreMismatchError, match=f"schema_version {SCHEMA_VERSION + 1}.*Upgrade"):
            open_store(root, skip_bad=skip)


def test_cli_reports_bad_files_and_skips_them(root):
    truncate(root)
    runner = CliRunner()
    res = runner.invoke(app, ["query", str(root), "SELECT count(*) AS n FROM annotations", "--format", "json"])
    assert res.exit_code == 2 and SHARD in res.output and "Traceback" not in res.output
    res = runner.invoke(app, ["query", str(root), "SELECT count(*) AS n FROM annotations", "--format", "json", "--skip-bad"])
    assert res.exit_code == 0, res.output
    assert f"warning: skipped {SHARD}: truncated" in res.stderr
    assert json.loads(res.stdout) == [{"n": 20}]
    for cmd in (["stats", str(root), "--skip-bad"], ["show", str(root), "k0-1", "--skip-bad"],
                ["store", "compact", str(root), "--skip-bad"]):
        res = runner.invoke(app, cmd)
        assert res.exit_code == 0 and "warning: skipped" in res.stderr, (cmd, res.output)
    # compaction with --skip-bad left the bad entry listed and its file untouched
    with pytest.raises(BadShardError, match="truncated"):
        open_store(root)


def test_every_shard_bad_leaves_an_empty_readable_store(root):
    for p in (root / "shards").iterdir():
        p.unlink()
    st = open_store(root, skip_bad=True)
    assert len(st.skipped) == 3 and count(st) == 0
    got = st.lookup(["k0-1", "k1-2"], missing="mask")
    assert not got["present"].any() and (got["command_index"] == -1).all()
    assert got["strategy_embedding"].shape == (2, DIM) and not got["strategy_embedding"].any()
    with pytest.raises(MissingKeysError, match="2 of 2 keys .* empty"):
        st.lookup(["k0-1", "k1-2"])
