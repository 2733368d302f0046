"""schemas: the command vocabulary's one-hot layout and the annotation table's Arrow schema."""
from __future__ import annotations

import datetime as dt

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import schemas
from schemas import annotation

# ----------------------------------------------------------------------------------- vocabulary


def test_onehot_layout_is_twelve_slots_in_category_order():
    assert schemas.ONEHOT_SIZE == 12
    assert schemas.ONEHOT_SLOTS == (
        ("direction", "LEFT_TURN"), ("direction", "RIGHT_TURN"), ("direction", "CONTINUE_STRAIGHT"),
        ("lane", "KEEP_LANE"), ("lane", "CHANGE_LANE_LEFT"), ("lane", "CHANGE_LANE_RIGHT"),
        ("speed", "ACCELERATE"), ("speed", "DECELERATE"), ("speed", "MAINTAIN_SPEED"),
        ("emergency", "EMERGENCY_BRAKE"), ("emergency", "PARK"), ("emergency", "NO_ACTION"),
    )


def test_prob_layout_adds_stop_to_speed_only():
    assert schemas.PROB_SIZE == 13
    assert schemas.PROB_OPTIONS["speed"] == schemas.OPTIONS["speed"] + ("STOP",)
    for cat in ("direction", "lane", "emergency"):
        assert schemas.PROB_OPTIONS[cat] == schemas.OPTIONS[cat]
    assert [s for s in schemas.PROB_SLOTS if s not in schemas.ONEHOT_SLOTS] == [("speed", "STOP")]


def test_onehot_of_one_choice():
    vec = schemas.onehot({"direction": "RIGHT_TURN", "lane": "KEEP_LANE", "speed": "MAINTAIN_SPEED",
                          "emergency": "PARK"})
    assert vec.dtype == np.int8
    assert vec.tolist() == [0, 1, 0, 1, 0, 0, 0, 0, 1, 0, 1, 0]


def test_all_combinations_are_81_unique_and_complete():
    combos = schemas.ALL_COMBINATIONS
    assert len(combos) == 81
    assert len({tuple(c.values()) for c in combos}) == 81
    assert all(list(c) == list(schemas.CATEGORIES) for c in combos)
    assert all(c[cat] in schemas.OPTIONS[cat] for c in combos for cat in schemas.CATEGORIES)
    assert len({schemas.onehot(c).tobytes() for c in combos}) == 81


@pytest.mark.parametrize("choice", schemas.ALL_COMBINATIONS[::7])
def test_onehot_and_choices_from_onehot_are_inverse(choice):
    vec = schemas.onehot(choice)
    assert vec.sum() == 4
    assert schemas.choices_from_onehot(vec) == choice
    assert schemas.choices_from_onehot(vec.tolist()) == choice  # any array-like
    idx = schemas.choice_indices(choice)
    assert all(schemas.OPTIONS[c][i] == choice[c] for c, i in zip(schemas.CATEGORIES, idx))


def test_onehot_refuses_unknown_or_missing_choices():
    good = dict(schemas.ALL_COMBINATIONS[0])
    with pytest.raises(ValueError):
        schemas.onehot({**good, "speed": "STOP"})  # STOP has no one-hot slot
    with pytest.raises(ValueError):
        schemas.onehot({**good, "direction": "KEEP_LANE"})
    missing = {k: v for k, v in good.items() if k != "lane"}
    with pytest.raises(KeyError):
        schemas.onehot(missing)


@pytest.mark.parametrize(
    "vec, message",
    [
        ([1, 0, 0] * 3, "12 slots"),
        ([0, 0, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0], "'direction'"),  # nothing hot
        ([1, 1, 0, 1, 0, 0, 1, 0, 0, 1, 0, 0], "'direction'"),  # two hot
        ([1, 0, 0, 1, 0, 0, 2, 0, 0, 1, 0, 0], "'speed'"),      # not a one
        ([1, 0, 0, 1, 0, 0, 1, 0, 0, 0, 0, -1], "'emergency'"),
    ],
)
def test_choices_from_onehot_names_the_bad_category(vec, message):
    with pytest.raises(ValueError, match=message):
        schemas.choices_from_onehot(np.array(vec, dtype=np.int8))


def _probs(**speed):
    base = {
        "direction": {"LEFT_TURN": 0.1, "RIGHT_TURN": 0.2, "CONTINUE_STRAIGHT": 0.7},
        "lane": {"KEEP_LANE": 0.5, "CHANGE_LANE_LEFT": 0.3, "CHANGE_LANE_RIGHT": 0.2},
        "speed": {"ACCELERATE": 0.1, "DECELERATE": 0.2, "MAINTAIN_SPEED": 0.3, "STOP": 0.4},
        "emergency": {"EMERGENCY_BRAKE": 0.0, "PARK": 0.0, "NO_ACTION": 1.0},
    }
    base["speed"].update(speed)
    return base


