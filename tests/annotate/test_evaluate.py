"""`realad eval` and annotate.evaluate: figures checked against scikit-learn, on real stores.

Stores are written with the real StoreWriter (rows from tests/fixtures/store_rows.py, made nuScenes-like);
references are tables in the shape annotate.reference gives (key, dataset, the four categories,
measured floats), built here by hand so every expected count is known.
"""
from __future__ import annotations

import json
import warnings

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy.stats import binomtest
from sklearn.metrics import (
    accuracy_score,
    cohen_kappa_score,
    f1_score,
    precision_recall_fscore_support,
)
from sklearn.metrics import confusion_matrix as sk_confusion
from store_rows import ENCODER, make_rows, set_fields
from typer.testing import CliRunner

from annotate.evaluate import (
    EvalError,
    compare_sets,
    confusion_matrix,
    evaluate,
    figures,
)
from schemas import OPTIONS, onehot, rows_to_table
from store import AnnotationSetError, StoreWriter

DIM = 8
KEYS = [f"tok{i:02d}" for i in range(20)]
REF_KEYS = KEYS[:18] + ["not-in-store"]
INVALID_A = ["tok07", "tok19"]  # tok07 has a reference, tok19 not


def _opt(cat: str, i: int) -> str:
    return OPTIONS[cat][i % 3]


def choices_a(i: int) -> dict[str, str]:
    return {"direction": _opt("direction", i), "lane": "KEEP_LANE", "speed": _opt("speed", i // 2),
            "emergency": "NO_ACTION"}


def choices_b(i: int) -> dict[str, str]:  # differs from A in direction on every 5th key
    c = choices_a(i)
    if i % 5 == 0:
        c["direction"] = _opt("direction", i + 1)
    return c


def reference_rows() -> list[dict]:
    rows = []
    for k in REF_KEYS:
        i = KEYS.index(k) if k in KEYS else 0
        rows.append({"key": k, "dataset": "nuscenes",
                     "direction": _opt("direction", i if i % 4 else i + 1),  # A disagrees on i % 4 == 0
                     "lane": None,  # nuScenes: the tables cannot tell a lane change
                     "speed": None if i == 3 else _opt("speed", i // 2 if i % 6 else i // 2 + 2),
                     "emergency": "NO_ACTION",
                     "lateral_offset_3s_m": float(i) - 9.0})
    return rows


def reference_table(rows: list[dict] | None = None) -> pa.Table:
    return pa.Table.from_pylist(reference_rows() if rows is None else rows)


def store_rows(keys, choose, *, model_id: str, invalid=(), source: str = "nuscenes", **kw) -> pa.Table:
    rows = make_rows(keys, DIM, model_id=model_id, invalid=invalid, **kw)
    for r in rows:
        r["source"] = source
        if r["command_valid"]:
            c = choose(KEYS.index(r["key"]))
            r.update(c, command_onehot=onehot(c))
    return rows_to_table(rows, DIM, ENCODER)


SET_A = set_fields(model_id="model-a")["annotation_set"]
SET_B = set_fields(model_id="model-b", command_mode="constrained")["annotation_set"]


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """Set A: 20 frames, tok07 and tok19 invalid. Set B: the first 16 frames, all valid."""
    root = tmp_path_factory.mktemp("eval") / "store"
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="a").write(
        store_rows(KEYS, choices_a, model_id="model-a", invalid=INVALID_A))
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="b").write(
        store_rows(KEYS[:16], choices_b, model_id="model-b", command_mode="constrained"))
    return root


@pytest.fixture(scope="module")
def ref_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("ref") / "reference.parquet"
    pq.write_table(reference_table(), path)
    return path


# -- the metrics, against scikit-learn --------------------------------------------------------------
KNOWN_MATRICES = {
    "mixed": [[5, 1, 0], [2, 7, 1], [0, 3, 9]],
    "perfect": [[4, 0, 0], [0, 3, 0], [0, 0, 5]],
    "never predicted": [[6, 0, 2], [3, 0, 1], [0, 0, 4]],  # option 1 is in the reference only
    "predicted only": [[6, 2, 0], [0, 0, 0], [1, 3, 4]],  # option 1 is in the annotation only
    "one option each side": [[0, 0, 0], [0, 0, 0], [7, 0, 0]],
    "single frame": [[0, 0, 0], [0, 1, 0], [0, 0, 0]],  # kappa undefined: both say one option
    "all wrong": [[0, 4, 0], [0, 0, 3], [5, 0, 0]],
}


