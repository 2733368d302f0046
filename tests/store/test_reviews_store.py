"""`realad store add-reviews`: verdicts kept with the store, merged per reviewer, seen by SQL and `where=`."""
from __future__ import annotations

import datetime as dt

import pyarrow as pa
import pytest
from review_rows import KEYS, SID_A, SID_B, answer, build_store, other, reference_rows

from store import StoreError, open_store
from store.references import add_reference
from store.reviews import REVIEW_SCHEMA, add_reviews, read_stored_reviews, review_columns, store_identity


def _rows(reviewer: str, items: list[tuple], t: int = 0, sid: str = SID_A, salt: str = "") -> pa.Table:
    """(key, field, verdict[, corrected]) -> REVIEW_SCHEMA rows with the answer the store holds."""
    time = dt.datetime(2026, 12, 18, 10, t, tzinfo=dt.timezone.utc)
    return pa.Table.from_pylist([
        {"reviewer": reviewer, "annotation_set": sid, "key": k, "field": f, "verdict": v,
         "corrected": rest[0] if rest else None, "note": "", "time": time, "annotation": answer(k, f, salt),
         "source_file": f"{reviewer}.json", "source_sha256": "0" * 64}
        for k, f, v, *rest in items], schema=REVIEW_SCHEMA)


@pytest.fixture()
def store(tmp_path):
    return build_store(tmp_path / "store")


def test_added_reviews_are_kept_and_merged_newest_wins_per_reviewer(store):
    first = add_reviews(store, _rows("ana", [(KEYS[0], "direction", "right"), (KEYS[0], "speed", "unsure")]))
    assert (first.added, first.replaced, first.total, first.reviewers) == (2, 0, 2, ["ana"])
    again = add_reviews(store, _rows("ana", [(KEYS[0], "direction", "right"), (KEYS[0], "speed", "unsure")]))
    assert (again.replaced, again.total) == (2, 2)  # the same file twice: nothing changes
    later = add_reviews(store, _rows("ana", [(KEYS[0], "speed", "wrong", other("speed", answer(KEYS[0], "speed")))],
                                     t=5))
    ben = add_reviews(store, _rows("ben", [(KEYS[0], "speed", "right")]))
    assert (later.total, ben.total, ben.reviewers) == (2, 3, ["ana", "ben"])
    kept = {(r["reviewer"], r["field"]): r["verdict"] for r in read_stored_reviews(store).to_pylist()}
    assert kept == {("ana", "direction"): "right", ("ana", "speed"): "wrong", ("ben", "speed"): "right"}


def test_sql_and_where_see_the_current_verdicts(store):
    a0, a1, a2 = KEYS[:3]
    fix = other("direction", answer(a1, "direction"))
    add_reviews(store, _rows("ana", [(a0, f, "right") for f in ("direction", "lane", "speed", "emergency", "strategy")]
                         + [(a1, "direction", "wrong", fix), (a1, "speed", "right"), (a2, "lane", "unsure")]))
    add_reviews(store, _rows("ben", [(a2, "lane", "right")]))
    with open_store(store) as st:
        assert st.review_columns == review_columns()
        got = {r["key"]: r for r in st.sql(
            "SELECT key, reviewed, review_accepted, review_direction, review_direction_corrected, review_speed, "
            "review_lane, review_strategy FROM annotations_reviewed WHERE annotation_set = $s", {"s": SID_A}).to_pylist()}
        assert len(got) == len(KEYS)
        assert (got[a0]["review_accepted"], got[a0]["review_strategy"]) == (True, "right")
        assert (got[a1]["review_direction"], got[a1]["review_direction_corrected"], got[a1]["review_speed"],
                got[a1]["review_accepted"]) == ("wrong", fix, "right", False)
        assert (got[a2]["review_lane"], got[a2]["review_accepted"]) == ("mixed", False)  # ana unsure, ben right
        assert got[KEYS[5]]["reviewed"] is False and got[KEYS[5]]["review_accepted"] is False
        # set B's rows of the same keys carry no verdict: reviews are per set
        assert st.sql("SELECT count(*) AS n FROM annotations_reviewed WHERE annotation_set = $s AND reviewed",
                      {"s": SID_B}).column("n")[0].as_py() == 0
        # train only on frames a reviewer accepted
        out = st.lookup([a0, a1, a2], annotation_set=SID_A, where="review_accepted", missing="mask")
        assert out["present"].tolist() == [True, False, False]
        out = st.lookup([a0, a1, KEYS[9]], annotation_set=SID_A, where="review_direction IS DISTINCT FROM 'wrong'",
                        missing="mask")
        assert out["present"].tolist() == [True, False, True]


