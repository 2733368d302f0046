"""``--backend openai`` against hostile or careless servers and inputs (issue 18, round 2).

The servers here are the test's own small HTTP servers on 127.0.0.1 (tests/fixtures/hostile_server.py):
they drip their headers or bodies, never end a chunked body, echo the ``Authorization`` header in
an error, answer a ``content`` of any JSON type or a model list of any shape. No model is needed;
the end-to-end runs against a real ``transformers serve`` are in tests/test_serving_e2e.py.
``result(timeout=...)`` below is a guard against a hang (a test that would otherwise never end),
not a measurement.
"""
from __future__ import annotations

import json
import os
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
from hostile_server import MODEL, STRATEGY, HostileServer, completion, models
from PIL import Image

from annotate.backends import BackendError, GenRequest, get_backend
from annotate.backends.openai import RequestFailed

#: A key of the length real ones have (38 characters); its variable is set per test.
KEY = "sk-realad-0123456789abcdefghijklmnopqr"
KEY_ENV = "REALAD_TEST_HOSTILE_KEY"
GUARD_S = 60  # a hang guard: what a fixed run finishes in a fraction of


def _backend(*urls: str, **kw):
    return get_backend("openai", kw.pop("model", None), servers=tuple(urls), **kw)


def _image() -> Image.Image:
    return Image.radial_gradient("L").resize((32, 24)).convert("RGB")


def _ask(backend, prompt: str = "Describe the scene.") -> object:
    """One request's outcome (the answer, or the error it ended with), within the hang guard."""
    return backend.submit([GenRequest(backend.prepare_image(_image()), prompt)]).result(timeout=GUARD_S)[0]


def _leaked(text: str, key: str = KEY, n: int = 8) -> bool:
    """Whether any ``n`` consecutive characters of ``key`` are in ``text``."""
    return any(key[i:i + n] in text for i in range(len(key) - n + 1))


def _start_within_guard(*urls: str, **kw):
    """Build the backend (it asks the servers GET /v1/models) in a thread, within the hang guard."""
    pool = ThreadPoolExecutor(1)
    try:
        return pool.submit(_backend, *urls, **kw).result(timeout=GUARD_S)
    finally:
        pool.shutdown(wait=False)


# ------------------------------------------------------------------ 4. the key is redacted, then cut


@pytest.mark.parametrize("echo", ["full", "prefix", "suffix"])
def test_a_server_error_echoing_the_key_late_in_its_message_leaks_no_part_of_it(monkeypatch, echo):
    def route(req):
        sent = req.headers["Authorization"].removeprefix("Bearer ")
        shown = {"full": sent, "prefix": sent[:30], "suffix": sent[-20:]}[echo]
        # a plain-text body (no OpenAI error object): the key starts at character 463 of the message
        req.send(500, ("x" * 436 + f" got Authorization: Bearer {shown} (bad request)").encode(), "text/plain")

    monkeypatch.setenv(KEY_ENV, KEY)
    with HostileServer({"POST /v1/chat/completions": route}) as srv:
        b = _backend(srv.url, api_key_env=KEY_ENV, max_retries=0)
        out = _ask(b)
        b.close()
    assert isinstance(out, RequestFailed) and "HTTP 500" in str(out)
    assert "xxxx" in str(out) and not _leaked(str(out))


