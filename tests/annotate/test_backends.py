"""annotate.backends: the hf backend on real tiny Qwen2-VL / Qwen2.5-VL models, constrained decoding,
seeded reproducibility, clear errors, and the remote-code backends through transformers' real
trust_remote_code loading of local stand-in folders (tests/fixtures/standins)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
from PIL import Image
from standins import write_minicpm_v25_standin, write_qwen_vl_chat_standin
from transformers import AutoModelForImageTextToText, AutoProcessor

import annotate.backends as backends
import schemas
from annotate.backends import BackendError, GenRequest, get_backend, resolve_model
from annotate.backends.constrained import CommandTrie
from prompts import load_prompt

CANONICAL = {schemas.format_command(c) for c in schemas.ALL_COMBINATIONS}
STRATEGY = load_prompt("paper_strategy").text
COMMAND = load_prompt("paper_command").text


@pytest.fixture(scope="session")
def tiny_models(tiny_vlm) -> dict[str, str]:
    return {arch: tiny_vlm(arch, seed=11) for arch in ("qwen2_vl", "qwen2_5_vl")}


@pytest.fixture(scope="session")
def hf_backends(tiny_models):
    return {arch: get_backend("hf", path, dtype="float32", max_new_tokens=10, batch_size=4)
            for arch, path in tiny_models.items()}


def _images(n: int, seed: int = 0) -> list[Image.Image]:
    rng = np.random.default_rng(seed)
    sizes = [(64, 48), (90, 60), (56, 56), (120, 70), (70, 100), (60, 40)]
    return [Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for w, h in
            (sizes[i % len(sizes)] for i in range(n))]


def _mixed_requests(images):
    """Prompts of very different lengths (the paper's strategy prompt is ~200 tokens)."""
    prompts = [STRATEGY, "What is ahead?", "Is the lane free to the left of the ego vehicle?", "Go?"]
    return [GenRequest(im, prompts[i % len(prompts)]) for i, im in enumerate(images)]


@pytest.mark.parametrize("arch", ["qwen2_vl", "qwen2_5_vl"])
def test_greedy_answer_same_alone_and_in_mixed_batch(hf_backends, arch):
    backend = hf_backends[arch]
    requests = _mixed_requests(_images(5))
    alone = [backend.generate([r])[0] for r in requests]
    together = backend.generate(requests)
    assert together == alone
    assert len(set(together)) > 1  # answers depend on image/prompt: the comparison is not vacuous


def test_hf_backend_matches_bare_generate(tiny_models, hf_backends):
    """The backend's answer is what a plain processor + model.generate loop gives for one request."""
    path = tiny_models["qwen2_vl"]
    processor = AutoProcessor.from_pretrained(path)
    model = AutoModelForImageTextToText.from_pretrained(path, dtype=torch.float32).eval()
    image = _images(1, seed=5)[0]
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": STRATEGY}]}]
    text = processor.apply_chat_template(messages, add_generation_prompt=True)
    enc = processor(text=[text], images=[image], return_tensors="pt")
    out = model.generate(**enc, max_new_tokens=10, do_sample=False)
    expected = processor.decode(out[0, enc["input_ids"].shape[1]:], skip_special_tokens=True)
    assert hf_backends["qwen2_vl"].generate([GenRequest(image, STRATEGY)]) == [expected]


@pytest.mark.parametrize("arch", ["qwen2_vl", "qwen2_5_vl"])
def test_constrained_answers_are_all_canonical_batched(hf_backends, arch):
    backend = hf_backends[arch]
    images = _images(4, seed=1)
    prompts = ["Commands?", "Give the four commands for this frame.", "cmd"]
    requests = [GenRequest(im, prompts[i % 3], constrained=True) for i, im in enumerate(images)]
    answers = backend.generate(requests)
    assert all(a in CANONICAL for a in answers), answers
    # the same frames unconstrained: a random model writes no canonical answer on its own
    free = backend.generate([GenRequest(r.image, r.prompt, max_new_tokens=35) for r in requests[:2]])
    assert not any(a in CANONICAL for a in free)
    assert [backend.generate([r])[0] for r in requests[:2]] == answers[:2]  # batching does not change them


def test_constrained_sampling_is_canonical_and_varies(hf_backends):
    backend = hf_backends["qwen2_vl"]
    image = _images(1, seed=2)[0]
    answers = backend.generate([GenRequest(image, "Commands?", seed=s, constrained=True) for s in range(4)])
    assert all(a in CANONICAL for a in answers)
    assert len(set(answers)) > 1


def test_trie_covers_exactly_the_81_answers(hf_backends):
    backend = hf_backends["qwen2_5_vl"]
    trie = CommandTrie(backend.tokenizer, backend.eos_token_ids)
    assert sorted(backend.tokenizer.decode(list(s)) for s in trie.sequences) == sorted(CANONICAL)
    assert trie.allowed(trie.sequences[0]).tolist() == sorted(backend.eos_token_ids)
    assert trie.allowed((-1,)) is None


def test_seeded_sampling_reproducible_alone_and_in_mixed_call(hf_backends):
    backend = hf_backends["qwen2_5_vl"]
    images = _images(5, seed=3)
    seeded = GenRequest(images[0], STRATEGY, seed=1234)
    alone = backend.generate([seeded])[0]
    mixed = _mixed_requests(images[1:]) + [GenRequest(images[2], COMMAND, seed=7)]
    mixed.insert(2, seeded)
    answers = backend.generate(mixed)
    assert answers[2] == alone
    assert backend.generate([GenRequest(images[0], STRATEGY, seed=s) for s in (1, 2, 3)]) != [alone] * 3


def test_max_new_tokens_per_request_and_default(tiny_models, hf_backends):
    """Each request's cap (or the backend default, 10 here) cuts the same greedy token stream."""
    path = tiny_models["qwen2_vl"]
    processor = AutoProcessor.from_pretrained(path)
    model = AutoModelForImageTextToText.from_pretrained(path, dtype=torch.float32).eval()
    image = _images(1, seed=4)[0]
    prompt = "Describe the road."
    messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
    enc = processor(text=[processor.apply_chat_template(messages, add_generation_prompt=True)], images=[image],
                    return_tensors="pt")
    stream = model.generate(**enc, max_new_tokens=25, do_sample=False)[0, enc["input_ids"].shape[1]:].tolist()
    assert len(stream) > 10
    answers = hf_backends["qwen2_vl"].generate([
        GenRequest(image, prompt, max_new_tokens=3),
        GenRequest(image, prompt),
        GenRequest(image, prompt, max_new_tokens=25),
    ])
    assert answers == [processor.decode(stream[:n], skip_special_tokens=True) for n in (3, 10, 25)]


def test_max_pixels_changes_image_tokens(tiny_models):
    small = get_backend("hf", tiny_models["qwen2_vl"], max_pixels=28 * 28)
    image = _images(1)[0].resize((200, 150))
    enc = small.processor(text=[small._chat_text("x")], images=[image], return_tensors="pt")
    assert enc["image_grid_thw"].prod().item() == 4  # one merged 28x28 patch
    # the engine decodes no more pixels than the processor keeps: the budget is read from it
    assert small.pixel_budget == 28 * 28
    assert get_backend("hf", tiny_models["qwen2_vl"]).pixel_budget == 56 * 56  # build_tiny_vlm's default
    with pytest.raises(ValueError, match="request 0: max_new_tokens must be >= 1"):
        small.generate([GenRequest(image, "x", max_new_tokens=0)])


def test_padding_forced_left_even_if_saved_right(tmp_path, tiny_vlm):
    path = shutil.copytree(tiny_vlm(seed=1), tmp_path / "m")  # a copy: the test saves into the folder
    processor = AutoProcessor.from_pretrained(path)
    processor.tokenizer.padding_side = "right"
    processor.save_pretrained(path)
    assert AutoProcessor.from_pretrained(path).tokenizer.padding_side == "right"
    backend = get_backend("hf", str(path), max_new_tokens=6)
    assert backend.tokenizer.padding_side == "left"
    requests = _mixed_requests(_images(4, seed=6))
    assert backend.generate(requests) == [backend.generate([r])[0] for r in requests]


def test_request_errors_name_the_request(hf_backends):
    backend = hf_backends["qwen2_vl"]
    good = GenRequest(_images(1)[0], "x")
    with pytest.raises(TypeError, match="request 1: image must be a PIL image"):
        backend.generate([good, GenRequest("frame.jpg", "x")])  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="request 0: prompt"):
        backend.generate([GenRequest(good.image, "")])
    assert backend.generate([]) == []


