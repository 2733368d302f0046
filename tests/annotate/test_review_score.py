"""The review sample (seeded, stratified by set and by disagreement with the reference) and the scores of
`realad eval --human`: shares with Wilson intervals, siding with the reference, Cohen's kappa between
reviewers, each computed here by hand from the verdicts the test wrote."""
from __future__ import annotations

import json
import math

import pyarrow as pa
import pytest
from review_rows import (
    FLIPPED,
    KEYS,
    KEYS_B,
    SID_A,
    SID_B,
    answer,
    build_store,
    other,
    reference_rows,
    verdict,
    write_review,
)

from annotate.review import allocate, draw_sample, read_reviews, score_reviews
from annotate.review.score import NONE_GIVEN
from store import open_store
from store.references import add_reference

Z = 1.959963984540054


def wilson(k: int, n: int) -> tuple[float, float]:
    """The 95% Wilson score interval, from its textbook formula."""
    p = k / n
    centre = (p + Z * Z / (2 * n)) / (1 + Z * Z / n)
    half = Z / (1 + Z * Z / n) * math.sqrt(p * (1 - p) / n + Z * Z / (4 * n * n))
    return max(0.0, centre - half), min(1.0, centre + half)


def kappa(a: list[str], b: list[str]) -> float:
    """Cohen's kappa of two raters' labels, from its definition."""
    n = len(a)
    observed = sum(x == y for x, y in zip(a, b)) / n
    chance = sum((a.count(lab) / n) * (b.count(lab) / n) for lab in set(a) | set(b))
    return (observed - chance) / (1 - chance)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    root = build_store(tmp_path_factory.mktemp("review-score") / "store")
    add_reference(root, pa.Table.from_pylist(reference_rows()))
    return root


# -- the sample -------------------------------------------------------------------------------------------


def test_allocate_shares_equally_and_gives_what_a_small_stratum_cannot_take_to_the_others():
    assert allocate([2, 50, 50], 30) == [2, 14, 14]
    assert allocate([10, 10], 5) == [3, 2]
    assert allocate([3, 0, 4], 100) == [3, 0, 4]
    assert allocate([], 5) == [] and allocate([5], 0) == [0]


def test_the_sample_is_stratified_by_set_and_disagreement_and_seeded(store):
    with open_store(store) as st:
        s = draw_sample(st, 16, seed=3)
        again = draw_sample(st, 16, seed=3)
        other_seed = draw_sample(st, 16, seed=4)
    assert s.cards == again.cards and s.cards != other_seed.cards
    assert len(s.cards) == 16 and len(set(s.cards)) == 16
    per_set = {sid: [c for c in s.cards if c.annotation_set == sid] for sid in (SID_A, SID_B)}
    assert [len(v) for v in per_set.values()] == [8, 8]
    # set A: 6 frames disagree (direction flipped in the reference), 34 agree: 4 + 4 although disagreements are rare
    a = per_set[SID_A]
    assert sorted(c.stratum for c in a) == ["agrees"] * 4 + ["disagrees"] * 4
    assert {c.key for c in a if c.stratum == "disagrees"} <= FLIPPED
    assert s.strata[SID_A] == {"disagrees": {"frames": 6, "drawn": 4}, "agrees": {"frames": 34, "drawn": 4}}
    # every card's stratum is what the reference says of its row
    ref = {r["key"]: r for r in reference_rows()}
    for c in s.cards:
        salt = "" if c.annotation_set == SID_A else "b"
        differs = any(ref[c.key][f] is not None and ref[c.key][f] != answer(c.key, f, salt)
                      for f in ("direction", "lane", "speed", "emergency"))
        assert c.stratum == ("disagrees" if differs else "agrees")
        assert c.key in (KEYS if salt == "" else KEYS_B)
    # the cards are not shown stratum by stratum
    strata = [c.stratum for c in s.cards]
    assert strata != sorted(strata) and strata != sorted(strata, reverse=True)


def test_a_sample_larger_than_the_store_takes_every_valid_frame(store):
    with open_store(store) as st:
        s = draw_sample(st, 1000, sets=[SID_B])
    assert sorted(c.key for c in s.cards) == sorted(KEYS_B)


# -- the scores -------------------------------------------------------------------------------------------

ANA = ["right"] * 7 + ["wrong", "wrong", "unsure"]  # direction of KEYS[0..9]
BEN = ["right"] * 6 + ["wrong", "wrong", "right", "unsure"]


def _files(store, tmp_path):
    fix = {k: other("direction", answer(k, "direction")) for k in KEYS}
    ref = {r["key"]: r["direction"] for r in reference_rows()}
    flipped = sorted(FLIPPED)
    ana = [verdict(k, "direction", v, corrected=fix[k] if v == "wrong" else None) for k, v in zip(KEYS, ANA)]
    # the flipped frames: 3 judged right (siding with the annotation), 2 corrected to the reference, 1 wrong alone
    ana += [verdict(k, "direction", "right") for k in flipped[:3]]
    ana += [verdict(k, "direction", "wrong", corrected=ref[k]) for k in flipped[3:5]]
    ana += [verdict(flipped[5], "direction", "wrong")]
    ana += [verdict(KEYS[0], "speed", "wrong", corrected=other("speed", answer(KEYS[0], "speed")))]
    stale = verdict(KEYS[1], "speed", "right")
    stale["annotation"] = other("speed", answer(KEYS[1], "speed"))  # not the answer the store holds
    ana.append(stale)
    ben = [verdict(k, "direction", v, corrected=fix[k] if (v == "wrong" and i == 6) else None)
           for i, (k, v) in enumerate(zip(KEYS, BEN))]
    ben += [verdict(KEYS[2], "strategy", "wrong", note="misses the cyclist"),
            verdict(KEYS[2], "lane", "right", sid=SID_B, salt="b")]
    later = [verdict(KEYS[0], "speed", "right", time="2026-12-18T11:00:00.000Z")]  # ana changes her mind
    return [write_review(tmp_path / "ana.json", store, "ana", ana), write_review(tmp_path / "ben.json", store, "ben", ben),
            write_review(tmp_path / "ana-later.json", store, "ana", later)]


