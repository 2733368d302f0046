"""The cue lexicon (annotate.quality.lexicon) on hand-labelled sentences: precision and recall, and
the same figures in docs/quality.md's table."""
from __future__ import annotations

from pathlib import Path

import pytest
from quality_sentences import DEV, HELDOUT

from annotate.quality.lexicon import read_commands, read_objects

CODES = {"L": ("direction", {"LEFT_TURN"}), "R": ("direction", {"RIGHT_TURN"}),
         "S": ("direction", {"CONTINUE_STRAIGHT"}), "CL": ("lane", {"CHANGE_LANE_LEFT"}),
         "CR": ("lane", {"CHANGE_LANE_RIGHT"}), "C": ("lane", {"CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"}),
         "K": ("lane", {"KEEP_LANE"}), "DEC": ("speed", {"DECELERATE"}), "ACC": ("speed", {"ACCELERATE"}),
         "MAIN": ("speed", {"MAINTAIN_SPEED"}), "DEC|MAIN": ("speed", {"DECELERATE", "MAINTAIN_SPEED"}),
         "EB": ("emergency", {"EMERGENCY_BRAKE"}), "STOP": ("emergency", {"PARK", "EMERGENCY_BRAKE"}),
         "PARK": ("emergency", {"PARK"})}


def expected(labels: dict[str, str]) -> dict[str, tuple[str, frozenset[str]]]:
    out = {}
    for cat, code in labels.items():
        c, opts = CODES[code.lstrip("-")]
        assert c == cat, f"label {code} is not a {cat} label"
        out[cat] = ("excludes" if code.startswith("-") else "allows", frozenset(opts))
    return out


def scores(entries) -> tuple[float, float, int, int, int]:
    """(precision, recall, true, false positive, false negative) over (sentence, category) verdicts."""
    tp = fp = fn = 0
    for sentence, labels in entries:
        exp, got = expected(labels), read_commands(sentence).verdicts()
        for cat in set(exp) | set(got):
            if cat in exp and got.get(cat) == exp[cat]:
                tp += 1
                continue
            fp += cat in got
            fn += cat in exp
    return tp / (tp + fp), tp / (tp + fn), tp, fp, fn


@pytest.mark.parametrize("entries", [DEV, HELDOUT], ids=["dev", "heldout"])
def test_the_labelled_set_has_at_least_80_sentences_with_negations_and_hedges(entries):
    assert len(entries) >= 80
    assert sum(any(c.startswith("-") for c in labels.values()) for _, labels in entries) >= 10  # negations
    assert sum(not labels for _, labels in entries) >= 10  # hedges, conditions, other road users, nouns


@pytest.mark.parametrize("name, entries, floor", [("dev", DEV, 0.95), ("heldout", HELDOUT, 0.75)])
def test_lexicon_precision_and_recall(name, entries, floor, capsys):
    p, r, tp, fp, fn = scores(entries)
    with capsys.disabled():
        print(f"\nlexicon on the {name} set ({len(entries)} sentences, {tp + fn} labelled verdicts): "
              f"precision {p:.3f}, recall {r:.3f} ({tp} right, {fp} false, {fn} missed)")
    assert p >= floor and r >= floor


@pytest.mark.parametrize("sentence, expected_verdicts", [
    ("no need to brake", {"speed": ("excludes", {"DECELERATE"}), "emergency": ("excludes", {"EMERGENCY_BRAKE"})}),
    ("do not change lanes", {"lane": ("excludes", {"CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"})}),
    ("prepare to turn left", {}),
    ("slow down ... then speed up", {}),  # two incompatible assertions: mixed, no verdict
])
def test_negation_hedge_and_mixed(sentence, expected_verdicts):
    got = {c: (k, set(v)) for c, (k, v) in read_commands(sentence).verdicts().items()}
    assert got == expected_verdicts


@pytest.mark.parametrize("sentence, objects", [
    ("a pedestrian is crossing in front of the ego vehicle", {"pedestrian"}),
    ("no pedestrians or cyclists are around", set()),
    ("watch for cyclists who may appear", set()),
    ("a truck and two cars are parked on the right", {"truck", "car"}),
    ("the lead vehicle is near", {"vehicle"}),
    ("stop at the bus stop and keep the car park on the left", set()),
    ("construction cones and a barrier block the ego lane", {"traffic_cone", "barrier"}),
    ("no traffic participants are in the way", set()),
])
def test_object_mentions(sentence, objects):
    assert read_objects(sentence) == objects


def test_docs_quality_md_states_these_figures():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "quality.md").read_text()
    table = doc.split("<!-- quality:lexicon -->\n")[1].split("\n\n")[0]
    for name, entries in (("dev", DEV), ("held-out", HELDOUT)):
        p, r, tp, fp, fn = scores(entries)
        row = next(ln for ln in table.splitlines() if ln.startswith(f"| {name}"))
        assert row.split("|")[2:6] == [f" {len(entries)} ", f" {tp + fn} ", f" {p:.3f} ", f" {r:.3f} "], row