def _labels_of(matrix) -> tuple[np.ndarray, np.ndarray]:
    """Reference and annotation label vectors that have this confusion matrix."""
    ref, ann = [], []
    for i, row in enumerate(matrix):
        for j, n in enumerate(row):
            ref += [i] * n
            ann += [j] * n
    return np.array(ref), np.array(ann)


@pytest.mark.parametrize("name", list(KNOWN_MATRICES))
def test_figures_equal_scikit_learn_on_known_confusion_matrices(name):
    matrix = np.array(KNOWN_MATRICES[name])
    ref, ann = _labels_of(matrix)
    f = figures(matrix, ("A", "B", "C"))
    assert (confusion_matrix(ref, ann, 3) == sk_confusion(ref, ann, labels=[0, 1, 2])).all()
    assert f.compared == len(ref)
    assert f.agreement == pytest.approx(accuracy_score(ref, ann))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # sklearn warns about ill-defined F1 and kappa, and answers 0 / nan
        assert f.macro_f1 == pytest.approx(f1_score(ref, ann, average="macro"))
        kappa = cohen_kappa_score(ref, ann, labels=[0, 1, 2])
    if np.isnan(kappa):
        assert f.kappa is None
    else:
        assert f.kappa == pytest.approx(kappa)
    p, r, f1, support = precision_recall_fscore_support(ref, ann, labels=[0, 1, 2], zero_division=0)
    for i, lab in enumerate("ABC"):
        assert f.per_option[lab]["precision"] == pytest.approx(p[i])
        assert f.per_option[lab]["recall"] == pytest.approx(r[i])
        assert f.per_option[lab]["f1"] == pytest.approx(f1[i])
        assert f.per_option[lab]["support"] == support[i]
    ci = binomtest(int(np.trace(matrix)), len(ref)).proportion_ci(method="wilson")
    assert f.agreement_ci95 == pytest.approx((ci.low, ci.high))
    counts = np.bincount(ref, minlength=3)
    assert f.majority_option == "ABC"[int(np.argmax(counts))]
    assert f.majority_baseline == pytest.approx(counts.max() / len(ref))


def test_figures_of_random_labelings_equal_scikit_learn():
    rng = np.random.default_rng(11)
    for _ in range(50):
        n = int(rng.integers(2, 60))
        ref = rng.integers(0, 3, n)
        ann = np.where(rng.random(n) < 0.6, ref, rng.integers(0, 3, n))
        f = figures(confusion_matrix(ref, ann, 3), ("A", "B", "C"))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert f.macro_f1 == pytest.approx(f1_score(ref, ann, average="macro"))
            kappa = cohen_kappa_score(ref, ann)
        assert (f.kappa is None and np.isnan(kappa)) or f.kappa == pytest.approx(kappa)


@pytest.mark.parametrize("only_a, only_b", [(0, 0), (3, 12), (7, 7), (0, 30), (400, 520), (5200, 5000), (20000, 19500)])
def test_mcnemar_p_equals_the_exact_binomial_test(only_a, only_b):
    from annotate.evaluate import mcnemar_p

    want = binomtest(only_a, only_a + only_b).pvalue if only_a + only_b else 1.0
    assert mcnemar_p(only_a, only_b) == pytest.approx(want, rel=1e-3 if only_a + only_b > 10_000 else 1e-9)


def test_no_frames_gives_no_ratios():
    f = figures(np.zeros((3, 3), dtype=int), OPTIONS["speed"])
    assert (f.compared, f.agreement, f.macro_f1, f.kappa, f.majority_baseline) == (0, None, None, None, None)