def test_a_verdict_on_an_answer_since_replaced_no_longer_counts(store):
    from review_rows import DIM, T0
    from store_rows import ENCODER, make_rows

    from schemas import rows_to_table
    from store import StoreWriter

    k = KEYS[3]
    add_reviews(store, _rows("ana", [(k, "direction", "right"), (k, "strategy", "right")]))
    rows = make_rows([k], DIM, salt="new", model_id="test/model-a", run_id="run-c", created_at=T0 + dt.timedelta(1))
    StoreWriter(store, embedding_dim=DIM, encoder_id=ENCODER, run_id="run-c").write(rows_to_table(rows, DIM, ENCODER))
    with open_store(store) as st:
        r = st.sql("SELECT direction::VARCHAR AS d, review_direction, review_strategy, reviewed FROM annotations_reviewed "
                   "WHERE key = $k AND annotation_set = $s", {"k": k, "s": SID_A}).to_pylist()[0]
    assert r["review_strategy"] is None and r["reviewed"] == (r["d"] == answer(k, "direction"))


def test_with_a_reference_the_reviews_view_carries_its_columns_too(store):
    add_reference(store, pa.Table.from_pylist(reference_rows()))
    add_reviews(store, _rows("ana", [(KEYS[30], "direction", "right")]))
    with open_store(store) as st:
        r = st.sql("SELECT direction::VARCHAR AS d, ref_direction, review_direction FROM annotations_reviewed "
                   "WHERE key = $k AND annotation_set = $s", {"k": KEYS[30], "s": SID_A}).to_pylist()[0]
        assert r["d"] != r["ref_direction"] and r["review_direction"] == "right"
        out = st.lookup([KEYS[30], KEYS[31]], annotation_set=SID_A, where="review_accepted OR direction = ref_direction",
                        missing="mask")
        assert out["present"].tolist() == [True, False]  # 31: flipped in the reference, not reviewed


@pytest.mark.parametrize("change, words", [
    (lambda t: t.drop_columns(["verdict"]), "no column(s) verdict"),
    (lambda t: t.set_column(4, "verdict", pa.array(["maybe"])), "verdict 'maybe'"),
    (lambda t: t.set_column(3, "field", pa.array(["colour"])), "field 'colour'"),
    (lambda t: t.set_column(5, "corrected", pa.array(["FLY"])), "'FLY', not one of its options"),
])
def test_a_table_that_is_not_one_of_verdicts_is_refused(store, change, words):
    with pytest.raises(StoreError, match=words.replace("(", r"\(").replace(")", r"\)")):
        add_reviews(store, change(_rows("ana", [(KEYS[0], "direction", "wrong")])))
    assert read_stored_reviews(store) is None  # nothing written


def test_a_folder_that_is_no_store_is_refused(tmp_path):
    with pytest.raises(StoreError, match="no store here"):
        add_reviews(tmp_path, _rows("ana", [(KEYS[0], "direction", "right")]))
    with pytest.raises(StoreError, match="no store here"):
        store_identity(tmp_path)


def test_identity_survives_compaction(store):
    from store import compact

    before = store_identity(store)
    compact(store)
    assert store_identity(store) == before
