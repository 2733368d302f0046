"""annotate.backends.openai on its own: start checks, identity, request bodies, balancing over
servers, retries on another server, servers going down, image shrinking.

The servers are the tests' own loopback doubles of vLLM / SGLang (``serving.RecordingServer``:
neither can run here), behind the tests' fault proxy where faults are wanted; the end-to-end
runs against a real ``transformers serve`` are in tests/annotate/test_serving_e2e.py.
"""
from __future__ import annotations

import base64
import io
import time

import pytest
from PIL import Image
from serving import FaultProxy, RecordingServer, free_port, image_of, prompt_of

import schemas
from annotate.backends import BackendError, BackendUnavailable, GenRequest, get_backend
from annotate.backends.openai import EncodedImage, RequestRejected
from prompts import load_prompt

COMMAND = load_prompt("paper_command").text
STRATEGY = load_prompt("paper_strategy").text
ANSWERS = [schemas.format_command(c) for c in schemas.ALL_COMBINATIONS]


def _backend(*urls: str, **kw):
    return get_backend("openai", kw.pop("model", None), servers=tuple(urls), **kw)


def _image(w: int = 160, h: int = 90) -> Image.Image:
    return Image.radial_gradient("L").resize((w, h)).convert("RGB")


@pytest.fixture()
def vllm():
    with RecordingServer("vllm", version="0.11.0") as srv:
        yield srv


def test_start_takes_the_only_served_model_and_detects_kind_and_version(vllm):
    b = _backend(vllm.url)
    assert b.model_id == "Qwen/Qwen2.5-VL-7B-Instruct" and b.server_kind == "vllm"
    assert b.settings["server_version"] == "0.11.0" and b.settings["constrained_dialect"] == "structured_outputs"
    assert b.supports_constrained and b.lanes == 64 and b.max_batch == 1


def test_identity_is_served_name_and_kind_never_the_url():
    with RecordingServer("vllm") as a, RecordingServer("vllm", version="0.10.1") as b, RecordingServer("sglang") as c:
        ids = {_backend(a.url).identity, _backend(b.url).identity, _backend(a.url, b.url).identity}
        assert len(ids) == 1 and "127.0.0.1" not in ids.pop()
        assert _backend(c.url).identity != _backend(a.url).identity  # another server kind decodes otherwise


def test_start_refusals_are_one_clear_line():
    url = f"http://127.0.0.1:{free_port()}/v1"
    with pytest.raises(BackendError, match=f"server {url} is not reachable") as e:
        _backend(url)
    assert "\n" not in str(e.value)
    with RecordingServer("vllm", models=("a", "b")) as two:
        with pytest.raises(BackendError, match=r"several models \(a, b\).*--model"):
            _backend(two.url)
        assert _backend(two.url, model="b").model_id == "b"
        with pytest.raises(BackendError, match="model 'c' is not served"):
            _backend(two.url, model="c")
    with RecordingServer("vllm") as v, RecordingServer("sglang") as s:
        with pytest.raises(BackendError, match="different kinds"):
            _backend(v.url, s.url)
    with pytest.raises(BackendError, match="needs at least one --server"):
        _backend()
    with pytest.raises(BackendError, match="REALAD_NO_SUCH_KEY is not set"):
        _backend("http://127.0.0.1:1/v1", api_key_env="REALAD_NO_SUCH_KEY")


def test_greedy_then_seeded_request_bodies(vllm):
    b = _backend(vllm.url, max_new_tokens=40, temperature=0.6, top_p=0.8)
    img = b.prepare_image(_image())
    out = b.generate([GenRequest(img, STRATEGY), GenRequest(img, STRATEGY, seed=1234)])
    assert len(out) == 2 and all(o.startswith("When driving") for o in out)
    greedy, seeded = sorted(vllm.bodies, key=lambda body: "seed" in body)
    assert greedy == {"model": b.model_id, "messages": greedy["messages"], "max_tokens": 40, "temperature": 0.0}
    assert seeded["seed"] == 1234 and seeded["temperature"] == 0.6 and seeded["top_p"] == 0.8
    for body in (greedy, seeded):
        pos, head, sent, raw = image_of(body)
        assert pos == 0 and head == "data:image/jpeg;base64" and prompt_of(body) == STRATEGY
    assert image_of(greedy)[3] == image_of(seeded)[3]  # one encoding serves every request of the frame
    b.close()