# -- evaluate on a real store -----------------------------------------------------------------------
def _aligned(cat: str, choose) -> tuple[list[str], list[str], list[str]]:
    """Keys, reference and annotation of the frames set A and the reference both state, by hand."""
    ref = {r["key"]: r for r in reference_rows()}
    keys, r_vals, a_vals = [], [], []
    for i, k in enumerate(KEYS):
        if k in INVALID_A or k not in ref or ref[k][cat] is None:
            continue
        keys.append(k)
        r_vals.append(ref[k][cat])
        a_vals.append(choose(i)[cat])
    return keys, r_vals, a_vals


def test_evaluate_figures_per_category_equal_scikit_learn(store):
    report = evaluate(store, reference_table(), set_id=SET_A[:6])
    (s,) = report.sets
    assert s.set_id == SET_A and s.frames == 20 and s.with_reference == 18
    assert s.not_compared == {"lane": "the reference has no lane"}
    assert list(s.categories) == ["direction", "speed", "emergency"]
    for cat in ("direction", "speed"):
        keys, ref, ann = _aligned(cat, choices_a)
        r = s.categories[cat]
        assert r.compared == len(keys)
        assert r.coverage == pytest.approx(len(keys) / 20)
        labels = list(OPTIONS[cat])
        assert (r.figures.confusion == sk_confusion(ref, ann, labels=labels)).all()
        assert r.figures.agreement == pytest.approx(accuracy_score(ref, ann))
        assert r.figures.macro_f1 == pytest.approx(f1_score(ref, ann, average="macro"))
        assert r.figures.kappa == pytest.approx(cohen_kappa_score(ref, ann))
    # tok00..tok17 are in the reference, tok07 is invalid: 17 compared, 5 of them disagree (i % 4 == 0)
    assert s.categories["direction"].compared == 17 and s.categories["direction"].invalid_annotation == 1
    assert s.categories["direction"].no_reference == 2  # tok18, tok19
    assert s.categories["speed"].compared == 16 and s.categories["speed"].no_reference == 3  # tok03: null speed
    emergency = s.categories["emergency"].figures
    assert (emergency.agreement, emergency.kappa) == (1.0, None)  # one option on both sides: kappa undefined
    got = [d for d in s.disagreements.to_pylist() if d["category"] == "direction"]
    want = [{"key": k, "category": "direction", "annotation": a, "reference": r}
            for k, r, a in zip(*_aligned("direction", choices_a)) if a != r]
    assert got == want and len(got) == 5


def test_every_set_is_evaluated_without_set_and_to_dict_is_json(store):
    report = evaluate(store, reference_table())
    assert [s.set_id for s in report.sets] == [SET_A, SET_B]
    b = report.set(SET_B)
    assert b.frames == 16 and b.categories["direction"].compared == 16
    data = json.loads(json.dumps(report.to_dict(disagreements=True)))
    assert data["reference"]["dataset"] == "nuscenes" and data["reference"]["keys"] == len(REF_KEYS)
    d = data["sets"][0]["categories"]["direction"]
    assert d["labels"] == list(OPTIONS["direction"]) and sum(map(sum, d["confusion"])) == d["compared"] == 17
    assert data["sets"][0]["disagreement_count"] == len(data["sets"][0]["disagreements"])
    text = report.to_text()
    assert f"annotation set {SET_A}" in text and "lane: not compared (the reference has no lane)" in text
    assert "direction: rows reference, columns annotation" in text


def test_two_sets_against_one_reference_are_paired_frame_by_frame(store):
    ref = {r["key"]: r for r in reference_rows()}
    pairs = {p.category: p for p in evaluate(store, reference_table()).paired}
    assert set(pairs) == {"direction", "speed", "emergency"}  # lane: the reference has none
    for cat, p in pairs.items():
        assert (p.set_a, p.set_b) == (SET_A, SET_B)
        shared = [i for i in range(16) if KEYS[i] not in INVALID_A and ref[KEYS[i]][cat] is not None]
        right_a = {i for i in shared if choices_a(i)[cat] == ref[KEYS[i]][cat]}
        right_b = {i for i in shared if choices_b(i)[cat] == ref[KEYS[i]][cat]}
        assert p.frames == len(shared)
        assert (p.only_a, p.only_b) == (len(right_a - right_b), len(right_b - right_a))
        assert p.agreement_a == pytest.approx(len(right_a) / len(shared))
        assert p.p_value == pytest.approx(binomtest(p.only_a, p.only_a + p.only_b).pvalue if p.only_a + p.only_b else 1)
    assert pairs["direction"].only_a + pairs["direction"].only_b > 0  # B differs from A on every 5th frame
    assert evaluate(store, reference_table(), SET_A).paired == []