def test_probs_to_choices_counts_stop_as_deceleration():
    # STOP 0.4 + DECELERATE 0.2 = 0.6 beats MAINTAIN_SPEED 0.3
    assert schemas.probs_to_choices(_probs()) == {
        "direction": "CONTINUE_STRAIGHT", "lane": "KEEP_LANE", "speed": "DECELERATE", "emergency": "NO_ACTION"}
    # a confident STOP must never come out as ACCELERATE (the first option, by a tie of zeros)
    assert schemas.probs_to_choices(_probs(ACCELERATE=0.0, DECELERATE=0.0, MAINTAIN_SPEED=0.0, STOP=1.0))["speed"] \
        == "DECELERATE"
    # STOP does not help a deceleration that loses anyway
    assert schemas.probs_to_choices(_probs(ACCELERATE=0.7, DECELERATE=0.1, MAINTAIN_SPEED=0.1, STOP=0.1))["speed"] \
        == "ACCELERATE"


def test_probs_to_choices_ties_go_to_the_earlier_option():
    tie = _probs(ACCELERATE=0.35, DECELERATE=0.3, MAINTAIN_SPEED=0.35, STOP=0.0)
    tie["lane"] = {"KEEP_LANE": 0.2, "CHANGE_LANE_LEFT": 0.4, "CHANGE_LANE_RIGHT": 0.4}
    got = schemas.probs_to_choices(tie)
    assert got["speed"] == "ACCELERATE"
    assert got["lane"] == "CHANGE_LANE_LEFT"


def test_probs_vector_follows_prob_slots():
    p = _probs()
    vec = schemas.probs_vector(p)
    assert vec.dtype == np.float32 and vec.shape == (13,)
    for i, (cat, opt) in enumerate(schemas.PROB_SLOTS):
        assert vec[i] == np.float32(p[cat][opt])


def test_format_command_is_the_prompts_output_format():
    text = schemas.format_command(schemas.ALL_COMBINATIONS[0])
    assert text.splitlines() == ["Direction Control: LEFT_TURN", "Lane Management: KEEP_LANE",
                                 "Speed Control: ACCELERATE", "Emergency Control: EMERGENCY_BRAKE"]


# -------------------------------------------------------------------------------- annotation table

DIM = 8
PROMPT_SHA = "a" * 64


def _row(i: int = 0, **over) -> dict:
    choice = schemas.ALL_COMBINATIONS[i % 81]
    row = {
        "key": f"token{i}", "source": "folder", "image_path": f"/data/img{i}.jpg",
        "annotation_set": "set0", "model_id": "demo", "backend": "hf", "command_mode": "free",
        "strategy_prompt_id": "paper_strategy", "strategy_prompt_sha256": PROMPT_SHA,
        "command_prompt_id": "paper_command", "command_prompt_sha256": PROMPT_SHA,
        "encoder_id": "enc", "run_id": "run0",
        "strategy_text": "When driving in the current scenario, ...: slow down now.", "strategy_valid": True,
        "strategy_embedding": np.arange(DIM, dtype=np.float32) / DIM,
        **choice, "command_valid": True, "command_onehot": schemas.onehot(choice),
        "strategy_attempts": 1, "command_attempts": 2,
        "strategy_raw": ["s"], "command_raw": ["bad", "good"], "strategy_seeds": [None], "command_seeds": [None, 7],
    }
    row.update(over)
    return row


def test_rows_to_table_fills_optional_defaults():
    minimal = {k: v for k, v in _row().items() if k in {
        "key", "source", "image_path", "annotation_set", "model_id", "backend", "command_mode",
        "strategy_prompt_id", "strategy_prompt_sha256", "command_prompt_id", "command_prompt_sha256",
        "encoder_id", "run_id"}}
    t = schemas.rows_to_table([minimal], DIM)
    assert t.schema == schemas.annotation_schema(DIM)
    r = t.to_pylist()[0]
    assert r["strategy_valid"] is False and r["command_valid"] is False
    assert r["strategy_embedding"] is None and r["command_onehot"] is None and r["command_probs"] is None
    assert r["strategy_raw"] == [] and r["command_seeds"] == [] and r["strategy_attempts"] == 0
    assert r["direction"] is None and r["error"] is None
    assert r["created_at"].tzinfo is not None


def test_rows_to_table_rejects_a_wrong_embedding_size_naming_column_and_row():
    rows = [_row(0), _row(1, strategy_embedding=np.zeros(DIM + 1, dtype=np.float32))]
    with pytest.raises(ValueError, match=r"column 'strategy_embedding', row 1: expected 8 values, got 9"):
        schemas.rows_to_table(rows, DIM)


def test_rows_to_table_rejects_a_wrong_onehot_size():
    with pytest.raises(ValueError, match=r"column 'command_onehot', row 0: expected 12"):
        schemas.rows_to_table([_row(command_onehot=[1, 0, 0])], DIM)


def test_rows_to_table_rejects_unknown_columns():
    with pytest.raises(ValueError, match=r"row 1: unknown column\(s\) \['colour'\]"):
        schemas.rows_to_table([_row(0), _row(1, colour="red")], DIM)


