"""Constrained command decoding in each server's own dialect, and the start-up refusals.

vLLM and SGLang cannot run here (no GPU, no wheels), so their side is :class:`serving.RecordingServer`,
a **test double** that plays their OpenAI-compatible surface (``/v1/models`` ``owned_by``, vLLM's
``/version``), records every request body, and answers 422 to fields its dialect does not know.
What is checked is what a real vLLM / SGLang would receive. The refusals run against the real
``transformers serve`` (which cannot constrain) where it matters.
"""
from __future__ import annotations

import re

import pytest
from serving import FaultProxy, RecordingServer, prompt_of
from test_serving_e2e import annotate_served, rows, summary_of

import prompts
import schemas
from annotate.engine import derive_seed

pytestmark = pytest.mark.slow  # every test runs `realad annotate` in a subprocess (torch, the encoder)

CANONICAL = sorted(schemas.format_command(c) for c in schemas.ALL_COMBINATIONS)
COMMAND_PROMPT = prompts.load_prompt("paper_command")
CONSTRAINT_FIELDS = {"structured_outputs", "guided_choice", "regex", "json_schema", "ebnf", "guided_regex",
                     "guided_json", "response_format", "extra_body"}


def _split(bodies: list[dict]) -> tuple[list[dict], list[dict]]:
    cmd = [b for b in bodies if prompt_of(b).strip() == COMMAND_PROMPT.text.strip()]
    strat = [b for b in bodies if b not in cmd]
    return cmd, strat


@pytest.mark.parametrize("kind, version, server_kind, field", [
    ("vllm", "0.11.0", None, "structured_outputs"),  # detected from owned_by + /version
    ("vllm", "0.10.1.1", None, "guided_choice"),  # before 0.10.2: the old name only
    ("sglang", "", "sglang", "regex"),
])
def test_constrained_mode_sends_the_81_answers_in_the_servers_dialect(demo_nuscenes, tmp_path, kind, version,
                                                                      server_kind, field):
    root, _ = demo_nuscenes
    extra = ("--command-mode", "constrained", "--limit", "3", "--concurrency", "4")
    if server_kind:
        extra += ("--server-kind", server_kind)
    with RecordingServer(kind, version=version, off_list_first=1) as fake:
        s = summary_of(annotate_served(root, tmp_path / "st", fake.url, extra=extra))
    assert fake.rejected == [], fake.rejected  # nothing the server does not take was sent
    cmd, strat = _split(fake.bodies)
    assert len(strat) == 3 and len(cmd) == 4  # one off-list answer was regenerated

    for b in strat:  # the strategy is free text: no constraint of any kind
        assert not (set(b) & CONSTRAINT_FIELDS), sorted(b)
    for b in cmd:
        assert set(b) & CONSTRAINT_FIELDS == {field}, sorted(b)
        if field == "structured_outputs":
            assert set(b[field]) == {"choice"} and sorted(b[field]["choice"]) == CANONICAL
        elif field == "guided_choice":
            assert sorted(b[field]) == CANONICAL
        else:  # an SGLang regex that matches exactly the 81 canonical answers
            rx = re.compile(b[field])
            assert all(rx.fullmatch(c) for c in CANONICAL)
            one = next(c for c in CANONICAL if "KEEP_LANE" in c)
            near_misses = ["Direction Control: LEFT_TURN", one.lower(), one + "\n", one.replace("KEEP_LANE", "KEEP LANE"),
                           one.replace(": ", ":"), one.replace("Emergency Control", "Emergency")]
            assert all(n != one for n in near_misses)
            for near in near_misses:
                assert not rx.fullmatch(near), near

    # validation stays on under a constraint: the off-list answer was judged invalid and regenerated
    # with sampling and the engine's own derived seed, which the request carried
    stored = rows(tmp_path / "st")
    assert s["processed"] == 3 and all(r["command_valid"] for r in stored)
    redone = [r for r in stored if r["command_attempts"] == 2]
    assert len(redone) == 1 and redone[0]["command_raw"][0] == "Direction: left, probably"
    seed = derive_seed(0, redone[0]["key"], COMMAND_PROMPT.sha256, 2)
    assert redone[0]["command_seeds"] == [None, seed]
    first, regen = [b for b in cmd if "seed" not in b], [b for b in cmd if "seed" in b]
    assert len(regen) == 1 and regen[0]["seed"] == seed
    assert regen[0]["temperature"] == pytest.approx(0.7) and regen[0]["top_p"] == pytest.approx(0.9)
    assert all(b["temperature"] == 0 for b in first + strat)


def _one_error_line(r) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout[-1000:], r.stderr[-2000:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    return lines[0]


def test_constrained_mode_is_refused_at_start_on_transformers_serve(demo_server, demo_nuscenes, tmp_path):
    root, _ = demo_nuscenes
    with FaultProxy(demo_server.url) as tap:
        line = _one_error_line(annotate_served(root, tmp_path / "st", tap.url, extra=("--command-mode", "constrained")))
    assert "constrain" in line
    assert tap.received == 0  # refused before any frame was asked
    with RecordingServer("vllm") as fake:  # told it is transformers serve: refused whatever it says of itself
        line = _one_error_line(annotate_served(root, tmp_path / "st2", fake.url,
                                               extra=("--command-mode", "constrained", "--server-kind", "transformers")))
    assert "constrain" in line and fake.bodies == []


def test_several_served_models_without_model_is_refused_naming_them(demo_nuscenes, tmp_path):
    root, _ = demo_nuscenes
    names = ("Qwen/Qwen2.5-VL-7B-Instruct", "openbmb/MiniCPM-V-4_5")
    with RecordingServer("vllm", models=names) as fake:
        line = _one_error_line(annotate_served(root, tmp_path / "st", fake.url))
        assert all(n in line for n in names), line
        line = _one_error_line(annotate_served(root, tmp_path / "st", fake.url, extra=("--model", "Qwen/Qwen2-VL-2B")))
        assert "Qwen/Qwen2-VL-2B" in line  # a model the server does not serve: refused at start too
        assert fake.bodies == []
        s = summary_of(annotate_served(root, tmp_path / "st", fake.url, extra=("--model", names[1], "--limit", "1")))
    assert s["processed"] == 1 and {b["model"] for b in fake.bodies} == {names[1]}
    assert {r["model_id"] for r in rows(tmp_path / "st")} == {names[1]}