def test_categories_can_be_chosen_and_an_unknown_one_is_refused(store):
    report = evaluate(store, reference_table(), SET_A, categories=["speed"])
    assert list(report.sets[0].categories) == ["speed"]
    with pytest.raises(EvalError, match=r"unknown category 'sped'; categories: direction, lane, speed, emergency"):
        evaluate(store, reference_table(), SET_A, categories=["sped"])


def test_no_shared_key_is_refused_with_examples_of_both(store):
    rows = [dict(r, key=f"other-{r['key']}") for r in reference_rows()]
    with pytest.raises(EvalError, match=r"no key of store .* is in the reference .*e\.g\. store 'tok\d+', reference 'other-tok00'"):
        evaluate(store, reference_table(rows))


def test_an_unknown_set_is_refused_listing_the_known_ones(store):
    with pytest.raises(AnnotationSetError, match=rf"'feedbeef' is not in store .*{SET_A} \(model model-a.*{SET_B} \(model model-b"):
        evaluate(store, reference_table(), set_id="feedbeef")


def test_a_reference_for_another_dataset_is_refused(store):
    rows = [dict(r, dataset="bench2drive") for r in reference_rows()]
    with pytest.raises(EvalError, match=r"reference is for bench2drive but the store's rows come from nuscenes"):
        evaluate(store, reference_table(rows))


@pytest.mark.parametrize("change, message", [
    (lambda rows: rows[2].update(speed="FAST"), r"key 'tok02' has speed 'FAST', not one of ACCELERATE, DECELERATE"),
    (lambda rows: rows.append(dict(rows[0])), r"key 'tok00' appears more than once"),
    (lambda rows: [r.pop("key") for r in rows], r"no 'key' column"),
])
def test_a_bad_reference_is_refused_naming_the_key(store, change, message):
    rows = reference_rows()
    change(rows)
    with pytest.raises(EvalError, match=message):
        evaluate(store, reference_table(rows))


def test_folder_rows_accept_any_reference_dataset(tmp_path):
    """Rows of a folder or manifest source carry no dataset: the keys alone decide."""
    root = tmp_path / "store"
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="f").write(
        store_rows(KEYS, choices_a, model_id="model-a", source="manifest"))
    assert evaluate(root, reference_table()).sets[0].categories["direction"].compared == 18  # none invalid


# -- one set against another ------------------------------------------------------------------------
def test_against_set_compares_two_sets_of_one_store(store):
    report = compare_sets(store, SET_A, SET_B)
    (s,) = report.sets
    assert report.reference["kind"] == "annotation_set" and report.reference["annotation_set"] == SET_B
    assert s.frames == 20 and s.with_reference == 16
    assert s.not_compared == {}
    d = s.categories["direction"]
    both = [i for i in range(16) if KEYS[i] not in INVALID_A]
    b = [choices_b(i)["direction"] for i in both]
    a = [choices_a(i)["direction"] for i in both]
    assert d.compared == 15 and d.invalid_annotation == 1 and d.coverage == pytest.approx(15 / 20)
    assert (d.figures.confusion == sk_confusion(b, a, labels=list(OPTIONS["direction"]))).all()
    assert d.figures.kappa == pytest.approx(cohen_kappa_score(b, a))
    assert d.figures.agreement == pytest.approx(11 / 15)  # B differs on tok00, tok05, tok10, tok15
    assert s.categories["lane"].figures.agreement == 1.0
    with pytest.raises(EvalError, match="both name annotation set"):
        compare_sets(store, SET_A, SET_A[:5])


# -- the command ------------------------------------------------------------------------------------
def _realad(*args: str):
    from annotate.cli import app

    return CliRunner().invoke(app, list(map(str, args)))


def _error_line(result) -> str:
    lines = [ln for ln in result.output.splitlines() if ln.strip()]
    assert result.exit_code == 2, result.output
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    return lines[0]


