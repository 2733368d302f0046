"""The blind baseline end to end: `realad annotate --image-policy blank` makes its own set (the policy in its
identity and in `realad show`), records each attempt's finish reason, and `realad eval --against-set` tells per
category how much of the agreement the image earns."""
from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

import schemas
from annotate.cli import app
from annotate.demo.run import write_demo_dataset
from annotate.engine import AnnotateConfig, run_annotate
from store import open_store

pytestmark = pytest.mark.slow  # runs the demo model over a demo dataset twice (frame and blank)


def _realad(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def blind_store(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("blind")
    root, store = tmp / "nuscenes", tmp / "store"
    write_demo_dataset(root, 6)
    ids = {}
    for policy in ("frame", "blank"):
        cfg = AnnotateConfig(root=str(root), store=str(store), model="demo", source="nuscenes",
                             source_options={"version": "v1.0-mini"}, image_policy=policy, progress=False)
        ids[policy] = run_annotate(cfg).annotation_set
    return root, store, ids


def test_the_blank_policy_is_its_own_set_and_the_frame_policy_keeps_the_old_id(blind_store):
    root, store, ids = blind_store
    assert ids["frame"] != ids["blank"]
    with open_store(store) as st:
        sets = {s["id"]: s for s in st.annotation_sets()}
        rows = st.sql("SELECT annotation_set, image_policy, strategy_text, strategy_finish, command_finish "
                      "FROM annotations").to_pylist()
    assert sets[ids["blank"]]["image_policy"] == "blank" and sets[ids["frame"]]["image_policy"] == "frame"
    s = sets[ids["frame"]]
    old_id = schemas.annotation_set_id(model_key=_model_key(), backend=s["backend"],
                                       strategy_prompt_sha256=s["strategy_prompt_sha256"],
                                       command_prompt_sha256=s["command_prompt_sha256"],
                                       command_mode=s["command_mode"], encoder_id=s["encoder_id"])
    assert old_id == ids["frame"]  # the id a run before image policies existed gave this set
    blind = [r for r in rows if r["annotation_set"] == ids["blank"]]
    # a grey image of one size is one input: the model gives one answer for every frame
    assert len({r["strategy_text"] for r in blind}) == 1
    assert all(r["strategy_finish"] == ["stop"] and r["command_finish"] == ["stop"] for r in rows)
    shown = _realad("show", store, _any_key(store))
    assert shown.exit_code == 0 and "image blank" in shown.output and "image frame" in shown.output
    assert "ended: stop" in shown.output


def _model_key():
    from annotate.identity import model_identity

    return model_identity("demo")


def _any_key(store):
    with open_store(store) as st:
        return st.sql("SELECT min(key) AS k FROM annotations").column("k")[0].as_py()


def test_eval_against_the_blind_twin_says_how_much_the_image_earns(blind_store):
    root, store, ids = blind_store
    r = _realad("eval", store, "--set", ids["frame"], "--against-set", ids["blank"], "--reference-root", root,
                "--source", "nuscenes", "--version", "v1.0-mini", "--json")
    assert r.exit_code == 0, r.output
    (blind,) = json.loads(r.stdout)["blind"]
    assert blind["set"] == ids["frame"] and blind["blind_set"] == ids["blank"]
    d = blind["categories"]["direction"]
    assert d["frames"] == 6 and d["image_gain"] == pytest.approx(d["agreement"] - d["blind_agreement"])
    text = _realad("eval", store, "--reference-root", root, "--source", "nuscenes", "--version", "v1.0-mini").output
    assert f"blind baseline: set {ids['frame']} against its blank-image twin {ids['blank']}" in text
    assert "the image earns" in text


def test_the_report_puts_the_blind_set_beside_the_real_one(blind_store, tmp_path):
    from annotate.reference import compute_reference
    from annotate.report import write_report

    root, store, ids = blind_store
    with open_store(store) as st:
        page = write_report(st, tmp_path / "r.html", reference=compute_reference(root, "nuscenes", version="v1.0-mini"),
                            reference_info={"root": str(root)})
    html = page.path.read_text()
    assert html.count("<h3>Text quality</h3>") == 2  # one per set
    block = html[html.index(f'data-blind="{ids["frame"]} {ids["blank"]}"'):]
    block = block[:block.index("</section>")]
    assert "share the image earns" in block and block.count('class="pair"') == 6  # every frame, side by side
    assert "with the image" in block and "blank image" in block