def test_rows_to_table_rejects_missing_required_columns():
    rows = [_row(0), {k: v for k, v in _row(1).items() if k != "image_path"}]
    with pytest.raises(ValueError, match=r"column 'image_path' is required; missing in row\(s\) \[1\]"):
        schemas.rows_to_table(rows, DIM)


def test_rows_to_table_rejects_a_wrong_value_type_naming_the_column():
    with pytest.raises(ValueError, match=r"column 'strategy_attempts'"):
        schemas.rows_to_table([_row(strategy_attempts="two")], DIM)


def test_annotation_schema_refuses_a_bad_dimension():
    for bad in (0, -3, 2.5, "384"):
        with pytest.raises(ValueError, match="embedding_dim"):
            schemas.annotation_schema(bad)  # type: ignore[arg-type]


def test_table_survives_real_parquet_with_types_and_metadata(tmp_path):
    rows = [_row(i) for i in range(5)]
    rows[2] = _row(2, strategy_valid=False, strategy_embedding=None, strategy_error="bad opening",
                   command_valid=False, command_onehot=None, direction=None, lane=None, speed=None, emergency=None)
    created = dt.datetime(2025, 1, 2, 3, 4, 5, tzinfo=dt.timezone.utc)
    rows[3]["created_at"] = created
    table = schemas.rows_to_table(rows, DIM, encoder_id="enc")
    path = tmp_path / "shard.parquet"
    pq.write_table(table, path)
    back = pq.read_table(path)

    md = back.schema.metadata
    assert md[schemas.META_SCHEMA_VERSION] == str(schemas.SCHEMA_VERSION).encode()
    assert md[schemas.META_EMBEDDING_DIM] == b"8"
    assert md[schemas.META_ENCODER_ID] == b"enc"
    assert schemas.schema_embedding_dim(back.schema) == DIM

    assert back.schema.field("command_onehot").type == pa.list_(pa.int8(), 12)
    assert back.schema.field("strategy_embedding").type == pa.list_(pa.float32(), DIM)
    for name in ("source", "annotation_set", "model_id", "direction", "command_mode"):
        assert pa.types.is_dictionary(back.schema.field(name).type), name
    assert back.schema.field("created_at").type == pa.timestamp("us", tz="UTC")
    assert back.equals(table)

    got = back.to_pylist()
    assert got[0]["command_onehot"] == schemas.onehot(schemas.ALL_COMBINATIONS[0]).tolist()
    assert got[2]["command_onehot"] is None and got[2]["strategy_embedding"] is None
    assert got[3]["created_at"] == created
    assert got[1]["command_seeds"] == [None, 7]
    emb = np.asarray(back.column("strategy_embedding").combine_chunks().flatten()).reshape(-1, DIM)
    assert np.allclose(emb[0], np.arange(DIM) / DIM)


def test_schema_embedding_dim_falls_back_to_the_list_size():
    s = schemas.annotation_schema(16).remove_metadata()
    assert schemas.schema_embedding_dim(s) == 16


def test_every_column_is_documented_once():
    assert len(set(schemas.COLUMN_NAMES)) == len(schemas.COLUMN_NAMES)
    assert all(c.doc.strip() for c in schemas.COLUMNS)
    assert set(annotation._DEFAULTS) <= set(schemas.COLUMN_NAMES)


_SET_ARGS = dict(model_key="m", backend="hf", strategy_prompt_sha256="s" * 64, command_prompt_sha256="c" * 64,
                 command_mode="free", encoder_id="e")


def test_annotation_set_id_is_stable():
    a = schemas.annotation_set_id(**_SET_ARGS)
    assert a == schemas.annotation_set_id(**dict(reversed(list(_SET_ARGS.items()))))
    assert len(a) == 16 and int(a, 16) >= 0


@pytest.mark.parametrize("field", sorted(_SET_ARGS))
def test_annotation_set_id_changes_with_each_input(field):
    base = schemas.annotation_set_id(**_SET_ARGS)
    assert schemas.annotation_set_id(**{**_SET_ARGS, field: _SET_ARGS[field] + "x"}) != base


def test_annotation_set_id_does_not_confuse_shifted_fields():
    a = schemas.annotation_set_id(**{**_SET_ARGS, "model_key": "ab", "encoder_id": "c"})
    b = schemas.annotation_set_id(**{**_SET_ARGS, "model_key": "a", "encoder_id": "bc"})
    assert a != b


def test_set_identity_carries_the_set_columns_and_its_id():
    ident = schemas.set_identity(model_id="/models/x/", model_key="local:x@abc", backend="hf", command_mode="free",
                                 strategy_prompt_id="paper_strategy", strategy_prompt_sha256="s" * 64,
                                 command_prompt_id="paper_command", command_prompt_sha256="c" * 64, encoder_id="e")
    assert set(ident) == set(schemas.SET_COLUMNS) | {"annotation_set"}
    assert ident["model_id"] == "/models/x/"  # the user's spelling is kept for people to read
    assert ident["annotation_set"] == schemas.annotation_set_id(
        model_key="local:x@abc", backend="hf", strategy_prompt_sha256="s" * 64, command_prompt_sha256="c" * 64,
        command_mode="free", encoder_id="e")