def test_unknown_backend_option_and_missing_models(tmp_path, monkeypatch):
    with pytest.raises(BackendError, match="unknown backend 'vllm'; known: hf, minicpm-v2.5, qwen-vl-chat"):
        get_backend("vllm", "demo")
    with pytest.raises(BackendError, match="unknown backend option.*beams"):
        get_backend("hf", "demo", beams=3)
    with pytest.raises(BackendError, match="neither a local folder nor in the local Hugging Face cache"):
        resolve_model("no-such-org/no-such-model")
    with pytest.raises(BackendError, match="no config.json"):
        resolve_model(tmp_path)
    (tmp_path / "weights.bin").write_bytes(b"")
    with pytest.raises(BackendError, match="is a file"):
        resolve_model(tmp_path / "weights.bin")
    monkeypatch.setattr(backends, "DEMO_MODEL_DIR", tmp_path / "model")
    with pytest.raises(BackendError, match=r"demo model not found.*python -m annotate.demo.train"):
        get_backend("hf", "demo")


def test_bad_device_and_dtype(tiny_models):
    with pytest.raises(BackendError, match="unknown dtype 'int8'"):
        get_backend("hf", tiny_models["qwen2_vl"], dtype="int8")
    with pytest.raises(BackendError, match="unknown device 'tpu'"):
        get_backend("hf", tiny_models["qwen2_vl"], device="tpu")
    if not torch.cuda.is_available():
        with pytest.raises(BackendError, match="no CUDA GPU"):
            get_backend("hf", tiny_models["qwen2_vl"], device="cuda")


