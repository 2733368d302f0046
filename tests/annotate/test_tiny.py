"""annotate.demo.tiny: tiny Qwen2-VL / Qwen2.5-VL models built offline round-trip and generate."""
from __future__ import annotations

import pytest
import torch
from PIL import Image
from transformers import AutoModelForImageTextToText, AutoProcessor

import schemas
from annotate.demo.tiny import SPECIAL_TOKENS, build_tiny_vlm, build_tokenizer, default_corpus


def test_tokenizer_has_qwen_specials_left_padding_and_round_trips_answers():
    tok = build_tokenizer()
    assert tok.padding_side == "left"
    assert tok.pad_token == "<|endoftext|>" and tok.eos_token == "<|im_end|>"
    for special in SPECIAL_TOKENS:
        ids = tok(special, add_special_tokens=False)["input_ids"]
        assert len(ids) == 1, special  # never split
    answer = schemas.format_command(schemas.ALL_COMBINATIONS[40])
    ids = tok(answer, add_special_tokens=False)["input_ids"]
    assert tok.decode(ids) == answer
    # trained on the canonical answers: they compress well below one token per character
    assert len(ids) < len(answer) / 2


def test_tokenizer_rejects_empty_corpus():
    with pytest.raises(ValueError, match="empty"):
        build_tokenizer([])


def test_default_corpus_covers_prompts_and_all_answers():
    corpus = default_corpus()
    for combo in schemas.ALL_COMBINATIONS:
        assert schemas.format_command(combo) in corpus
    assert any("Command Types" in t for t in corpus)


@pytest.mark.parametrize("arch", ["qwen2_vl", "qwen2_5_vl"])
def test_build_round_trip_and_generate(tmp_path, arch):
    path = build_tiny_vlm(tmp_path / arch, arch=arch, seed=3)
    processor = AutoProcessor.from_pretrained(path, local_files_only=True)
    model = AutoModelForImageTextToText.from_pretrained(path, local_files_only=True).eval()
    expected = {"qwen2_vl": "Qwen2VLForConditionalGeneration", "qwen2_5_vl": "Qwen2_5_VLForConditionalGeneration"}
    assert type(model).__name__ == expected[arch]
    assert processor.tokenizer.padding_side == "left"
    assert sum(p.numel() for p in model.parameters()) < 500_000
    assert model.generation_config.eos_token_id == processor.tokenizer.convert_tokens_to_ids("<|im_end|>")

    # same seed -> same weights (the build is reproducible)
    again = AutoModelForImageTextToText.from_pretrained(
        build_tiny_vlm(tmp_path / f"{arch}-again", arch=arch, seed=3), local_files_only=True
    )
    for (name, a), (_, b) in zip(model.state_dict().items(), again.state_dict().items()):
        assert torch.equal(a, b), name

    image = Image.new("RGB", (80, 60), (30, 120, 200))
    messages = [[{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": "Describe the road."}]}]]
    prompt = processor.apply_chat_template(messages[0], add_generation_prompt=True)
    assert "<|vision_start|><|image_pad|><|vision_end|>Describe the road." in prompt
    assert prompt.endswith("<|im_start|>assistant\n")
    enc = processor(text=[prompt], images=[image], return_tensors="pt")
    n_image_tokens = int((enc["input_ids"] == model.config.image_token_id).sum())
    assert n_image_tokens == int(enc["image_grid_thw"].prod()) // 4  # merge 2x2
    with torch.no_grad():
        out = model.generate(**enc, max_new_tokens=6, do_sample=False)
    new = out[0, enc["input_ids"].shape[1] :]
    assert 1 <= new.numel() <= 6
    assert isinstance(processor.decode(new, skip_special_tokens=True), str)


def test_unknown_arch_and_bad_heads(tmp_path):
    with pytest.raises(ValueError, match="unknown arch"):
        build_tiny_vlm(tmp_path, arch="llava")
    with pytest.raises(ValueError, match="multiple of num_heads"):
        build_tiny_vlm(tmp_path, hidden_size=30, num_heads=4)
