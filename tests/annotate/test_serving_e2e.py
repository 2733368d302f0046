"""``realad annotate --backend openai`` end to end, through the real CLI, against a real server.

The server is ``transformers serve`` of the bundled demo model on 127.0.0.1 (tests/fixtures/serving.py);
faults come from the tests' own proxy in front of it (:class:`serving.FaultProxy`), and "a server
killed mid-run" is a real SIGKILL of a real ``transformers serve`` process. The data is the demo's
own generated nuScenes layout. Only the vLLM / SGLang dialects use a test double
(tests/annotate/test_serving_dialects.py), because neither server can run here.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

from serving import FaultProxy, free_port, image_of, prompt_of

import store

REPO = Path(__file__).resolve().parents[2]
MAX_PIXELS = 40_000  # a little above the demo model's own budget (32,000): the server still resizes


def realad(*args: str, env: dict | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    full_env = dict(os.environ, HF_HUB_OFFLINE="1", TRANSFORMERS_OFFLINE="1", **(env or {}))
    return subprocess.run([sys.executable, "-m", "annotate.cli", *args], check=False, capture_output=True, text=True,
                          cwd=REPO, env=full_env, timeout=timeout)


def annotate_served(root, store_dir, *servers: str, extra: tuple[str, ...] = (), env: dict | None = None):
    argv = ["annotate", str(root), "--source", "nuscenes", "--version", "v1.0-mini", "--backend", "openai"]
    for s in servers:
        argv += ["--server", s]
    return realad(*argv, "--store", str(store_dir), "--quiet", "--json", *extra, env=env)


def summary_of(r: subprocess.CompletedProcess) -> dict:
    assert r.returncode == 0, f"exit {r.returncode}\nstdout: {r.stdout[-2000:]}\nstderr: {r.stderr[-3000:]}"
    return json.loads(r.stdout.strip().splitlines()[-1])


def rows(store_dir, view: str = "annotations") -> list[dict]:
    with store.open_store(store_dir) as st:
        return st.sql(f"SELECT * FROM {view} ORDER BY key").to_pylist()


def run_records(store_dir) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((Path(store_dir) / "runs").glob("*.json"))]


def answered_per_server(summary: dict) -> dict[str, int]:
    return {url: st["answered"] for url, st in summary["backend_stats"]["servers"].items()}


def assert_every_frame_once_without_error(store_dir, keys: list[str]) -> list[dict]:
    every = rows(store_dir, "annotations_all")
    assert sorted(r["key"] for r in every) == keys, Counter(r["key"] for r in every)  # each key exactly once
    assert [r["error"] for r in every if r["error"]] == []
    return every


def test_demo_dataset_through_transformers_serve_stores_every_frame_as_hf_would(demo_server, demo_nuscenes, tmp_path):
    """The issue's first "done when" line, plus: the greedy answers equal the in-process hf backend's
    on the same frames, and the requests have the promised shape (seen by a pass-through proxy)."""
    root, keys = demo_nuscenes
    with FaultProxy(demo_server.url) as tap:  # no faults: records what the client sends
        s = summary_of(annotate_served(root, tmp_path / "served", tap.url))
    assert s["processed"] == len(keys) and s["data_errors"] == 0
    assert s["valid_first_try"] == len(keys)  # the demo model answers every demo frame validly, greedily
    served = assert_every_frame_once_without_error(tmp_path / "served", keys)
    assert answered_per_server(s) == {tap.url: tap.forwarded} and tap.forwarded == 2 * len(keys)

    # provenance: served model name, server kind; the URL is not part of the set's identity
    rec = run_records(tmp_path / "served")[-1]
    assert rec["status"] == "finished"
    assert {r["model_id"] for r in served} == {demo_server.served_models()[0]}
    assert {r["backend"] for r in served} == {"openai"}
    assert "transformers" in json.dumps(rec["backend"])
    shown = realad("show", str(tmp_path / "served"), keys[0])
    assert shown.returncode == 0, shown.stderr
    assert "served model" in shown.stdout and "transformers" in shown.stdout and tap.url in shown.stdout

    # requests: one user turn, image first (a JPEG data URL), then the prompt; greedy; no extra fields
    by_image: dict[bytes, set[str]] = {}
    for body in tap.bodies:
        pos, head, img, raw = image_of(body)
        assert pos == 0 and head == "data:image/jpeg;base64" and img.format == "JPEG"
        assert body["temperature"] == 0 and "seed" not in body
        assert set(body) <= {"model", "messages", "temperature", "top_p", "max_tokens", "max_completion_tokens",
                             "seed", "stream", "n"}, sorted(body)
        by_image.setdefault(raw, set()).add(prompt_of(body)[:40])
    assert len(by_image) == len(keys)  # the same encoded image for both prompts of a frame
    assert all(len(p) == 2 for p in by_image.values())

    r = realad("annotate", str(root), "--source", "nuscenes", "--version", "v1.0-mini", "--model", "demo",
               "--backend", "hf", "--device", "cpu", "--store", str(tmp_path / "hf"), "--quiet", "--json")
    summary_of(r)
    local = {row["key"]: row for row in rows(tmp_path / "hf")}
    for row in served:
        assert row["strategy_raw"] == local[row["key"]]["strategy_raw"], row["key"]
        assert row["command_raw"] == local[row["key"]]["command_raw"], row["key"]


def test_a_third_of_requests_failing_with_503_still_stores_every_frame_exactly_once(demo_server, demo_nuscenes,
                                                                                 tmp_path):
    root, keys = demo_nuscenes
    with FaultProxy(demo_server.url, rate=1 / 3, fault="503", seed=3) as proxy:
        s = summary_of(annotate_served(root, tmp_path / "st", proxy.url,
                                       extra=("--max-retries", "8", "--concurrency", "8",
                                              "--max-pixels", str(MAX_PIXELS))))
    assert proxy.faults["503"] >= len(keys) // 2, proxy.faults  # really about a third of what was sent
    every = assert_every_frame_once_without_error(tmp_path / "st", keys)
    attempts = sum(r["strategy_attempts"] + r["command_attempts"] for r in every)
    # every answer the server gave was stored, none was asked twice: answered requests == stored attempts
    assert proxy.forwarded == attempts == answered_per_server(s)[proxy.url]
    assert proxy.received == proxy.forwarded + proxy.faults["503"]
    for body in proxy.bodies:  # --max-pixels: the client shrinks the image before it is sent
        _, _, img, _ = image_of(body)
        assert img.width * img.height <= MAX_PIXELS, img.size


def test_429_timeouts_truncated_json_empty_content_and_resets_are_retried_a_400_is_recorded(
        demo_server, demo_nuscenes, tmp_path):
    root, keys = demo_nuscenes
    schedule = {1: "429", 2: "delay", 3: "truncate", 4: "cut", 5: "reset", 7: "empty", 9: "503", 20: "400"}
    with FaultProxy(demo_server.url, schedule=schedule, retry_after=2, delay_s=10) as proxy:
        s = summary_of(annotate_served(root, tmp_path / "st", proxy.url,
                                       extra=("--request-timeout", "6", "--max-retries", "8", "--concurrency", "4")))
    assert set(proxy.faults) == set(schedule.values())
    every = rows(tmp_path / "st", "annotations_all")
    assert sorted(r["key"] for r in every) == keys  # every frame exactly once
    errored = [r for r in every if r["error"]]
    # a 400 is not retried: the frame records the status and the server's message, the run goes on
    assert len(errored) == 1 and "400" in errored[0]["error"] and "Image could not be decoded" in errored[0]["error"]
    bad_body = proxy.bodies[19]  # request 20 may itself be a retry of an earlier fault: only what follows counts
    assert not any(b == bad_body for b in proxy.bodies[20:]), "the 400 was retried"
    assert s["processed"] == len(keys) and s["data_errors"] == 1
    assert all(r["strategy_valid"] and r["command_valid"] for r in every if not r["error"])

    # each transient fault was retried with the very same request, and the 429's Retry-After was honoured
    for n, fault in schedule.items():
        if fault in ("400", "empty"):  # a 400 is final; an empty answer is checked below
            continue
        body, t0 = proxy.bodies[n - 1], proxy.arrivals[n - 1]
        later = [t for b, t in zip(proxy.bodies[n:], proxy.arrivals[n:]) if b == body]
        assert later, f"request {n} ({fault}) was never retried"
        if fault == "429":
            assert later[0] - t0 >= 1.9, later[0] - t0
    # an empty answer did not end its task: the same image and prompt were asked again (retried as a
    # transient, or regenerated as an invalid answer), and that frame ended valid like the others
    empty = proxy.bodies[6]
    again = [b for b in proxy.bodies[7:] if image_of(b)[3] == image_of(empty)[3] and prompt_of(b) == prompt_of(empty)]
    assert again, "the request answered with empty content was never asked again"


def test_wrong_api_key_fails_clearly_and_no_key_is_ever_printed_or_stored(demo_server, demo_nuscenes, tmp_path):
    root, _ = demo_nuscenes
    right, wrong = "sk-right-0123456789abcdef", "sk-wrong-SECRET-fedcba9876543210"
    with FaultProxy(demo_server.url, api_key=right, echo_key=True) as proxy:  # it quotes the key it got
        bad = annotate_served(root, tmp_path / "bad", proxy.url, extra=("--api-key-env", "REALAD_TEST_KEY"),
                              env={"REALAD_TEST_KEY": wrong})
        assert bad.returncode in (1, 2), bad.stderr
        assert proxy.unauthorized >= 1 and proxy.forwarded == 0
        lines = [ln for ln in bad.stderr.splitlines() if ln.startswith("error:")]
        assert len(lines) == 1 and ("401" in lines[0] or "api key" in lines[0].lower()), bad.stderr[-2000:]
        good = annotate_served(root, tmp_path / "good", proxy.url, extra=("--api-key-env", "REALAD_TEST_KEY",
                                                                           "--limit", "2"),
                               env={"REALAD_TEST_KEY": right})
        assert summary_of(good)["processed"] == 2 and proxy.forwarded == 4
    for r in (bad, good):
        for secret in (right, wrong):
            assert secret not in r.stdout + r.stderr
            assert secret.split("-")[-1] not in r.stdout + r.stderr
    for p in tmp_path.rglob("*"):  # run records, manifest, shards: nothing holds a key
        if p.is_file():
            data = p.read_bytes()
            assert right.encode() not in data and wrong.encode() not in data, p


def test_a_server_that_is_not_there_refuses_at_start_in_one_line(demo_nuscenes, tmp_path):
    root, _ = demo_nuscenes
    url = f"http://127.0.0.1:{free_port()}/v1"
    r = annotate_served(root, tmp_path / "st", url)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and r.stderr.startswith("error:") and url in r.stderr, r.stderr
    assert not (tmp_path / "st").exists()  # refused before the store, the encoder or anything else


def test_server_killed_mid_run_then_rerun_with_retry_errors_completes_the_set(demo_server, demo_nuscenes, tmp_path,
                                                                             server_to_kill):
    """A real `transformers serve` SIGKILLed after its 8th answer; the rerun goes to another server
    (the set's identity does not depend on the URL) and completes the set."""
    root, keys = demo_nuscenes
    victim = server_to_kill
    try:
        def kill() -> None:
            victim.kill()
            proxy.go_down()  # the port the client uses refuses from now on, as a dead server's does

        proxy = FaultProxy(victim.url, after=(8, kill)).start()
        first = annotate_served(root, tmp_path / "st", proxy.url,
                                extra=("--frames-per-shard", "2", "--concurrency", "2", "--max-retries", "2",
                                       "--request-timeout", "30", "--server-down-after", "2"))
    finally:
        victim.stop()
        proxy.go_down()
    assert not victim.alive()
    assert first.returncode != 0, first.stdout
    assert "error:" in first.stderr and "rerun" in first.stderr, first.stderr[-2000:]
    kept = rows(tmp_path / "st")
    assert 0 < len(kept) < len(keys), len(kept)  # finished frames were committed before it stopped
    assert run_records(tmp_path / "st")[-1]["status"] != "finished"

    second = annotate_served(root, tmp_path / "st", demo_server.url, extra=("--retry-errors",))
    s = summary_of(second)
    final = rows(tmp_path / "st")
    assert sorted(r["key"] for r in final) == keys and all(r["error"] is None for r in final)
    assert len({r["annotation_set"] for r in final}) == 1
    clean_before = {r["key"] for r in kept if r["error"] is None}
    assert s["skipped_done"] == len(clean_before)  # what the dead server answered is not asked again
    every = rows(tmp_path / "st", "annotations_all")
    assert all(c == 1 for k, c in Counter(r["key"] for r in every).items() if k in clean_before)


def test_two_servers_one_dies_mid_run_and_the_run_finishes_on_the_other(demo_server, demo_nuscenes, tmp_path):
    root, keys = demo_nuscenes
    dying = FaultProxy(demo_server.url, after=(4, lambda: dying.go_down())).start()
    steady = FaultProxy(demo_server.url).start()
    try:
        s = summary_of(annotate_served(root, tmp_path / "st", dying.url, steady.url,
                                       extra=("--concurrency", "4", "--max-retries", "3", "--request-timeout", "30",
                                              "--server-down-after", "2")))
    finally:
        dying.go_down()
        steady.go_down()
    every = assert_every_frame_once_without_error(tmp_path / "st", keys)
    answered = answered_per_server(s)
    assert answered[dying.url] == dying.forwarded >= 4
    assert answered[steady.url] == steady.forwarded > 0
    assert sum(answered.values()) == sum(r["strategy_attempts"] + r["command_attempts"] for r in every)
    rec = run_records(tmp_path / "st")[-1]
    assert rec["status"] == "finished"
    assert {u: st["answered"] for u, st in rec["summary"]["backend_stats"]["servers"].items()} == answered