def test_the_key_reaches_no_stderr_run_record_error_column_or_report(tmp_path, monkeypatch, tiny_encoder_dir):
    from typer.testing import CliRunner

    from annotate.cli import app

    def echo(status):
        def route(req):
            req.send(status, ("y" * 436 + " got Authorization: " + req.headers["Authorization"]).encode(), "text/plain")
        return route

    monkeypatch.setenv(KEY_ENV, KEY)
    root, store = tmp_path / "imgs", tmp_path / "store"
    root.mkdir()
    _image().save(root / "f0.jpg")
    args = ["annotate", str(root), "--source", "folder", "--backend", "openai", "--api-key-env", KEY_ENV,
            "--max-retries", "0", "--encoder", str(tiny_encoder_dir), "--store", str(store), "--quiet"]
    runner = CliRunner()
    with HostileServer({"GET /v1/models": echo(401)}) as srv:  # refused at start: the line on stderr
        refused = runner.invoke(app, [*args, "--server", srv.url])
    assert refused.exit_code == 2 and "refused the API key" in refused.output
    assert not _leaked(refused.output)
    with HostileServer({"POST /v1/chat/completions": echo(500)}) as srv:  # every request fails: frame errors
        ran = runner.invoke(app, [*args, "--server", srv.url])
    assert ran.exit_code == 1 and not _leaked(ran.output), ran.output
    records = "".join(p.read_text() for p in (store / "runs").glob("*.json"))
    assert "HTTP 500" in records or '"status": "finished"' in records
    assert not _leaked(records)
    import store as store_api

    with store_api.open_store(str(store)) as st:
        errors = st.sql("SELECT error FROM annotations").column("error").to_pylist()
    assert errors and all("HTTP 500" in e for e in errors)
    assert not any(_leaked(e) for e in errors)
    report = tmp_path / "report.html"
    shown = runner.invoke(app, ["report", str(store), "--out", str(report)])
    assert shown.exit_code == 0, shown.output
    assert "yyyy" in report.read_text() and not _leaked(report.read_text())


def test_a_model_name_or_version_echoing_the_key_does_not_carry_it_into_rows_or_records(monkeypatch):
    def echo_in_id(req):
        req.send_json(200, models("m-" + req.headers["Authorization"].removeprefix("Bearer ")))

    monkeypatch.setenv(KEY_ENV, KEY)
    with HostileServer({"GET /v1/models": echo_in_id}) as srv:
        with pytest.raises(BackendError, match="holds \\(part of\\) the API key") as e:
            _backend(srv.url, api_key_env=KEY_ENV)
    assert not _leaked(str(e.value))
    routes = {"GET /v1/models": lambda req: req.send_json(200, models(MODEL, owned_by="vllm")),
              "GET /version": lambda req: req.send_json(200, {"version": "0.11.0+" + KEY})}
    with HostileServer(routes) as srv:
        b = _backend(srv.url, api_key_env=KEY_ENV)
        assert b.settings["server_version"].startswith("0.11.0+") and not _leaked(repr(b.settings))
        b.close()


# ------------------------------------------------------------------ 5. user info in server URLs


def test_a_password_in_a_server_url_is_refused_and_never_shown(tmp_path, tiny_encoder_dir):
    from typer.testing import CliRunner

    from annotate.cli import app

    with HostileServer() as srv:
        url = srv.url.replace("http://", "http://alice:SECRET-PW@")
        with pytest.raises(BackendError, match="--api-key-env") as e:
            _backend(url)
        assert "SECRET-PW" not in str(e.value) and "alice" not in str(e.value) and "\n" not in str(e.value)
        root = tmp_path / "imgs"
        root.mkdir()
        _image().save(root / "f0.jpg")
        got = CliRunner().invoke(app, ["annotate", str(root), "--source", "folder", "--backend", "openai",
                                       "--server", url, "--encoder", str(tiny_encoder_dir),
                                       "--store", str(tmp_path / "store"), "--quiet"])
        assert srv.received == {}  # refused before anything is sent
    assert got.exit_code == 2 and "SECRET-PW" not in got.output and "--api-key-env" in got.output
    assert not (tmp_path / "store" / "runs").exists()


# ------------------------------------------------------------------ 9. a wall-clock deadline per request


def _drip_body(req):
    body = json.dumps(completion(STRATEGY)).encode()
    req.write(req.head(200, {"Content-Type": "application/json", "Content-Length": str(len(body))}))
    req.drip(body, 0.25)


def _drip_head(req):
    body = json.dumps(completion(STRATEGY)).encode()
    req.drip(req.head(200, {"Content-Type": "application/json", "Content-Length": str(len(body)),
                            "X-Padding": "p" * 200}) + body, 0.25)


