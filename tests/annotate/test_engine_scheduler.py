"""The engine's scheduler (annotate/scheduler.py): what it promises beyond "every frame stored".

- a slow request delays only its own frame, and new frames enter while it waits;
- a regeneration is sent as soon as its answer is judged, before later frames' requests;
- at most a window of frames is in progress, whatever the dataset's size;
- the in-process hf backend gets batches of one prompt kind, greedy or seeded, of --batch-size;
- every server going down mid-run stops it with finished frames committed, and a rerun resumes.

Served runs go to the tests' own loopback double of a vLLM server (``serving.RecordingServer``,
no model: answers are instant and valid) behind the tests' fault proxy; the hf run uses a real
tiny Qwen2-VL. The text encoder is the tiny real one (tests/fixtures/tiny_encoder.py).
"""
from __future__ import annotations

import json
import threading
from pathlib import Path

import pytest
from PIL import Image
from serving import FaultProxy, RecordingServer, prompt_of

import store
from annotate.context import WorkContext
from annotate.engine import (
    AnnotateConfig,
    BackendStopped,
    Prompts,
    derive_seed,
    open_backend,
    run_annotate,
    set_identity_for,
)
from annotate.scheduler import annotate_frames
from annotate.sources import open_source
from prompts import load_prompt
from store.encoder import load_encoder


@pytest.fixture(scope="module")
def encoder(tiny_encoder_dir):
    return load_encoder(str(tiny_encoder_dir))


def _folder(root: Path, n: int) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    for i in range(n):
        Image.new("RGB", (64, 48), (i * 7 % 256, 90, 200 - i % 150)).save(root / f"f{i:03d}.jpg")
    return root


def _served_cfg(root, store_dir, url, **options) -> AnnotateConfig:
    return AnnotateConfig(root=str(root), store=str(store_dir), model=None, source="folder", backend="openai",
                          progress=False, backend_options={"servers": (url,), **options})


def _context(cfg: AnnotateConfig, encoder, backend=None) -> WorkContext:
    backend = backend or open_backend(cfg)
    identity = set_identity_for(cfg, encoder.id, backend)
    return WorkContext(cfg=cfg, prompts=Prompts(cfg), backend=backend, encoder=encoder,
                       base=dict(identity, run_id="test"))


def _key_of(body) -> str:
    return body["_key"] if "_key" in body else ""


def test_a_slow_request_delays_only_its_own_frame(tmp_path, encoder):
    # the proxy holds the first request until the test has every other frame back: a scheduler that
    # made the others wait for it would never get there, and the hold would run out its 60 s instead
    root = _folder(tmp_path / "imgs", 12)
    release = threading.Event()
    with RecordingServer("vllm") as srv, \
            FaultProxy(srv.url, schedule={1: "delay"}, delay_s=60.0, release=release) as proxy:
        ctx = _context(_served_cfg(root, tmp_path / "st", proxy.url, concurrency=2, request_timeout=120), encoder)
        frames = list(open_source("folder", str(root)).frames())
        keys = []
        for row in annotate_frames(frames, ctx):
            keys.append(row["key"])
            if len(keys) == len(frames) - 1:
                release.set()  # the 11 others went through while the first was held
        ctx.backend.close()
    assert sorted(keys) == [f.key for f in frames]  # every frame once
    assert proxy.faults["delay"] == 1 and proxy.received == 24  # the slow request was waited for, not retried
    assert proxy.released == 1, "the held request ran out its 60 s: the other frames waited for it"
    assert keys[-1] == frames[0].key  # its frame finished last


def test_a_regeneration_is_sent_as_soon_as_its_answer_is_judged(tmp_path, encoder):
    root = _folder(tmp_path / "imgs", 4)
    with RecordingServer("vllm", off_list_first=1) as srv:  # the first command answer is off the list
        ctx = _context(_served_cfg(root, tmp_path / "st", srv.url, concurrency=1), encoder)
        frames = list(open_source("folder", str(root)).frames())
        rows = {r["key"]: r for r in annotate_frames(frames, ctx)}
        ctx.backend.close()
        bodies = list(srv.bodies)
    command = load_prompt("paper_command")
    first = frames[0].key
    assert rows[first]["command_attempts"] == 2 and rows[first]["command_valid"]
    seed = derive_seed(0, first, command.sha256, 2)
    assert rows[first]["command_seeds"] == [None, seed]
    # one lane: strategy 0, command 0 (judged invalid), then at once its regeneration, then frame 1
    assert [prompt_of(b) == command.text for b in bodies[:3]] == [False, True, True]
    assert bodies[2]["seed"] == seed and "seed" not in bodies[3]
    assert len(bodies) == 2 * len(frames) + 1