@pytest.mark.parametrize("kind,version,field", [("vllm", "0.10.1", "guided_choice"), ("vllm", "0.12.0", "structured_outputs"),
                                                ("sglang", "", "regex")])
def test_constrained_fields_follow_the_server_dialect(kind, version, field):
    with RecordingServer(kind, version=version or "0") as srv:
        b = _backend(srv.url)
        img = b.prepare_image(_image())
        assert b.generate([GenRequest(img, COMMAND, constrained=True)]) == [ANSWERS[0]]
        body = srv.bodies[-1]
        assert srv.rejected == []
        extra = set(body) - {"model", "messages", "max_tokens", "temperature"}
        assert extra == {field}
        if field == "regex":
            import re

            assert all(re.fullmatch(body["regex"], a) for a in ANSWERS)
            assert not re.fullmatch(body["regex"], ANSWERS[0].replace("KEEP_LANE", "KEEP"))
        else:
            got = body[field]["choice"] if field == "structured_outputs" else body[field]
            assert got == ANSWERS
        b.close()


def test_server_kinds_that_cannot_constrain_say_so(vllm):
    b = _backend(vllm.url, server_kind="lmdeploy")
    assert not b.supports_constrained and "lmdeploy servers cannot constrain" in b.cannot_constrain_reason
    with pytest.raises(BackendError, match="cannot constrain"):
        b.submit([GenRequest(b.prepare_image(_image()), COMMAND, constrained=True)])


def test_max_pixels_shrinks_once_keeping_the_aspect_ratio(vllm):
    b = _backend(vllm.url, max_pixels=4000)
    enc = b.prepare_image(_image(1600, 900))
    assert isinstance(enc, EncodedImage)
    w, h = enc.size
    assert w * h <= 4000 and abs(w / h - 16 / 9) < 0.05
    sent = Image.open(io.BytesIO(base64.b64decode(enc.url.split(",", 1)[1])))
    assert sent.format == "JPEG" and sent.size == (w, h)
    small = b.prepare_image(_image(40, 30))
    assert small.size == (40, 30)  # already within the budget: never enlarged


def test_requests_spread_over_servers_by_in_flight_count_and_are_counted():
    with RecordingServer("vllm") as a, RecordingServer("vllm") as c:
        b = _backend(a.url, c.url, concurrency=8)
        img = b.prepare_image(_image())
        assert len(b.generate([GenRequest(img, STRATEGY) for _ in range(40)])) == 40
        stats = b.stats()["servers"]
        assert stats[a.url]["answered"] == len(a.bodies) >= 10 and stats[c.url]["answered"] == len(c.bodies) >= 10
        assert len(a.bodies) + len(c.bodies) == 40
        b.close()


def test_a_failed_request_is_retried_on_the_other_server_a_4xx_is_not():
    with RecordingServer("vllm") as up, RecordingServer("vllm") as other:
        with FaultProxy(up.url, schedule={1: "503", 2: "400"}) as flaky:
            b = _backend(flaky.url, other.url, concurrency=1)
            img = b.prepare_image(_image())
            first = b.submit([GenRequest(img, STRATEGY)]).result()
            assert first[0].startswith("When driving")
            st = b.stats()["servers"]
            assert st[flaky.url]["failed"] == 1 and st[other.url]["answered"] == 1  # the retry went elsewhere
            # the 400: not retried, the answer is the error with the status and the server's message
            b.servers[1].sent += 10  # make the flaky server the least used again, so it gets the next request
            second = b.submit([GenRequest(img, STRATEGY)]).result()[0]
            assert isinstance(second, RequestRejected) and "HTTP 400" in str(second)
            assert flaky.received == 2
            b.close()


