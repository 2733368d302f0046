"""SQL selection in the planner's dataloader: ``where=`` on Store.lookup / AnnotationDataset /
WithAnnotations (with fork and spawn workers), ``annotation_set=`` predicates, and bad predicates.

Expected selections are recomputed from what ``store_rows`` wrote (not read back through DuckDB)."""
from __future__ import annotations

import datetime as dt

import numpy as np
import pyarrow as pa
import pytest
import torch
from store_rows import (
    ENCODER,
    expected_choices,
    expected_embedding,
    make_rows,
    make_table,
    set_fields,
)
from torch.utils.data import DataLoader, Dataset

from schemas import rows_to_table
from store import (
    AnnotationSetError,
    MissingKeysError,
    StoreError,
    StoreWriter,
    open_store,
)
from store.dataloader import AnnotationDataset, WithAnnotations, collate
from store.errors import PredicateError

DIM = 16
KEYS = [f"tok{i:04d}" for i in range(60)]
INVALID = ["tok0003", "tok0017", "tok0040"]
RETRIED = ["tok0005", "tok0021"]  # valid, but only on the second attempt
T0 = dt.datetime(2026, 3, 1, tzinfo=dt.timezone.utc)
FIRST_TRY = "command_valid AND strategy_attempts = 1"


def selected(key: str, where: str) -> bool:
    """What the predicates used below select, computed from store_rows' recipe."""
    first_try = key not in INVALID and key not in RETRIED
    if where == FIRST_TRY:
        return first_try
    if where == "direction = 'LEFT_TURN'":
        return key not in INVALID and expected_choices(key)["direction"] == "LEFT_TURN"
    raise AssertionError(where)


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    root = tmp_path_factory.mktemp("store")
    rows = make_rows(KEYS, DIM, invalid=INVALID, created_at=T0)
    for r in rows:
        if r["key"] in RETRIED:
            r.update(strategy_attempts=2, strategy_raw=["", r["strategy_text"]], strategy_seeds=[None, 3])
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(rows_to_table(rows[:30], DIM, ENCODER))
    w.write(rows_to_table(rows[30:], DIM, ENCODER))
    return root


@pytest.fixture(scope="module")
def two_sets(tmp_path_factory):
    root = tmp_path_factory.mktemp("two-sets")
    w = StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS, DIM, model_id="Qwen2.5-VL-7B", command_mode="free"))
    w.write(make_table(KEYS[:20], DIM, model_id="Qwen2.5-VL-7B", command_mode="constrained", salt="c"))
    return root


class VADLike(Dataset):  # module level: picklable under spawn
    def __init__(self, tokens):
        self.data_infos = [{"token": t} for t in tokens]

    def __len__(self):
        return len(self.data_infos)

    def __getitem__(self, i):
        return {"token": self.data_infos[i]["token"], "img": torch.zeros(2)}


def test_lookup_where_masks_rows_that_fail_the_predicate(store_path):
    with open_store(store_path) as st:
        for where in (FIRST_TRY, "direction = 'LEFT_TURN'"):
            got = st.lookup(KEYS + ["not-stored"], missing="mask", where=where)
            want = np.array([selected(k, where) for k in KEYS] + [False])
            assert 0 < want.sum() < len(KEYS)
            np.testing.assert_array_equal(got["present"], want)
            for i in np.flatnonzero(want):
                np.testing.assert_array_equal(got["strategy_embedding"][i], expected_embedding(KEYS[i], DIM))
            assert not got["strategy_embedding"][~want].any() and (got["command_index"][~want] == -1).all()
            # unselected keys are named under missing="error", with how many failed the predicate
            with pytest.raises(MissingKeysError) as err:
                st.lookup(KEYS + ["not-stored"], where=where)
            n_fail = len(KEYS) - int(want.sum())
            assert f"1 not stored, {n_fail} failing where={where!r}" in str(err.value)
            assert set(err.value.missing) == {k for k in KEYS if not selected(k, where)} | {"not-stored"}
        # the selected keys alone pass under missing="error"
        ok = [k for k in KEYS if selected(k, FIRST_TRY)]
        assert st.lookup(ok, where=FIRST_TRY)["present"].all()