def test_eval_prints_agreement_and_kappa_per_category(store, ref_file):
    r = _realad("eval", store, "--reference", ref_file, "--set", SET_A)
    assert r.exit_code == 0, r.output
    table = r.output.split("annotation set")[1]
    assert ("category   compared  no ref  invalid  coverage  agreement       95% CI  macro-F1  kappa  majority baseline"
            in table)
    want = evaluate(store, reference_table(), SET_A).sets[0].categories["direction"].figures
    line = next(ln for ln in table.splitlines() if ln.strip().startswith("direction "))
    assert f"{100 * want.agreement:.1f}%" in line and f"{want.kappa:.3f}" in line and "85.0%" in line


def test_eval_json_is_the_report_dict(store, ref_file):
    r = _realad("eval", store, "--reference", ref_file, "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.output)
    want = evaluate(store, reference_table()).to_dict()
    assert data["sets"] == want["sets"] and data["reference"]["path"] == str(ref_file)


def test_eval_against_set_on_the_command_line(store, tmp_path):
    r = _realad("eval", store, "--set", SET_A, "--against-set", SET_B[:6], "--json", "--plots", tmp_path)
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["sets"][0]["categories"]["direction"]["agreement"] == pytest.approx(11 / 15)
    assert (tmp_path / f"{SET_A}_vs_{SET_B}_lane_confusion.png").stat().st_size > 5000
    assert "needs --set A" in _error_line(_realad("eval", store, "--against-set", SET_B))


def test_eval_refusals_are_one_line_and_exit_2(store, ref_file, tmp_path):
    line = _error_line(_realad("eval", store, "--reference", ref_file, "--set", "feedbeef"))
    assert SET_A in line and SET_B in line
    assert "unknown category" in _error_line(_realad("eval", store, "--reference", ref_file, "--category", "turn"))
    other = tmp_path / "other.parquet"
    pq.write_table(reference_table([dict(r, key="x" + r["key"]) for r in reference_rows()]), other)
    assert "no key of store" in _error_line(_realad("eval", store, "--reference", other))
    b2d = tmp_path / "b2d.parquet"
    pq.write_table(reference_table([dict(r, dataset="bench2drive") for r in reference_rows()]), b2d)
    assert "reference is for bench2drive" in _error_line(_realad("eval", store, "--reference", b2d))
    assert "keeps no reference" in _error_line(_realad("eval", store, "--section", "agreement"))
    assert "give one of" in _error_line(_realad("eval", store, "--reference", ref_file, "--reference-root", tmp_path))
    assert "needs --source" in _error_line(_realad("eval", store, "--reference-root", tmp_path))


def test_eval_writes_disagreements_and_plots(store, ref_file, tmp_path):
    out = tmp_path / "dis.jsonl"
    r = _realad("eval", store, "--reference", ref_file, "--set", SET_A, "--disagreements", out,
                "--plots", tmp_path / "plots")
    assert r.exit_code == 0, r.output
    rows = [json.loads(x) for x in out.read_text().splitlines()]
    want = evaluate(store, reference_table(), SET_A).sets[0].disagreements.to_pylist()
    assert rows == [{"annotation_set": SET_A, **w} for w in want]
    pngs = sorted(p.name for p in (tmp_path / "plots").iterdir())
    assert pngs == sorted([f"{SET_A}_{c}_confusion.png" for c in ("direction", "speed", "emergency")]
                          + [f"{SET_A}_categories.png"])
    for name in pngs:
        data = (tmp_path / "plots" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000
    from PIL import Image

    with Image.open(tmp_path / "plots" / f"{SET_A}_direction_confusion.png") as im:
        assert im.size == (640, 520)
        pixels = np.asarray(im.convert("RGB"))
        assert (pixels < 200).any() and len(np.unique(pixels.reshape(-1, 3), axis=0)) > 20  # drawn, not blank


# -- on a real `realad demo` output -----------------------------------------------------------------
def test_eval_on_a_real_demo_prints_agreement_and_kappa_per_category(tmp_path):
    """The issue's "done when": the demo's store against the reference its own ego motion implies.

    The figures are recounted here from the store's rows and `compute_reference` directly, and the
    demo's own closing lines show the same table.
    """
    from annotate.reference import compute_reference
    from store import open_store

    out = tmp_path / "demo"
    demo = _realad("demo", "--out", out, "--frames", "6", "--quiet")
    assert demo.exit_code == 0, demo.output
    root, store_dir = out / "nuscenes", out / "store"
    r = _realad("eval", store_dir, "--reference-root", root, "--source", "nuscenes", "--version", "v1.0-mini")
    assert r.exit_code == 0, r.output
    ref = {x["key"]: x for x in compute_reference(root, "nuscenes", version="v1.0-mini").to_pylist()}
    with open_store(store_dir) as st:
        rows = st.sql("SELECT key, direction, speed, emergency FROM annotations").to_pylist()
    assert len(rows) == 6 and set(ref) >= {x["key"] for x in rows}
    table = r.output.split("majority baseline")[1]
    for cat in ("direction", "speed", "emergency"):
        pairs = [(ref[x["key"]][cat], x[cat]) for x in rows if ref[x["key"]][cat] is not None and x[cat] is not None]
        assert len(pairs) == 6  # every demo frame has a reference direction, speed and emergency
        agreement = sum(a == b for a, b in pairs) / len(pairs)
        line = next(ln for ln in table.splitlines() if ln.strip().startswith(cat + " "))
        assert f"{100 * agreement:.1f}%" in line, line
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            kappa = cohen_kappa_score(*zip(*pairs))
        assert (f"{kappa:.3f}" if not np.isnan(kappa) else "n/a") in line, line
        assert line in demo.output  # `realad demo` ends with the same figures
    assert "lane: not compared (the reference has no lane)" in r.output


def test_eval_reads_a_jsonl_reference_the_reference_module_wrote(store, tmp_path):
    from annotate.reference import SCHEMA, write_reference

    path = write_reference(pa.Table.from_pylist(reference_rows(), schema=SCHEMA), tmp_path / "ref.jsonl")
    r = _realad("eval", store, "--reference", path, "--set", SET_A, "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.output)["sets"] == evaluate(store, reference_table(), SET_A).to_dict()["sets"]


def test_plots_without_matplotlib_name_the_install_command(store, ref_file, tmp_path, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)  # `from matplotlib.figure import ...` fails
    line = _error_line(_realad("eval", store, "--reference", ref_file, "--set", SET_A, "--plots", tmp_path / "p"))
    assert 'pip install -e ".[plots]"' in line


def test_eval_without_a_reference_option_uses_the_one_the_store_keeps(tmp_path):
    from annotate.reference import SCHEMA
    from store.references import add_reference

    root = tmp_path / "store"
    StoreWriter(root, embedding_dim=DIM, encoder_id=ENCODER, run_id="a").write(
        store_rows(KEYS, choices_a, model_id="model-a", invalid=INVALID_A))
    add_reference(root, pa.Table.from_pylist(reference_rows(), schema=SCHEMA))
    r = _realad("eval", root, "--json")
    assert r.exit_code == 0, r.output
    data = json.loads(r.output)
    assert data["sets"] == evaluate(root, reference_table()).to_dict()["sets"]
    assert data["reference"]["stored"].endswith("reference.parquet")
    assert evaluate(root, None).sets[0].categories["direction"].compared == 17


def test_plots_of_an_annotation_that_is_always_wrong_or_always_right(store, tmp_path):
    """Agreement 0 and 1 put the interval's end on the bar: the error bars must still draw."""
    from annotate.evaluate_plots import write_plots

    rows = [dict(r, direction=_opt("direction", KEYS.index(r["key"]) + 1) if r["key"] in KEYS else r["direction"])
            for r in reference_rows()]
    report = evaluate(store, reference_table(rows), SET_A)
    f = report.sets[0].categories["direction"].figures
    assert f.agreement == 0.0 and f.agreement_ci95[0] == 0.0
    assert report.sets[0].categories["emergency"].figures.agreement_ci95[1] == 1.0
    paths = write_plots(report, tmp_path)
    assert all(p.stat().st_size > 5000 for p in paths)
