"""`realad eval`'s quality sections as the options ask: grounding skipped or refused when the boxes
cannot be had, --section and --category applied (or refused) everywhere, the nuScenes version never
guessed, frames without a pose left out of grounding, and example keys in the text output.

On the planted store of tests/fixtures/quality_store.py (a real nuScenes layout, a real store).
"""
from __future__ import annotations

import json

import pytest
import quality_store as qs
from cli_checks import one_error_line as _error_line
from typer.testing import CliRunner

from annotate.evaluate import evaluate, quality
from annotate.quality import QualityError
from annotate.reference import compute_reference, reference_info
from annotate.reference.fileformat import METADATA_KEY


def _realad(*args):
    from annotate.cli import app

    return CliRunner().invoke(app, list(map(str, args)))


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    return qs.build(tmp_path_factory.mktemp("planted-options"))


@pytest.fixture(scope="module")
def no_boxes(tmp_path_factory):
    """The planted store, its dataset without sample_annotation.json (the reference needs none)."""
    root, store, keys = qs.build(tmp_path_factory.mktemp("planted-no-boxes"))
    (root / "v1.0-mini" / "sample_annotation.json").unlink()
    return root, store, keys


def test_a_dataset_without_boxes_skips_grounding_and_prints_everything_else(no_boxes):
    root, store, _ = no_boxes
    out = _realad("eval", store, "--reference-root", root, "--source", "nuscenes")
    assert out.exit_code == 0, out.output
    assert "agreement" in out.output and "strategy health" in out.output and "contradictions" in out.output
    lines = [ln.strip() for ln in out.output.splitlines() if ln.strip().startswith("grounding: not computed")]
    assert len(lines) == 1 and "sample_annotation.json: table missing" in lines[0], out.output
    js = _realad("eval", store, "--reference-root", root, "--source", "nuscenes", "--json")
    assert js.exit_code == 0, js.output
    (s,) = json.loads(js.output)["sets"]
    assert "table missing" in s["quality"]["skipped"]["grounding"] and "health" in s["quality"]


def test_section_grounding_asked_for_and_impossible_is_one_error_line(no_boxes, planted):
    root, store, _ = no_boxes
    line = _error_line(_realad("eval", store, "--reference-root", root, "--source", "nuscenes",
                               "--section", "grounding"))
    assert "grounding" in line and "sample_annotation.json: table missing" in line
    _, bare, _ = planted  # a store that keeps no reference, no dataset given
    line = _error_line(_realad("eval", bare, "--section", "grounding"))
    assert "--reference-root ROOT --source nuscenes" in line


def test_without_a_reference_grounding_is_skipped_with_its_reason(planted):
    _, store, _ = planted
    out = _realad("eval", store)
    assert out.exit_code == 0, out.output
    assert "grounding: not computed (needs the dataset's 3D boxes: give --reference-root ROOT --source nuscenes (or bench2drive))" \
        in out.output


def test_against_set_refuses_a_quality_section_in_one_line(planted):
    _, store, _ = planted
    line = _error_line(_realad("eval", store, "--set", "a", "--against-set", "b", "--section", "health"))
    assert "--against-set" in line and "--section health" in line


def test_category_narrows_contradictions_and_flicker(planted):
    root, store, keys = planted
    js = _realad("eval", store, "--reference-root", root, "--source", "nuscenes", "--category", "direction", "--json")
    assert js.exit_code == 0, js.output
    (s,) = json.loads(js.output)["sets"]
    q = s["quality"]
    assert set(q["contradictions"]["categories"]) == {"direction"}
    assert {(f["key"], f["category"]) for f in q["contradictions"]["frames"]} == \
        {(k, "direction") for k in qs.planted("contradiction direction", keys)}
    assert set(q["flicker"]["categories"]) == {"direction"}
    assert set(s["categories"]) == {"direction"}
    text = _realad("eval", store, "--reference-root", root, "--source", "nuscenes", "--category", "speed")
    assert text.exit_code == 0, text.output
    (contra,) = [ln for ln in text.output.splitlines() if ln.strip().startswith("contradictions (")]
    (flick,) = [ln for ln in text.output.splitlines() if ln.strip().startswith("flicker (")]
    assert "speed 1/" in contra and "direction" not in contra
    assert "direction" not in flick


def _without_version(ref):
    info = reference_info(ref)
    info["source_options"] = {}
    return ref.replace_schema_metadata({**ref.schema.metadata, METADATA_KEY: json.dumps(info).encode()})


def test_the_nuscenes_version_comes_from_the_reference_or_the_user_never_a_default(planted):
    root, store, keys = planted
    ref = compute_reference(root, "nuscenes")  # the source's default version, recorded as read
    assert reference_info(ref)["source_options"]["version"] == "v1.0-mini"
    bare = _without_version(ref)  # a reference that does not say which tables it read
    q = evaluate(store, bare, reference_info={"root": str(root)}).sets[0].quality
    assert q.grounding is None and "--version" in q.skipped["grounding"]
    with pytest.raises(QualityError, match="--version"):
        evaluate(store, bare, reference_info={"root": str(root)}, sections=["grounding"])
    q = evaluate(store, bare, reference_info={"root": str(root)}, version="v1.0-mini").sets[0].quality
    assert q.grounding is not None and q.grounding.frames == len(keys)
    with pytest.raises(QualityError, match="v1.0-trainval"):
        evaluate(store, ref, reference_info={"root": str(root)}, version="v1.0-trainval")
    # the notebook call: no reference recording a version, no version given: said, not guessed
    with pytest.raises(QualityError, match="--version"):
        quality(store, sections=["grounding"], dataset_root=root, source="nuscenes")
    g = quality(store, sections=["grounding"], dataset_root=root, source="nuscenes", version="v1.0-mini")
    assert g.sets[0].quality.grounding.frames == len(keys)