def test_shares_intervals_reference_siding_and_kappa_are_the_hand_computed_ones(store, tmp_path):
    paths = _files(store, tmp_path)
    with open_store(store) as st:
        rep = score_reviews(st, read_reviews(paths, st))
    out = rep.to_dict()
    assert rep.stale == 1
    d = out["sets"][SID_A]["direction"]
    # ana: 7 + 3 right, 2 + 3 wrong, 1 unsure; ben: 7 right, 2 wrong, 1 unsure
    assert (d["judged"], d["right"], d["wrong"], d["unsure"]) == (26, 17, 7, 2)
    assert d["share_right"] == pytest.approx(17 / 24)
    assert d["ci95"] == pytest.approx(wilson(17, 24))
    assert d["by_stratum"]["disagrees"]["right"] == 3 and d["by_stratum"]["disagrees"]["wrong"] == 3
    assert d["by_stratum"]["agrees"]["share_right"] == pytest.approx(14 / 18)
    assert d["by_stratum"]["agrees"]["ci95"] == pytest.approx(wilson(14, 18))
    # confusion: every judged (not unsure) verdict once; wrong without a correction in the last column
    counts = d["confusion"]["counts"]
    assert sum(map(sum, counts)) == 24 and d["confusion"]["columns"][-1] == NONE_GIVEN
    assert sum(row[-1] for row in counts) == 2  # ana on the 6th flipped frame, ben on KEYS[7]
    r = d["reference"]
    assert (r["with_reference"], r["differs"], r["sided_with_annotation"], r["sided_with_reference"]) == (24, 6, 3, 3)
    assert r["share_sided_with_annotation"] == pytest.approx(0.5) and r["ci95"] == pytest.approx(wilson(3, 6))
    # reference wrong: ana's 2 and ben's 2 wrong verdicts on KEYS[0..9] (the reference equals the annotation
    # there), and the 3 flipped frames judged right; right: 14 right verdicts on KEYS[0..9] and the 2 corrected
    # to it; the flipped frame judged wrong without a correction settles nothing
    assert (r["reference_wrong"], r["reference_right"]) == (7, 16)
    assert r["reference_error_rate"] == pytest.approx(7 / 23) and r["reference_error_ci95"] == pytest.approx(wilson(7, 23))
    # ana's later file wins on KEYS[0] speed; the stale verdict is out
    s = out["sets"][SID_A]["speed"]
    assert (s["judged"], s["right"], s["wrong"]) == (1, 1, 0)
    assert out["sets"][SID_A]["strategy"]["wrong"] == 1 and "confusion" not in out["sets"][SID_A]["strategy"]
    assert out["sets"][SID_B]["lane"]["right"] == 1 and "reference" not in out["sets"][SID_B]["lane"]  # no lane ref
    (agree,) = [a for a in out["agreement"] if a["field"] == "direction"]
    assert (agree["reviewer_a"], agree["reviewer_b"], agree["frames"]) == ("ana", "ben", 10)
    assert agree["agreement"] == pytest.approx(0.8)
    assert agree["kappa"] == pytest.approx(kappa(ANA, BEN))
    text = rep.to_text()
    assert f"annotation set {SID_A}" in text and "70.8%" in text and f"{kappa(ANA, BEN):.3f}" in text


def test_three_reviewers_give_pairwise_kappas_and_their_mean(store, tmp_path):
    labels = {"ana": ANA, "ben": BEN, "cem": ["right"] * 5 + ["wrong"] * 4 + ["unsure"]}
    paths = [write_review(tmp_path / f"{n}.json", store, n, [verdict(k, "direction", v) for k, v in zip(KEYS, lab)])
             for n, lab in labels.items()]
    with open_store(store) as st:
        rep = score_reviews(st, read_reviews(paths, st))
    pairs = {(a.reviewer_a, a.reviewer_b): a.kappa for a in rep.agreement}
    expected = {(a, b): kappa(labels[a], labels[b]) for a, b in (("ana", "ben"), ("ana", "cem"), ("ben", "cem"))}
    assert pairs == pytest.approx(expected)
    assert rep.light_kappa["direction"] == pytest.approx(sum(expected.values()) / 3)


# -- the commands -----------------------------------------------------------------------------------------


def test_eval_human_and_add_reviews_refuse_in_one_line_and_keep_nothing(store, tmp_path):
    from typer.testing import CliRunner

    from annotate.cli import app
    from store.reviews import read_stored_reviews

    runner = CliRunner()
    good = write_review(tmp_path / "good.json", store, "ana", [verdict(KEYS[0], "direction", "right")])
    other_store = build_store(tmp_path / "other")
    foreign = write_review(tmp_path / "other.json", other_store, "ana", [verdict(KEYS[0], "direction", "right")])
    for args, words in ((["eval", str(store), "--human", str(foreign)], "reviews of another store"),
                        (["eval", str(store), "--human", str(good), "--set", SID_A], "--human FILE scores review files"),
                        (["store", "add-reviews", str(store), str(good), str(foreign)], "reviews of another store")):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], res.output
    assert read_stored_reviews(store) is None  # the good file was not kept either: every file is checked first
    res = runner.invoke(app, ["eval", str(store), "--human", str(good), "--json"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.output)["sets"][SID_A]["direction"]["right"] == 1