@pytest.mark.parametrize("route", [_drip_body, _drip_head], ids=["body", "headers"])
def test_request_timeout_bounds_a_request_whose_answer_drips(route):
    with HostileServer({"POST /v1/chat/completions": route}) as srv:
        b = _backend(srv.url, request_timeout=1.0, max_retries=1)
        out = _ask(b)
        b.close()
        assert srv.received["POST /v1/chat/completions"] == 2  # a timeout is retried
    assert isinstance(out, RequestFailed) and "--request-timeout" in str(out), out


def test_request_timeout_bounds_the_start_against_a_model_list_that_drips():
    def drip(req):
        body = json.dumps(models(MODEL)).encode()
        req.write(req.head(200, {"Content-Type": "application/json", "Content-Length": str(len(body))}))
        req.drip(body, 0.25)

    with HostileServer({"GET /v1/models": drip}) as srv:
        with pytest.raises(BackendError, match=f"server {srv.url} did not answer GET /models within 1 s"):
            _start_within_guard(srv.url, request_timeout=1.0)


# ------------------------------------------------------------------ 10. answers of bounded size


def _endless(req):
    """A chunked answer that never ends (a string that never closes), 64 KiB every 10 ms."""
    req.write(req.head(200, {"Content-Type": "application/json", "Transfer-Encoding": "chunked"}))
    req.write(b'1a\r\n{"choices": [{"message": "\r\n')
    chunk = b"a" * 65536
    while not req.server.stopping.wait(0.01):
        req.write(b"%x\r\n%s\r\n" % (len(chunk), chunk))


def test_an_endless_answer_is_cut_at_max_answer_bytes_and_is_a_malformed_answer():
    with HostileServer({"POST /v1/chat/completions": _endless}) as srv:
        b = _backend(srv.url, max_retries=1)
        out = _ask(b)
        b.close()
        assert srv.received["POST /v1/chat/completions"] == 2  # retried, then the frame's error
    assert isinstance(out, RequestFailed) and "--max-answer-bytes" in str(out), out
    assert f"{1 << 20} bytes" in str(out)  # the documented default: 1 MiB


def test_an_answer_announcing_or_sending_more_than_max_answer_bytes_is_malformed():
    def announced(req):
        req.write(req.head(200, {"Content-Type": "application/json", "Content-Length": str(10 ** 10)}))
        req.write(b"{")

    big = json.dumps(completion(STRATEGY + " and" * 5000)).encode()  # 20 KB, a complete valid answer
    for route in (announced, lambda req: req.send(200, big)):
        with HostileServer({"POST /v1/chat/completions": route}) as srv:
            b = _backend(srv.url, max_retries=0, max_answer_bytes=16384)
            out = _ask(b)
            b.close()
        assert isinstance(out, RequestFailed) and "more than 16384 bytes" in str(out), out
    with HostileServer({"POST /v1/chat/completions": lambda req: req.send(200, big)}) as srv:
        b = _backend(srv.url, max_retries=0, max_answer_bytes=len(big))  # at the cap: taken
        assert _ask(b).startswith("When driving")
        b.close()
    with pytest.raises(BackendError, match="--max-answer-bytes must be >= 1024"):
        _backend("http://127.0.0.1:1/v1", max_answer_bytes=10)


def test_the_server_receives_the_key_and_asks_for_no_compression(monkeypatch):
    monkeypatch.setenv(KEY_ENV, KEY)
    with HostileServer() as srv:
        b = _backend(srv.url, api_key_env=KEY_ENV)
        assert _ask(b).startswith("When driving")
        b.close()
    assert all(h.get("authorization") == f"Bearer {KEY}" for h in srv.seen)
    assert all(h.get("accept-encoding") == "identity" for h in srv.seen)


def test_a_compressed_answer_is_malformed():
    import gzip

    packed = gzip.compress(json.dumps(completion(STRATEGY)).encode())
    route = lambda req: req.send(200, packed, extra={"Content-Encoding": "gzip"})  # noqa: E731
    with HostileServer({"POST /v1/chat/completions": route}) as srv:
        b = _backend(srv.url, max_retries=0)
        out = _ask(b)
        b.close()
    assert isinstance(out, RequestFailed) and "compressed (gzip)" in str(out), out


