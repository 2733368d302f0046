"""The bundled demo model, through the ordinary hf backend, on held-out generated scenes.

These tests would catch a model that does not read its image, and a backend whose batching,
left padding or image routing mixes frames up: every frame is scored against its own scene,
answers must not depend on the batch order or on the prompts batched alongside, and the same
frames with their images rotated by one must score badly.
"""
import json
import random

import pytest
from lanes import lane

import schemas
from annotate import parse
from annotate.backends import DEMO_MODEL_DIR, GenRequest, get_backend
from annotate.demo.run import agreement, ask_commands, heldout_scenes, parsed_choices
from prompts import load_prompt

N = 32
THRESHOLD = 0.9


@pytest.fixture(scope="module")
@lane("slow")  # the demo VLM, which its users run over the demo frames
def backend():
    assert (DEMO_MODEL_DIR / "config.json").is_file(), f"demo model missing in {DEMO_MODEL_DIR}; run python -m annotate.demo.train"
    return get_backend("hf", "demo", batch_size=8)


@pytest.fixture(scope="module")
def frames():
    return heldout_scenes(N)


@pytest.fixture(scope="module")
def constrained_choices(backend, frames):
    return parsed_choices(ask_commands(backend, frames, constrained=True))


def test_demo_model_is_small_and_a_real_architecture():
    cfg = json.loads((DEMO_MODEL_DIR / "config.json").read_text())
    assert cfg["model_type"] == "qwen2_vl"
    size = sum(p.stat().st_size for p in DEMO_MODEL_DIR.rglob("*") if p.is_file())
    assert size < 10 * 2**20, size


def test_constrained_agreement_per_category(constrained_choices, frames):
    assert all(c is not None for c in constrained_choices)
    agree = agreement(constrained_choices, frames)
    assert all(v >= THRESHOLD for v in agree.values()), agree


def test_rare_options_are_recognised(constrained_choices, frames):
    """Not just the majority class: where a scene needs a brake, a park, a lane change, a turn or a
    speed other than DECELERATE, the model says so in most cases (pooled: each option has few frames)."""
    default = {"direction": "CONTINUE_STRAIGHT", "lane": "KEEP_LANE", "speed": "DECELERATE", "emergency": "NO_ACTION"}
    cases = [(i, cat) for i, s in enumerate(frames) for cat in schemas.CATEGORIES if s.commands[cat] != default[cat]]
    assert len(cases) >= 15
    hit = sum(constrained_choices[i][cat] == frames[i].commands[cat] for i, cat in cases)
    assert hit >= 0.8 * len(cases), (hit, len(cases))


def test_images_routed_to_their_own_frames(backend, frames, constrained_choices):
    """The same frames with images rotated by one: the answers follow the images, not the positions."""
    rotated = frames[1:] + frames[:1]
    reqs = [GenRequest(image=r.image, prompt=load_prompt("paper_command").text, constrained=True) for r in rotated]
    choices = parsed_choices(backend.generate(reqs))
    assert choices == constrained_choices[1:] + constrained_choices[:1]
    assert min(agreement(choices, frames).values()) < THRESHOLD  # scored against the wrong scenes


def test_mixed_prompt_batches_do_not_depend_on_order(backend, frames):
    """Strategy and free command prompts batched together (left padding), in two orders: same answers."""
    sub = frames[:16]
    prompts = [load_prompt("paper_strategy").text, load_prompt("paper_command").text]
    reqs = [GenRequest(image=s.image, prompt=prompts[i % 2]) for i, s in enumerate(sub)]
    answers = backend.generate(reqs)
    order = list(range(len(reqs)))
    random.Random(0).shuffle(order)
    shuffled = backend.generate([reqs[i] for i in order])
    assert [shuffled[order.index(i)] for i in range(len(reqs))] == answers
    for i, (s, a) in enumerate(zip(sub, answers)):
        if i % 2:
            r = parse.parse_command(a)
            assert r.ok, a
        else:
            assert parse.parse_strategy(a).ok, a
    cmd = [parse.parse_command(a).choices for a in answers[1::2]]
    agree = agreement(cmd, sub[1::2])
    assert min(agree.values()) >= 0.75, agree


def test_strategy_names_what_matters(backend, frames):
    """Greedy strategies are valid and mention the deciding fact of pedestrian / construction scenes."""
    picked = [s for s in frames if s.attributes["pedestrian"] == "in_path" or s.attributes["obstacle"]][:6]
    assert picked
    answers = backend.generate([GenRequest(image=s.image, prompt=load_prompt("paper_strategy").text) for s in picked])
    named = 0
    for s, a in zip(picked, answers):
        r = parse.parse_strategy(a)
        assert r.ok, a
        word = "pedestrian" if s.attributes["pedestrian"] else "construction"
        named += word in a
    assert named >= len(picked) - 1, answers


def test_realad_demo_end_to_end(tmp_path):
    """`realad demo` writes a nuScenes layout with ground truth, annotates it, and stores valid rows."""
    from typer.testing import CliRunner

    from annotate.cli import app

    out = tmp_path / "demo"
    res = CliRunner().invoke(app, ["demo", "--out", str(out), "--frames", "8", "--quiet"])
    assert res.exit_code == 0, res.output
    truth = json.loads((out / "nuscenes" / "ground_truth.json").read_text())
    assert len(truth) == 8
    from store import open_store

    st = open_store(out / "store")
    try:
        rows = st.sql("SELECT key, direction, lane, speed, emergency, command_valid, strategy_valid FROM annotations").to_pylist()
    finally:
        st.close()
    assert sorted(r["key"] for r in rows) == sorted(truth)
    assert all(r["command_valid"] and r["strategy_valid"] for r in rows)
    agree = sum(r[c] == truth[r["key"]]["commands"][c] for r in rows for c in schemas.CATEGORIES)
    assert agree >= 0.8 * 4 * len(rows)
    assert "realad query" in res.output and "realad show" in res.output


def test_realad_demo_refuses_a_folder_it_did_not_make(tmp_path):
    from typer.testing import CliRunner

    from annotate.cli import app

    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "precious.txt").write_text("user data")
    res = CliRunner().invoke(app, ["demo", "--out", str(tmp_path), "--frames", "2", "--quiet"])
    assert res.exit_code == 2 and "was not made by `realad demo`" in res.output
    assert (tmp_path / "store" / "precious.txt").read_text() == "user data"  # nothing deleted


def test_realad_demo_out_must_be_a_writable_folder(tmp_path):
    """--out naming a file, a path below a file, or an unwritable folder: one line, exit 2, nothing written."""
    import os

    from typer.testing import CliRunner

    from annotate.cli import app

    (tmp_path / "a-file").write_text("user data")
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        cases = [(tmp_path / "a-file", "is a file"), (tmp_path / "a-file" / "demo", "is a file")]
        if os.geteuid() != 0:  # root writes anywhere: the permission case only means something for users
            cases.append((locked / "demo", "not writable"))
        for out, msg in cases:
            res = CliRunner().invoke(app, ["demo", "--out", str(out), "--frames", "1", "--quiet"])
            assert res.exit_code == 2, (out, res.output)
            assert res.output.startswith("error: ") and msg in res.output and len(res.output.splitlines()) == 1
        assert (tmp_path / "a-file").read_text() == "user data" and not any(locked.iterdir())
    finally:
        locked.chmod(0o700)
