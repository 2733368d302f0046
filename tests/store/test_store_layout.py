"""The store's layout in one place, its version policy, typed run records, and `Store.get` for one key."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from store_rows import ENCODER, make_table, set_fields

import store
import store.manifest as layout
from store.errors import MissingKeysError, StoreMismatchError
from store.manifest import read_feature_manifest
from store.memory import _feature_dir, add_features
from store.runs import RunRecord, read_run_record
from store.writer import StoreWriter

REPO = Path(__file__).resolve().parents[2]
DIM = 8
KEYS = [f"k{i}" for i in range(5)]


@pytest.fixture()
def two_sets(tmp_path):
    root = tmp_path / "st"
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS, DIM, invalid=["k1"], run_id="r1"))
    w.write(make_table(KEYS[:2], DIM, salt="b", model_id="other/model", run_id="r2"))
    w.write(make_table(["k0"], DIM, salt="newer", run_id="r3"))  # shadows r1's k0 in the first set
    return root


def test_every_store_path_is_named_beside_the_manifest_and_drawn_in_the_readme_and_docs():
    trees = [(REPO / doc).read_text().split("<!-- store-tree -->")[1].split("```")[1]
             for doc in ("README.md", "docs/store.md")]
    assert trees[0] == trees[1], "README.md and docs/store.md draw different store trees"
    for name in ("MANIFEST_NAME", "LOCK_NAME", "SHARD_DIR", "COMPACT_LOCK_NAME", "RUNS_DIR", "REFERENCE_FILE",
                 "FEATURES_DIR"):
        value = getattr(layout, name)
        assert value in layout.__doc__ and value in trees[0], name
        assert name in layout.__doc__, name
    import store.memory
    import store.orphans
    import store.references
    import store.runs

    # one definition: the other modules take theirs from store.manifest
    assert store.runs.RUNS_DIR is layout.RUNS_DIR and store.memory.FEATURES_DIR is layout.FEATURES_DIR
    assert store.references.REFERENCE_FILE is layout.REFERENCE_FILE
    assert store.orphans.COMPACT_LOCK_NAME is layout.COMPACT_LOCK_NAME


def test_an_older_schema_names_the_upgrade_command_and_a_newer_one_the_package(two_sets):
    path = two_sets / layout.MANIFEST_NAME
    data = json.loads(path.read_text())
    path.write_text(json.dumps(dict(data, schema_version=0)))
    with pytest.raises(StoreMismatchError, match=rf"schema_version 0, older .*`realad store upgrade {two_sets}`"):
        store.open_store(two_sets)
    path.write_text(json.dumps(dict(data, schema_version=data["schema_version"] + 1)))
    with pytest.raises(StoreMismatchError, match="newer version.*Upgrade realad-annotate"):
        store.open_store(two_sets)


def test_both_manifests_carry_the_same_tag_style_and_old_feature_manifests_are_read(tmp_path, two_sets):
    assert {"format", "manifest_version"} <= set(json.loads((two_sets / layout.MANIFEST_NAME).read_text()))
    add_features(two_sets, KEYS, np.eye(5, 3, dtype=np.float32) + 0.1)
    folder = _feature_dir(two_sets, "default")
    written = json.loads((folder / "manifest.json").read_text())
    assert written["format"] == layout.FEATURES_FORMAT and written["manifest_version"] == 1
    old = {k: v for k, v in written.items() if k != "manifest_version"}
    (folder / "manifest.json").write_text(json.dumps(dict(old, format="realad.features/1")))
    assert read_feature_manifest(folder).rows == 5  # a feature set written before the change
    (folder / "manifest.json").write_text(json.dumps(dict(written, manifest_version=2)))
    with pytest.raises(ValueError, match="manifest_version 2: written by a newer version"):
        read_feature_manifest(folder)


def test_run_record_round_trips_with_its_extra_fields(tmp_path):
    rec = RunRecord(run_id="r9", status="finished", config={"limit": 3}, summary={"run_id": "r9"},
                    replayed_from="r8", overrides=["limit"], extra={"cluster": {"nodes": 2}})
    path = rec.write(tmp_path)
    assert path == tmp_path / layout.RUNS_DIR / "r9.json"
    data = json.loads(path.read_text())
    assert data["cluster"] == {"nodes": 2} and data["replayed_from"] == "r8" and "extra" not in data
    back = read_run_record(path)
    assert (back.run_id, back.status, back.config, back.overrides, back.extra) == \
        ("r9", "finished", {"limit": 3}, ["limit"], {"cluster": {"nodes": 2}})


def test_store_get_returns_every_row_of_a_key_as_dicts(two_sets):
    first, other = set_fields()["annotation_set"], set_fields(model_id="other/model")["annotation_set"]
    with store.open_store(two_sets) as st:
        rows = st.get("k0")
        assert [(r["annotation_set"], r["run_id"], r["shadowed"]) for r in rows] == \
            sorted([(first, "r3", False), (first, "r1", True), (other, "r2", False)], key=lambda t: (t[0], t[2]))
        assert rows[0]["strategy_text"].startswith("Drive carefully near k0")
        only = st.get("k1", annotation_set=first)
        assert len(only) == 1 and only[0]["strategy_valid"] is False and only[0]["strategy_raw"] == ["", " "]
        with pytest.raises(MissingKeysError, match="'nope' is not in store") as info:
            st.get("nope")
        assert isinstance(info.value, KeyError) and info.value.missing == ["nope"]
        with pytest.raises(KeyError, match="annotation set"):
            st.get("k4", annotation_set=other)  # stored, but not in that set
    # `realad show --json` prints exactly these rows
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    r = subprocess.run([sys.executable, "-m", "annotate.cli", "show", str(two_sets), "k0", "--json"],
                       capture_output=True, text=True, env=env, cwd=REPO)
    assert r.returncode == 0, r.stderr
    shown = json.loads(r.stdout)
    assert [(s["annotation_set"], s["run_id"]) for s in shown] == [(x["annotation_set"], x["run_id"]) for x in rows]
