"""The quality rows table (annotate.quality.rows) holds exactly the current rows: a key annotated again is
read from its newest row only, as the `annotations` view gives it, though the table is built without the
view's window over every column."""
from __future__ import annotations

import datetime as dt
from contextlib import closing

from store_rows import ENCODER, make_rows

from annotate.quality.rows import QualityRows
from schemas import rows_to_table
from store import StoreWriter, open_store


def test_the_rows_table_is_the_current_rows(tmp_path):
    keys = [f"k{i:02d}" for i in range(10)]
    w = StoreWriter(tmp_path / "s", embedding_dim=8, encoder_id=ENCODER, run_id="r")
    old = dt.datetime(2026, 1, 1, tzinfo=dt.timezone.utc)
    w.write(rows_to_table(make_rows(keys, 8, created_at=old), 8, ENCODER))
    newer = make_rows(keys[:3], 8, salt="again", created_at=old + dt.timedelta(days=1))  # three keys annotated again
    w.write(rows_to_table(newer, 8, ENCODER))
    with open_store(tmp_path / "s") as st:
        sid = st.annotation_sets()[0]["id"]
        want = st.sql("SELECT key, (hash(strategy_text) >> 1)::BIGINT AS t, direction::VARCHAR AS d "
                      "FROM annotations ORDER BY key").to_pylist()
        with closing(QualityRows(st, [sid])) as rows:
            got = st.sql(f"SELECT key, text_id AS t, direction AS d FROM {rows.table} ORDER BY key").to_pylist()
            texts = st.sql(f"SELECT t FROM {rows.texts(sid)} ORDER BY t").column("t").to_pylist()
    assert got == want and len(got) == 10
    assert sum("again" in t for t in texts) == 3 and len(texts) == 10


def test_a_set_with_no_strategy_text_at_all_has_health_as_plain_json(tmp_path):
    import json

    from annotate.evaluate import quality

    w = StoreWriter(tmp_path / "s", embedding_dim=8, encoder_id=ENCODER, run_id="r")
    w.write(rows_to_table(make_rows(["a", "b"], 8, invalid=["a", "b"]), 8, ENCODER))  # no answer text
    q = quality(tmp_path / "s")
    h = json.loads(json.dumps(q.to_dict(), allow_nan=False))["sets"][0]["quality"]["health"]
    assert h["length"]["median"] is None and h["empty"]["count"] == 2
    assert "strategy health (2 frames): empty 2" in q.to_text()


def test_bench2drive_frames_are_ordered_by_clip_and_frame_index(tmp_path):
    import json

    from annotate.evaluate import quality

    keys, rows = [], []
    for clip in ("v1/A_Town01_Route1_Weather1", "v1/B_Town02_Route2_Weather2"):
        for i in range(6):
            keys.append(f"{clip}_{i}")
    for r, key in zip(make_rows(keys, 8), keys):
        clip, _, idx = key.rpartition("_")
        r.update(source="bench2drive", meta=json.dumps({"clip": clip, "frame_idx": int(idx)}))
        # clip A flickers once at frame 2 (straight, left, straight); clip B turns left from frame 3 on
        turn = (clip.endswith("A_Town01_Route1_Weather1") and idx == "2") or (clip.endswith("Weather2") and int(idx) >= 3)
        r["direction"] = "LEFT_TURN" if turn else "CONTINUE_STRAIGHT"
        rows.append(r)
    rows.reverse()  # stored out of order: the order comes from meta
    StoreWriter(tmp_path / "s", embedding_dim=8, encoder_id=ENCODER, run_id="r").write(rows_to_table(rows, 8, ENCODER))
    f = quality(tmp_path / "s", sections=["flicker"]).sets[0].quality.flicker
    assert f.scenes == 2 and f.ordered == 12
    d = f.categories["direction"]
    assert (d["pairs"], d["changes"], d["aba"]) == (10, 3, 1)
    assert [(x["key"], x["before"], x["option"]) for x in f.frames.to_pylist() if x["category"] == "direction"] == \
        [("v1/A_Town01_Route1_Weather1_2", "CONTINUE_STRAIGHT", "LEFT_TURN")]