def test_all_servers_down_gives_backend_unavailable_not_an_endless_wait():
    srv = RecordingServer("vllm").start()
    b = _backend(srv.url, max_retries=50, server_down_after=1.5)
    img = b.prepare_image(_image())
    srv.go_down()
    t0 = time.monotonic()
    outs = b.submit([GenRequest(img, STRATEGY) for _ in range(3)]).result(timeout=60)
    assert all(isinstance(o, BackendUnavailable) for o in outs), outs
    assert "every server is down" in str(outs[0]) and srv.url in str(outs[0])
    assert time.monotonic() - t0 < 30  # waited for the server instead of burning 50 retries, then gave up
    assert b.stats()["servers"][srv.url]["answered"] == 0
    b.close()


def test_the_api_key_is_sent_and_redacted_from_every_message():
    secret = "sk-test-0123456789abcdef"
    with RecordingServer("vllm") as up, FaultProxy(up.url, api_key=secret) as guard:
        import os

        os.environ["REALAD_TEST_OPENAI_KEY"] = secret
        try:
            b = _backend(guard.url, api_key_env="REALAD_TEST_OPENAI_KEY")
            out = b.generate([GenRequest(b.prepare_image(_image()), STRATEGY)])
            assert out[0].startswith("When driving") and guard.unauthorized == 0
            assert secret not in repr(b.settings) + repr(b.options) + repr(b.stats())
            assert b._redact(f"server said: bad key {secret}") == "server said: bad key ***"
            b.close()
        finally:
            del os.environ["REALAD_TEST_OPENAI_KEY"]


def test_run_record_and_show_name_the_served_model_kind_version_and_requests(tmp_path, tiny_encoder_dir):
    from typer.testing import CliRunner

    from annotate.cli import app
    from annotate.engine import AnnotateConfig, run_annotate
    from store.encoder import load_encoder

    root = tmp_path / "imgs"
    root.mkdir()
    for i in range(3):
        _image(64 + i, 48).save(root / f"f{i}.jpg")
    with RecordingServer("vllm", version="0.11.0") as srv:
        cfg = AnnotateConfig(root=str(root), store=str(tmp_path / "st"), model=None, source="folder", backend="openai",
                             progress=False, backend_options={"servers": (srv.url,), "concurrency": 4})
        s = run_annotate(cfg, encoder=load_encoder(str(tiny_encoder_dir)))
    assert s.processed == 3 and s.backend_stats["servers"][srv.url]["answered"] == 6
    assert f"requests per server: {srv.url} 6 answered, 0 failed" in s.to_text()
    from store.runs import run_records

    record = next(run_records(cfg.store))[1].to_json()
    assert record["backend"]["served_model"] == "Qwen/Qwen2.5-VL-7B-Instruct"
    assert record["backend"]["server_kind"] == "vllm" and record["backend"]["server_version"] == "0.11.0"
    assert "api_key" not in json_keys(record)
    shown = CliRunner().invoke(app, ["show", cfg.store, "f1"])
    assert shown.exit_code == 0, shown.output
    assert f"served model Qwen/Qwen2.5-VL-7B-Instruct by vllm 0.11.0: {srv.url} (6 requests)" in shown.output
    assert "model Qwen/Qwen2.5-VL-7B-Instruct via openai" in shown.output


def json_keys(obj) -> set[str]:
    """Every key of a JSON-like object, nested ones included."""
    if isinstance(obj, dict):
        return set(obj) | {k for v in obj.values() for k in json_keys(v)}
    if isinstance(obj, list):
        return {k for v in obj for k in json_keys(v)}
    return set()


def test_a_timeout_halves_what_a_server_may_have_in_flight_and_answers_grow_it_back():
    from annotate.backends.openai import _Server

    s = _Server(0, "http://127.0.0.1:1/v1", "vllm", None, concurrency=8)
    s.in_flight = 7
    assert s.available(time.monotonic())
    s.timed_out()
    assert s.limit == 4 and not s.available(time.monotonic())  # 7 in flight > 4 allowed: no new request
    s.timed_out(), s.timed_out(), s.timed_out()
    assert s.limit == 1
    s.in_flight = 0
    for _ in range(40):
        s.succeeded()
    assert s.limit == 8  # grown back (by one per `limit` answers), never past --concurrency
