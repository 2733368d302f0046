"""A store with planted defects gets exactly those flagged (annotate.quality on tests/annotate/quality_store.py)."""
from __future__ import annotations

import pytest
import quality_store as qs

from annotate.evaluate import quality
from annotate.reference import compute_reference


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    root, store, keys = qs.build(tmp_path_factory.mktemp("planted"))
    ref = compute_reference(root, "nuscenes", version="v1.0-mini")
    report = quality(store, reference=ref, dataset_root=root, source="nuscenes")
    (s,) = report.to_dict()["sets"]
    return s["quality"], keys


def test_health_flags_exactly_the_planted_rows(planted):
    s, keys = planted
    flagged = {r: set(k) for r, k in s["health"]["flagged"].items()}
    assert flagged["empty"] == qs.planted("empty", keys)
    assert flagged["placeholder"] == qs.planted("placeholder", keys)
    assert flagged["prompt_copy"] == qs.planted("prompt_copy", keys)
    assert flagged["loop"] == qs.planted("loop", keys)
    assert flagged["near_duplicate"] == qs.planted("duplicate", keys) | qs.planted("near_duplicate", keys)
    # lengths: the 3-word placeholder is short, the prompt copy and the loop are long
    assert flagged["short"] == qs.planted("placeholder", keys)
    assert flagged["long"] == qs.planted("prompt_copy", keys) | qs.planted("loop", keys)
    # cut by max_new_tokens: the kept (last) attempt ended in 'length'; a cut first attempt whose retry
    # stopped is not truncated but counts in any_attempt
    assert flagged["truncated"] == qs.truncated(keys)
    t = s["health"]["truncated"]
    assert t["final"] == len(qs.truncated(keys)) == 2
    assert t["any_attempt"] == len(qs.truncated(keys, any_attempt=True)) == 3
    assert {e["key"] for e in s["health"]["examples"]["truncated"]} == qs.truncated(keys)
    loop = s["health"]["examples"]["loop"][0]
    assert loop["ngram"] and loop["repeats"] >= 5


def test_contradictions_are_the_planted_ones_and_negations_and_hedges_are_not(planted):
    s, keys = planted
    got = {(f["key"], f["category"]) for f in s["contradictions"]["frames"]}
    want = {(k, "direction") for k in qs.planted("contradiction direction", keys)} | \
           {(k, "speed") for k in qs.planted("contradiction speed", keys)}
    assert got == want
    assert s["contradictions"]["categories"]["speed"]["contradicting"] == 1


def test_flicker_flags_the_middle_frame_of_a_left_turn_between_straights(planted):
    s, keys = planted
    assert {(f["key"], f["category"]) for f in s["flicker"]["frames"]} == \
        {(k, "direction") for k in qs.planted("flicker direction", keys)}
    d = s["flicker"]["categories"]["direction"]
    assert d["changes"] == 2 and d["aba"] == 1 and d["reference_change_rate"] is not None
    assert s["flicker"]["scenes"] == 3


def test_grounding_flags_the_named_objects_that_have_no_box(planted):
    s, keys = planted
    g = s["grounding"]
    got = {(h["key"], h["mention"]) for h in g["hallucinations"]}
    assert got == {(k, "bus") for k in qs.planted("hallucination bus", keys)} | \
        {(k, "pedestrian") for k in qs.planted("hallucination pedestrian", keys)}
    assert g["classes"]["car"]["precision"] == 1.0
    assert g["closest_frames"] == len(keys)  # the layout's car 15 m ahead is in every frame's lane
    # the frames that name no car miss it: the empty, placeholder, loop and bus frames (the prompt's copy
    # says "the car")
    missed = {m["key"] for m in g["missed"]}
    assert missed == {keys[i] for i in (0, 1, 2, 4, 15)}


def test_the_report_shows_the_planted_frames_as_text_quality_cards(tmp_path_factory):
    import re

    from annotate.report import write_report
    from store import open_store

    root, store, keys = qs.build(tmp_path_factory.mktemp("planted-report"))
    ref = compute_reference(root, "nuscenes", version="v1.0-mini")
    with open_store(store) as st:
        page = write_report(st, tmp_path_factory.mktemp("page") / "r.html", reference=ref,
                            reference_info={"root": str(root)})
    html = page.path.read_text()
    cards = set(re.findall(r'class="card quality" data-key="([0-9a-f]+)" data-kind="([^"]+)"', html))
    assert {k for k, kind in cards if kind == "loop"} == qs.planted("loop", keys)
    assert {(k, kind) for k, kind in cards if kind.startswith("contradiction")} == \
        {(k, "contradiction (direction)") for k in qs.planted("contradiction direction", keys)} | \
        {(k, "contradiction (speed)") for k in qs.planted("contradiction speed", keys)}
    assert {(k, kind) for k, kind in cards if kind.startswith("hallucination")} == \
        {(k, "hallucination (bus)") for k in qs.planted("hallucination bus", keys)} | \
        {(k, "hallucination (pedestrian)") for k in qs.planted("hallucination pedestrian", keys)}
    assert {k for k, kind in cards if kind == "empty"} == qs.planted("empty", keys)
