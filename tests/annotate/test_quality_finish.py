"""Finish reasons per answer (annotate.backends.answer): the hf backend says when max_new_tokens cut an
answer, the openai backend passes the server's finish_reason on."""
from __future__ import annotations

import pickle
from types import SimpleNamespace

import pytest

from annotate.backends import GenRequest, get_backend
from annotate.backends.answer import Answer, finish_reason
from annotate.backends.openai import _content
from annotate.demo import scenes
from prompts import load_prompt

pytestmark = pytest.mark.slow  # loads the demo model twice


@pytest.fixture(scope="module")
def demo_image():
    return scenes.generate_scene(scenes.HELDOUT_SEED_BASE, size=(224, 112)).image


def test_hf_answers_cut_by_max_new_tokens_say_length_and_whole_ones_stop(demo_image):
    prompt = load_prompt("paper_strategy").text
    short = get_backend("hf", "demo", device="cpu", max_new_tokens=2)  # its tokenizer merges whole phrases
    whole = get_backend("hf", "demo", device="cpu", max_new_tokens=256)
    cut = short.generate([GenRequest(demo_image, prompt), GenRequest(demo_image, prompt, seed=3)])
    done = whole.generate([GenRequest(demo_image, prompt)])
    assert [finish_reason(a) for a in cut] == ["length", "length"]
    assert finish_reason(done[0]) == "stop" and done[0].startswith("When driving")
    constrained = whole.generate([GenRequest(demo_image, load_prompt("paper_command").text, constrained=True)])
    assert finish_reason(constrained[0]) == "stop"


def test_an_answer_is_text_and_keeps_its_reason_across_processes():
    a = Answer("slow down", "length")
    assert a == "slow down" and isinstance(a, str)
    b = pickle.loads(pickle.dumps(a))
    assert b == a and b.finish_reason == "length"
    assert finish_reason("plain text") is None


def test_openai_finish_reason_is_the_servers():
    # a double of the SDK's ChatCompletion object: only the attributes _content reads
    completion = SimpleNamespace(choices=[SimpleNamespace(message=SimpleNamespace(content="ok"), finish_reason="length")])
    assert finish_reason(_content(completion)) == "length"
    completion.choices[0].finish_reason = None
    assert finish_reason(_content(completion)) is None