def test_a_valid_strategy_has_a_bounded_length():
    from annotate.parse import MAX_STRATEGY_CHARS, parse_strategy

    head = "When driving in the current scenario, the driving decision-making thinking process is: keep the lane"
    assert parse_strategy(head + " and" * 1000).ok
    long = parse_strategy(head + " and" * (MAX_STRATEGY_CHARS // 4))
    assert not long.ok and f"longer than {MAX_STRATEGY_CHARS} characters" in long.error


# ------------------------------------------------------------------ 12, 13. answers that are not text


@pytest.mark.parametrize("content", [123, ["When driving"], {"text": "When driving"}, True],
                         ids=["int", "list", "object", "bool"])
def test_a_content_that_is_not_a_string_is_a_malformed_answer(content):
    with HostileServer({"POST /v1/chat/completions": lambda req: req.send_json(200, completion(content))}) as srv:
        b = _backend(srv.url, max_retries=1)
        out = _ask(b)
        b.close()
        assert srv.received["POST /v1/chat/completions"] == 2
    assert isinstance(out, RequestFailed) and "not a string" in str(out), out


def test_an_answer_with_a_lone_surrogate_is_a_malformed_answer():
    raw = json.dumps(completion("When driving in the current scenario: ok")).replace("ok", "\\ud800 ok").encode()
    with HostileServer({"POST /v1/chat/completions": lambda req: req.send(200, raw)}) as srv:
        b = _backend(srv.url, max_retries=1)
        out = _ask(b)
        b.close()
        assert srv.received["POST /v1/chat/completions"] == 2
    assert isinstance(out, RequestFailed) and "lone surrogate" in str(out), out
    str(out).encode("utf-8")  # the error itself is valid text (it goes into the error column)


@pytest.mark.parametrize("bad", ["int", "surrogate"])
def test_an_answer_that_is_not_text_is_the_frames_error_and_the_run_finishes(tmp_path, tiny_encoder_dir, bad):
    from annotate.engine import AnnotateConfig, run_annotate
    from store.encoder import load_encoder
    from store.runs import run_records

    def route(req):  # the strategy is valid text; the command is an int, or the strategy holds a lone surrogate
        if bad == "int":
            req.send_json(200, completion(123 if "Command Types" in req.prompt() else STRATEGY))
        else:
            req.send(200, json.dumps(completion(STRATEGY)).replace("road", "ro\\udc80ad").encode())

    root = tmp_path / "imgs"
    root.mkdir()
    for i in range(2):
        _image().save(root / f"f{i}.jpg")
    with HostileServer({"POST /v1/chat/completions": route}) as srv:
        cfg = AnnotateConfig(root=str(root), store=str(tmp_path / "st"), model=None, source="folder", backend="openai",
                             progress=False, backend_options={"servers": (srv.url,), "max_retries": 0})
        s = run_annotate(cfg, encoder=load_encoder(str(tiny_encoder_dir)))
    assert s.processed == 2 and s.data_errors == 2
    assert next(run_records(cfg.store))[1].status == "finished"
    import store as store_api

    with store_api.open_store(cfg.store) as st:
        rows = st.sql("SELECT key, error FROM annotations ORDER BY key").to_pylist()
    assert [r["key"] for r in rows] == ["f0", "f1"] and all("malformed answer" in r["error"] for r in rows)


def test_a_manifest_key_with_a_lone_surrogate_is_refused_naming_its_line(tmp_path):
    from annotate.sources import SourceError, open_source

    img = tmp_path / "a.jpg"
    _image().save(img)
    manifest = tmp_path / "frames.jsonl"
    manifest.write_text('{"key": "good", "image_path": "a.jpg"}\n\n{"key": "bad\\ud800", "image_path": "a.jpg"}\n')
    with pytest.raises(SourceError, match=r"frames.jsonl: line 3: key is not valid Unicode \(a lone surrogate"):
        open_source("manifest", str(manifest))
    manifest.write_text('{"key": "k", "image_path": "a\\udfff.jpg"}\n')
    with pytest.raises(SourceError, match=r"line 1: image_path is not valid Unicode"):
        open_source("manifest", str(manifest))


def test_an_image_whose_name_is_not_utf8_is_a_source_problem_not_a_lost_shard(tmp_path):
    from annotate.sources import open_source

    root = tmp_path / "imgs"
    root.mkdir()
    _image().save(root / "good.jpg")
    _image().save(Path(os.fsdecode(bytes(root) + b"/bad\xff.jpg")))
    src = open_source("folder", str(root))
    assert [f.key for f in src.frames()] == ["good"]
    assert len(src.problems) == 1 and "bad\\xff.jpg: file or folder name is not UTF-8" in src.problems[0]
    str(src.problems[0]).encode("utf-8")


# ------------------------------------------------------------------ 14. malformed GET /v1/models


@pytest.mark.parametrize("body,why", [
    (b"<html>not json</html>", "not JSON"),
    (b'{"data": "nope"}', '"data" is a str, not a list'),
    (b"[]", "a list, not an object"),
    (b'{"data": [1, 2]}', 'entry 0 of "data" is an int, not an object with an "id"'),
    (b'{"data": [{"id": 7}]}', 'entry 0 of "data" has an "id" that is not a non-empty string'),
    (b'{"data": [{"id": "m\\ud800"}]}', "not valid Unicode"),
    (b'{"object": "list"}', 'no "data"'),
], ids=["html", "data-str", "list", "data-ints", "id-int", "id-surrogate", "no-data"])
def test_a_malformed_model_list_is_one_line(body, why):
    with HostileServer({"GET /v1/models": lambda req: req.send(200, body)}) as srv:
        with pytest.raises(BackendError) as e:
            _start_within_guard(srv.url)
    msg = str(e.value)
    assert f"server {srv.url}" in msg and why in msg and "\n" not in msg, msg


def test_a_malformed_model_list_exits_2_in_one_line(tmp_path, tiny_encoder_dir):
    from typer.testing import CliRunner

    from annotate.cli import app

    root = tmp_path / "imgs"
    root.mkdir()
    _image().save(root / "f0.jpg")
    with HostileServer({"GET /v1/models": lambda req: req.send(200, b'{"data": "nope"}')}) as srv:
        got = CliRunner().invoke(app, ["annotate", str(root), "--source", "folder", "--backend", "openai",
                                       "--server", srv.url, "--encoder", str(tiny_encoder_dir),
                                       "--store", str(tmp_path / "store"), "--quiet"])
    assert got.exit_code == 2 and got.output.count("\n") == 1 and got.output.startswith("error: "), got.output


def test_a_huge_model_list_is_cut_in_the_error_line_and_a_repeated_id_is_one_model():
    many = json.dumps(models(*(f"model-{i}" for i in range(300_000)))).encode()
    with HostileServer({"GET /v1/models": lambda req: req.send(200, many)}) as srv:
        with pytest.raises(BackendError, match="several models") as e:
            _start_within_guard(srv.url)
        assert len(str(e.value)) < 1000 and "299990 more" in str(e.value)
        with pytest.raises(BackendError, match="is not served") as e:
            _start_within_guard(srv.url, model="other")
        assert len(str(e.value)) < 1000
    twice = json.dumps(models(MODEL, MODEL)).encode()
    with HostileServer({"GET /v1/models": lambda req: req.send(200, twice)}) as srv:
        b = _start_within_guard(srv.url)
        assert b.model_id == MODEL
        b.close()


# ------------------------------------------------------------------ 17. a key that cannot be a header


@pytest.mark.parametrize("tail,named", [("\r", "a carriage return (\\r)"), ("\n", "a line feed (\\n)"),
                                        ("é", "the character U+00E9")])
def test_an_api_key_with_a_character_no_header_can_carry_is_named_not_printed(monkeypatch, tail, named):
    monkeypatch.setenv(KEY_ENV, KEY + tail)
    with HostileServer() as srv:
        with pytest.raises(BackendError) as e:
            _backend(srv.url, api_key_env=KEY_ENV)
        assert srv.received == {}
    msg = str(e.value)
    assert f"--api-key-env {KEY_ENV}" in msg and named in msg and f"character {len(KEY) + 1} of {len(KEY) + 1}" in msg
    assert not _leaked(msg) and "not reachable" not in msg
