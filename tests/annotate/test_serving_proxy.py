"""The test infrastructure itself: the real ``transformers serve`` answers the demo model with an
image data URL and the paper's prompts as the in-process hf backend does, and each fault of the
proxy reaches a client (the openai SDK, retries off) as the fault it claims to be. Without this,
a fault test of the backend could pass because nothing was injected."""
from __future__ import annotations

import base64
import io
import json
import socket

import openai
import pytest
from PIL import Image
from serving import FaultProxy, RecordingServer

from prompts import load_prompt


@pytest.fixture(scope="module")
def messages(demo_nuscenes):
    root, _ = demo_nuscenes
    path = min((root / "samples" / "CAM_FRONT").glob("*.jpg"))
    url = "data:image/jpeg;base64," + base64.b64encode(path.read_bytes()).decode()
    prompt = load_prompt("paper_command").text
    return path, [{"role": "user", "content": [{"type": "image_url", "image_url": {"url": url}},
                                               {"type": "text", "text": prompt}]}]


def _ask(url: str, msgs, *, key: str = "unused", timeout: float = 60):
    client = openai.OpenAI(base_url=url, api_key=key, max_retries=0, timeout=timeout)
    model = client.models.list().data[0].id
    return client.chat.completions.create(model=model, messages=msgs, temperature=0, max_tokens=64)


def test_transformers_serve_answers_like_the_in_process_backend(demo_server, messages):
    from annotate.backends import GenRequest, get_backend

    path, msgs = messages
    served = _ask(demo_server.url, msgs).choices[0].message.content
    backend = get_backend("hf", "demo", device="cpu")
    local = backend.generate([GenRequest(image=Image.open(path).convert("RGB"), prompt=load_prompt("paper_command").text)])
    assert served == local[0]
    assert served.startswith("Direction Control: ")


@pytest.mark.parametrize("fault, error", [
    ("429", openai.RateLimitError), ("503", openai.InternalServerError), ("400", openai.BadRequestError),
    ("delay", openai.APITimeoutError), ("truncate", json.JSONDecodeError), ("cut", openai.APIConnectionError),
    ("reset", openai.APIConnectionError), ("empty", None), (None, None),
])
def test_each_fault_reaches_the_client_as_what_it_claims(demo_server, messages, fault, error):
    _, msgs = messages
    with FaultProxy(demo_server.url, schedule={1: fault} if fault else {}, retry_after=7, delay_s=3) as proxy:
        if error is None:
            r = _ask(proxy.url, msgs)
            assert (r.choices[0].message.content == "") == (fault == "empty")
            assert proxy.forwarded == 1
        else:
            with pytest.raises(error) as exc:
                _ask(proxy.url, msgs, timeout=1.5 if fault == "delay" else 60)
            if fault == "429":
                assert exc.value.response.headers["retry-after"] == "7"
            assert proxy.forwarded == 0
    assert proxy.received == 1 and proxy.faults == ({fault: 1} if fault else {})


def test_api_key_check_go_down_and_after_hook(demo_server, messages):
    _, msgs = messages
    with FaultProxy(demo_server.url, api_key="k-right", echo_key=True) as proxy:
        with pytest.raises(openai.AuthenticationError, match="k-wrong"):
            _ask(proxy.url, msgs, key="k-wrong")
        assert _ask(proxy.url, msgs, key="k-right").choices[0].message.content
    fired = []
    proxy = FaultProxy(demo_server.url, after=(1, lambda: (fired.append(1), proxy.go_down()))).start()
    _ask(proxy.url, msgs)
    with pytest.raises(openai.APIConnectionError):
        _ask(proxy.url, msgs)
    assert fired == [1]
    with pytest.raises(ConnectionRefusedError):  # the port is closed, as a dead server's
        socket.create_connection(("127.0.0.1", proxy.port), timeout=2)


def test_recording_server_plays_vllm_and_rejects_unknown_fields(messages):
    _, msgs = messages
    with RecordingServer("vllm", version="0.12.0") as fake:
        client = openai.OpenAI(base_url=fake.url, api_key="x", max_retries=0)
        assert client.models.list().data[0].owned_by == "vllm"
        ok = client.chat.completions.create(model="Qwen/Qwen2.5-VL-7B-Instruct", messages=msgs, temperature=0,
                                            extra_body={"structured_outputs": {"choice": ["A", "B"]}})
        assert ok.choices[0].message.content == "A"
        with pytest.raises(openai.UnprocessableEntityError):  # 0.12 dropped guided_choice
            client.chat.completions.create(model="m", messages=msgs, extra_body={"guided_choice": ["A"]})
    assert fake.rejected == ["guided_choice"] and len(fake.bodies) == 2
    img = Image.open(io.BytesIO(base64.b64decode(msgs[0]["content"][0]["image_url"]["url"].split(",")[1])))
    assert img.format == "JPEG"