def test_frames_without_an_ego_pose_are_left_out_of_grounding(tmp_path):
    root, store, keys = qs.build(tmp_path)
    (bus,) = qs.planted("hallucination bus", keys)
    path = root / "v1.0-mini" / "sample_data.json"
    records = json.loads(path.read_text())
    front = {r["calibrated_sensor_token"] for r in records if r["sample_token"] == bus and r["is_key_frame"]
             and "CAM_FRONT" in r["filename"]}
    for r in records:
        if r["sample_token"] == bus and r["calibrated_sensor_token"] in front and r["is_key_frame"]:
            r["ego_pose_token"] = "no-such-pose"
    path.write_text(json.dumps(records))
    report = quality(store, sections=["grounding"], dataset_root=root, source="nuscenes", version="v1.0-mini")
    g = report.sets[0].quality.grounding
    assert g.frames == len(keys) - 1 and g.without_boxes == 1
    assert {h["key"] for h in g.hallucinations.to_pylist()} == qs.planted("hallucination pedestrian", keys)
    assert "1 frames without boxes (no ego pose or calibration), left out" in report.to_text()


def test_the_text_output_names_example_keys_for_every_family(planted):
    root, store, keys = planted
    out = _realad("eval", store, "--reference-root", root, "--source", "nuscenes")
    assert out.exit_code == 0, out.output
    text = out.output
    (flicker_key,) = qs.planted("flicker direction", keys)
    assert f"direction A->B->A: {flicker_key} (CONTINUE_STRAIGHT -> LEFT_TURN -> CONTINUE_STRAIGHT)" in text
    (bus,) = qs.planted("hallucination bus", keys)
    (ped,) = qs.planted("hallucination pedestrian", keys)
    assert f"hallucinated: {bus} (bus), {ped} (pedestrian)" in text or \
        f"hallucinated: {ped} (pedestrian), {bus} (bus)" in text
    (length,) = [ln for ln in text.splitlines() if "length in words" in ln]
    (short,) = qs.planted("placeholder", keys)
    assert f"e.g. {short})" in length
    assert any(f"e.g. {k}" in length for k in qs.planted("prompt_copy", keys) | qs.planted("loop", keys))
    (collapse,) = [ln for ln in text.splitlines() if "template collapse" in ln]
    twins = qs.planted("duplicate", keys) | qs.planted("near_duplicate", keys)
    assert any(f"e.g. {k} ~ " in collapse for k in twins)
    (health,) = [ln for ln in text.splitlines() if "strategy health" in ln]
    assert "cut by max_new_tokens 2 " in health and all(k in health for k in qs.truncated(keys))
    (per,) = [ln for ln in text.splitlines() if "per class (" in ln]
    assert '"named": by its word or its group\'s, e.g. "vehicle" for a car' in per
    assert "car: " in per and "mentions grounded" in per and "never named" not in per


def test_section_flicker_asked_for_on_frames_without_a_time_is_one_error_line(tmp_path):
    from store_rows import ENCODER, make_rows

    from schemas import rows_to_table
    from store import StoreWriter

    StoreWriter(tmp_path / "s", embedding_dim=8, encoder_id=ENCODER, run_id="r").write(
        rows_to_table(make_rows(["a", "b", "c"], 8), 8, ENCODER))  # folder rows: no scene, no time
    line = _error_line(_realad("eval", tmp_path / "s", "--section", "flicker"))
    assert line.startswith("error: flicker cannot be computed: no frame has a scene and a time")
    out = _realad("eval", tmp_path / "s")  # part of "all": skipped, saying why
    assert out.exit_code == 0, out.output
    assert "flicker: not computed (no frame has a scene and a time" in out.output


def test_a_reference_file_grounds_against_the_dataset_root_it_records(planted, tmp_path):
    root, store, _ = planted
    ref = tmp_path / "reference.parquet"
    made = _realad("reference", root, "--source", "nuscenes", "--version", "v1.0-mini", "--out", ref)
    assert made.exit_code == 0, made.output
    out = _realad("eval", store, "--reference", ref, "--section", "grounding")
    assert out.exit_code == 0, out.output
    assert "grounding against the 3D boxes" in out.output and "hallucinated" in out.output
    moved = tmp_path / "elsewhere"
    root.rename(moved)  # the recorded root is gone from this machine: skipped, saying where it looked
    try:
        out = _realad("eval", store, "--reference", ref)
        assert out.exit_code == 0, out.output
        assert f"grounding: not computed (the dataset root {root} is not a folder on this machine" in out.output
    finally:
        moved.rename(root)