def test_frames_in_progress_stay_within_the_window(tmp_path, encoder):
    root = _folder(tmp_path / "imgs", 80)
    with RecordingServer("vllm") as srv:
        ctx = _context(_served_cfg(root, tmp_path / "st", srv.url, concurrency=3), encoder)
        listed = list(open_source("folder", str(root)).frames())
        pulled, most = [0], [0]

        def frames():
            for f in listed:
                pulled[0] += 1
                yield f

        out = 0
        for _ in annotate_frames(frames(), ctx):
            out += 1
            most[0] = max(most[0], pulled[0] - out)
        ctx.backend.close()
    assert out == 80 and ctx.window == 6
    # in progress + decoded ahead (prefetch and preparation, each min(window, 32) deep) + finished rows
    # not yet embedded (admission stops at 4 embedding batches of 8) + the batch being handed over
    assert most[0] <= ctx.window + 2 * 6 + 4 * 8 + 8 + 1, most[0]


def test_hf_batches_are_one_prompt_kind_of_batch_size(tmp_path, encoder, tiny_vlm):
    from annotate.backends import get_backend

    model = tiny_vlm("qwen2_vl", seed=5)
    root = _folder(tmp_path / "imgs", 10)
    cfg = AnnotateConfig(root=str(root), store=str(tmp_path / "st"), model=model, source="folder", batch_size=4,
                         max_attempts=2, progress=False, backend_options={"device": "cpu", "max_new_tokens": 6})
    backend = get_backend("hf", model, device="cpu", batch_size=4, max_new_tokens=6)
    calls: list[list] = []
    real_submit = backend.submit

    def recording_submit(requests):  # the real submit, watched
        calls.append([(r.prompt[:30], r.seed is None) for r in requests])
        return real_submit(requests)

    backend.submit = recording_submit
    s = run_annotate(cfg, backend=backend, encoder=encoder)
    assert s.processed == 10 and s.regenerations == 20  # a random model: every answer invalid, so 2 attempts each
    assert sum(len(c) for c in calls) == 40
    for c in calls:
        assert 1 <= len(c) <= 4 and len(set(c)) == 1, c  # one prompt, all greedy or all seeded
    greedy = [len(c) for c in calls if c[0][1]]
    assert greedy.count(4) >= 4  # 10 frames x 2 prompts greedy: full batches but for the remainders
    # the same frames again give the same batches and answers (one lane: dispatch order is fixed)
    calls_before = list(calls)
    calls.clear()
    run_annotate(AnnotateConfig(**{**cfg.__dict__, "store": str(tmp_path / "st2")}), backend=backend, encoder=encoder)
    assert calls == calls_before
    with store.open_store(cfg.store) as a, store.open_store(str(tmp_path / "st2")) as b:
        q = "SELECT key, strategy_raw, command_raw FROM annotations ORDER BY key"
        assert a.sql(q).to_pylist() == b.sql(q).to_pylist()


def test_every_server_down_mid_run_commits_finished_frames_then_a_rerun_completes(tmp_path, encoder):
    root = _folder(tmp_path / "imgs", 10)
    st = tmp_path / "st"
    srv = RecordingServer("vllm").start()
    proxy = FaultProxy(srv.url, after=(8, lambda: proxy.go_down())).start()
    try:
        cfg = _served_cfg(root, st, proxy.url, concurrency=2, max_retries=20, server_down_after=1.0)
        cfg.frames_per_shard = 2
        with pytest.raises(BackendStopped, match=r"every server is down.*rerun the same command") as e:
            run_annotate(cfg, encoder=encoder)
        assert "\n" not in str(e.value)
        with store.open_store(st) as opened:
            kept = opened.sql("SELECT key, error FROM annotations_all").to_pylist()
        # a stored frame had both its answers relayed; the proxy goes down after its 8th answer, but requests
        # already under way may still be relayed before it does, so bound by what it relayed, not by 8
        assert 2 <= len(kept) <= proxy.forwarded // 2 and all(r["error"] is None for r in kept)
        record = json.loads(next((st / "runs").glob("*.json")).read_text())
        assert record["status"] == "stopped" and "every server is down" in record["error"]
        # what the client counts as answered is what the proxy relayed (8, or 9 when one was under way)
        assert record["summary"]["backend_stats"]["servers"][proxy.url]["answered"] == proxy.forwarded >= 8
        # another server (another URL) resumes the same annotation set
        again = run_annotate(_served_cfg(root, st, srv.url), encoder=encoder)
        assert again.skipped_done == len(kept) and again.processed == 10 - len(kept)
    finally:
        proxy.go_down()
        srv.go_down()
    with store.open_store(st) as opened:
        keys = opened.sql("SELECT key FROM annotations_all").column("key").to_pylist()
    assert sorted(keys) == sorted(f"f{i:03d}" for i in range(10))