def test_hf_refuses_a_remote_code_folder(tmp_path):
    folder = write_minicpm_v25_standin(tmp_path / "minicpm")
    with pytest.raises(BackendError, match="minicpm-v2.5 or qwen-vl-chat"):
        get_backend("hf", str(folder))


# --- remote-code backends, on stand-in folders loaded through transformers' trust_remote_code path ---

STANDINS = {"minicpm-v2.5": write_minicpm_v25_standin, "qwen-vl-chat": write_qwen_vl_chat_standin}


@pytest.fixture(scope="module")
def standin_folders(tmp_path_factory):
    root = tmp_path_factory.mktemp("standins")
    return {name: str(write(root / name, seed=5)) for name, write in STANDINS.items()}


@pytest.mark.parametrize("name", list(STANDINS))
def test_remote_code_backend_refuses_without_flag(standin_folders, name):
    with pytest.raises(BackendError, match="--trust-remote-code"):
        get_backend(name, standin_folders[name])


@pytest.mark.parametrize("name", list(STANDINS))
def test_remote_code_backend_answers_through_model_chat(standin_folders, name):
    backend = get_backend(name, standin_folders[name], trust_remote_code=True, temperature=1.5, top_p=1.0)
    # loaded from the folder's own code by transformers, not imported from tests/fixtures/standins
    assert type(backend.model).__module__.startswith("transformers_modules.")
    colours = [(250, 10, 10), (10, 10, 250), (10, 250, 10), (128, 128, 128)]
    images = [Image.new("RGB", (40, 30), c) for c in colours]
    greedy = backend.generate([GenRequest(im, COMMAND) for im in images])
    assert all(a in CANONICAL for a in greedy)  # the stand-in answers commands canonically
    assert len(set(greedy)) > 1  # and from the image
    assert backend.generate([GenRequest(images[0], STRATEGY)])[0] not in CANONICAL

    seeded = [GenRequest(images[0], COMMAND, seed=s) for s in range(6)]
    first = backend.generate(seeded)
    assert len(set(first)) > 1  # sampling varies with the seed
    assert backend.generate(seeded[::-1]) == first[::-1]  # and reproduces whatever the order
    assert backend.generate([GenRequest(images[0], COMMAND, max_new_tokens=2)])[0] != greedy[0]


@pytest.mark.parametrize("name", list(STANDINS))
def test_remote_code_backend_rejects_constrained(standin_folders, name):
    backend = get_backend(name, standin_folders[name], trust_remote_code=True)
    assert not backend.supports_constrained
    with pytest.raises(BackendError, match="max_pixels is not supported"):
        get_backend(name, standin_folders[name], trust_remote_code=True, max_pixels=1000)
    with pytest.raises(BackendError, match="constrained decoding is not supported"):
        backend.generate([GenRequest(Image.new("RGB", (8, 8)), COMMAND, constrained=True)])