def test_where_judges_the_current_row_not_an_older_one(tmp_path):
    """A key whose newest row fails the predicate is not selected, even if an older row passed it."""
    w = StoreWriter(tmp_path, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1")
    w.write(make_table(KEYS[:4], DIM, created_at=T0))
    w.write(make_table(KEYS[:2], DIM, invalid=KEYS[:2], created_at=T0 + dt.timedelta(days=1)))
    with open_store(tmp_path) as st:
        got = st.lookup(KEYS[:4], missing="mask", where="command_valid")
        assert got["present"].tolist() == [False, False, True, True]
        got = st.lookup(KEYS[:4], missing="mask", where="NOT command_valid")
        assert got["present"].tolist() == [True, True, False, False]


def test_a_predicate_that_selects_nothing(store_path):
    with open_store(store_path) as st:
        got = st.lookup(KEYS, missing="mask", where="strategy_attempts > 99")
        assert not got["present"].any() and not got["strategy_embedding"].any()
        with pytest.raises(MissingKeysError, match=r"60 failing where='strategy_attempts > 99'"):
            st.lookup(KEYS, where="strategy_attempts > 99")
    ds = AnnotationDataset(store_path, KEYS, missing="mask", where="strategy_attempts > 99")
    assert len(ds) == len(KEYS) and not any(bool(ds[i]["present"]) for i in range(len(ds)))


def test_a_wrong_column_gets_duckdbs_message_and_the_columns(store_path):
    with pytest.raises(PredicateError) as err:
        AnnotationDataset(store_path, KEYS, where="strategy_attempt = 1")  # sic: the column is strategy_attempts
    msg = str(err.value)
    assert isinstance(err.value, StoreError)
    assert "strategy_attempt" in msg and "Binder Error" in msg  # DuckDB's own words
    assert "Columns it may use:" in msg and "strategy_attempts" in msg and "command_valid" in msg
    assert "\n" not in msg  # one line, fit for `error: ...`
    for bad in ("command_valid AND", "speed = 'FAST' ; DROP VIEW annotations", "no_such_fn(key)"):
        with pytest.raises(PredicateError):
            AnnotationDataset(store_path, KEYS, where=bad)
    with open_store(store_path) as st:  # the failed predicates left the store's views intact
        assert st.sql("SELECT count(*) AS n FROM annotations")["n"][0].as_py() == len(KEYS)


def test_annotation_set_predicate_picks_exactly_one(two_sets):
    free = set_fields(model_id="Qwen2.5-VL-7B", command_mode="free")["annotation_set"]
    constrained = set_fields(model_id="Qwen2.5-VL-7B", command_mode="constrained")["annotation_set"]
    with open_store(two_sets) as st:
        assert st.resolve_set("model_id = 'Qwen2.5-VL-7B' AND command_mode = 'constrained'") == constrained
        assert st.resolve_set("command_mode = 'free'") == free
        assert st.resolve_set(constrained[:6]) == constrained  # ids and prefixes still work
        with pytest.raises(AnnotationSetError) as err:
            st.resolve_set("model_id = 'Qwen2.5-VL-7B'")
        assert "matches 2 annotation sets" in str(err.value)
        assert free in str(err.value) and constrained in str(err.value)
        with pytest.raises(AnnotationSetError, match="matches no annotation set") as err:
            st.resolve_set("model_id = 'MiniCPM'")
        assert free in str(err.value) and constrained in str(err.value)  # the candidates are listed
        with pytest.raises(PredicateError, match="Columns it may use: annotation_set, model_id"):
            st.resolve_set("modelid = 'x'")
        with pytest.raises(AnnotationSetError, match="'qwen-free' is not in store"):  # a word: a misspelt id
            st.resolve_set("qwen-free")
    ds = AnnotationDataset(two_sets, KEYS, annotation_set="command_mode = 'constrained'", missing="mask")
    assert [bool(ds[i]["present"]) for i in range(len(KEYS))] == [i < 20 for i in range(len(KEYS))]
    np.testing.assert_array_equal(ds[0]["strategy_embedding"].numpy(), expected_embedding(KEYS[0], DIM, "c"))
    with pytest.raises(AnnotationSetError, match="matches 2"):
        AnnotationDataset(two_sets, KEYS, annotation_set="backend = 'hf'")


@pytest.mark.parametrize("context", ["fork", pytest.param("spawn", marks=pytest.mark.slow)])  # spawn: fresh interpreters import torch
def test_with_annotations_where_under_workers(store_path, context):
    """The issue's example: first-try frames served, the rest masked, under num_workers=2."""
    ds = WithAnnotations(VADLike(KEYS), store_path, key_fn="nuscenes", where=FIRST_TRY, missing="mask")
    loader = DataLoader(ds, batch_size=7, num_workers=2, collate_fn=collate, multiprocessing_context=context)
    seen = {}
    for batch in loader:
        for i, tok in enumerate(batch["token"]):
            seen[tok] = (bool(batch["realad_present"][i]), batch["realad_strategy_embedding"][i].numpy())
    assert sorted(seen) == KEYS
    for tok, (present, emb) in seen.items():
        assert present == selected(tok, FIRST_TRY), tok
        if present:
            np.testing.assert_array_equal(emb, expected_embedding(tok, DIM))
        else:
            assert not emb.any()
    # the predicate ran once, in this process, before any worker: workers hold plain arrays
    assert ds.annotations.loaded_in_pid == __import__("os").getpid() and ds.annotations.where == FIRST_TRY


def test_same_items_with_and_without_where_for_selected_keys(store_path):
    """Selection changes which keys are present, never what a selected item holds."""
    plain = AnnotationDataset(store_path, KEYS, missing="mask")
    chosen = AnnotationDataset(store_path, KEYS, missing="mask", where=FIRST_TRY)
    assert set(plain.arrays) == set(chosen.arrays)
    for i, k in enumerate(KEYS):
        if selected(k, FIRST_TRY):
            a, b = plain[i], chosen[i]
            for name in a:
                assert (a[name] == b[name]) if isinstance(a[name], str) else torch.equal(a[name], b[name])


def reference_for(keys, *, agree_every=3):
    """A reference (annotate.reference's schema) whose direction agrees with the stored one for every
    ``agree_every``-th key and disagrees otherwise; the last key has no reference row."""
    from annotate.reference import SCHEMA

    rows = []
    for i, k in enumerate(keys[:-1]):
        stored = expected_choices(k)["direction"]
        other = next(d for d in ("LEFT_TURN", "RIGHT_TURN", "CONTINUE_STRAIGHT") if d != stored)
        rows.append({"key": k, "dataset": "nuscenes", "direction": stored if i % agree_every == 0 else other,
                     "lane": None, "speed": "MAINTAIN_SPEED", "emergency": "NO_ACTION", "lateral_offset_3s_m": 0.5 * i})
    return pa.Table.from_pylist(rows, schema=SCHEMA)


def test_where_over_reference_commands(tmp_path, tiny_encoder_dir):
    """A store holding reference commands: `direction = ref_direction` trains on agreeing frames only."""
    from typer.testing import CliRunner

    from annotate.cli import app
    from annotate.reference import write_reference
    from store.references import add_reference

    root = tmp_path / "store"
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1").write(make_table(KEYS, DIM, invalid=INVALID))
    ref = reference_for(KEYS)
    agree = {k for i, k in enumerate(KEYS[:-1]) if i % 3 == 0 and k not in INVALID}
    with pytest.raises(StoreError, match="more than once"):
        add_reference(root, pa.concat_tables([ref, ref.slice(0, 1)]))
    path = write_reference(ref, tmp_path / "ref.jsonl")
    r = CliRunner().invoke(app, ["store", "add-reference", str(root), str(path)])
    assert r.exit_code == 0, r.output
    assert f"{len(KEYS) - 1} of {len(KEYS)} current rows have a reference" in r.stdout
    ds = AnnotationDataset(root, KEYS, where="direction = ref_direction", missing="mask")
    assert {k for i, k in enumerate(KEYS) if bool(ds[i]["present"])} == agree
    with open_store(root) as st:
        assert "ref_direction" in st.reference_columns and "ref_lateral_offset_3s_m" in st.reference_columns
        got = st.sql("SELECT key, ref_lateral_offset_3s_m AS x FROM annotations_ref WHERE key = $k", {"k": KEYS[4]})
        assert got.to_pylist() == [{"key": KEYS[4], "x": 2.0}]
        with pytest.raises(PredicateError, match="ref_direction"):  # the column list names the reference's
            st.lookup(KEYS, where="direction = ref_directio")
    # a re-embedded store keeps the reference (it is keyed by frame, not by encoder)
    from store.reembed import reembed

    reembed(root, tmp_path / "re", str(tiny_encoder_dir), progress=False)
    again = AnnotationDataset(tmp_path / "re", KEYS, where="direction = ref_direction", missing="mask")
    assert {k for i, k in enumerate(KEYS) if bool(again[i]["present"])} == agree
    # without a reference, the ref_ columns do not exist and the error says which do
    with pytest.raises(PredicateError, match="Columns it may use:"):
        AnnotationDataset(_plain_store(tmp_path / "plain"), KEYS, where="direction = ref_direction")


def _plain_store(root):
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="r1").write(make_table(KEYS, DIM))
    return root
