"""The ``hf`` backend: natively supported image-text-to-text models through transformers.

Loads ``AutoProcessor`` + ``AutoModelForImageTextToText`` from a local folder (never the network)
and prompts through the model's own chat template: one user turn holding the image, then the
prompt text. Always pads on the left, whatever the saved processor says, because batched
generation with right padding silently changes the shorter prompts' answers.

Constrained requests (:mod:`annotate.backends.constrained`) always get the tokens the longest
canonical answer needs, whatever ``max_new_tokens`` says: a cut answer could only be invalid.

Scheduling: greedy requests are grouped by (constrained, max_new_tokens), sorted by prompt length
and image size (so a batch holds similar shapes and pads little) and run ``batch_size`` at a time
with ``do_sample=False``. Seeded requests run alone after :func:`seed_all`, with ``do_sample=True``
at the backend's temperature / top-p (top-k off), so the answer for (request, seed) does not
depend on what else was in the call. Answers come back in input order, as
:class:`annotate.backends.answer.Answer` s: ``length`` when the answer used all of
``max_new_tokens`` without an end-of-sequence token, ``stop`` otherwise.
"""
from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import torch
import transformers
from transformers import AutoModelForImageTextToText, AutoProcessor, LogitsProcessorList

from annotate.backends import Backend, BackendError, BackendOptions, GenRequest
from annotate.backends.answer import LENGTH, STOP, Answer
from annotate.backends.constrained import CommandLogitsProcessor, CommandTrie
from annotate.backends.runtime import resolve_dtype, seed_all, torch_device


def apply_max_pixels(image_processor, max_pixels: int, model_id: str) -> None:
    """Cap the image processor's pixel budget (Qwen-style ``size={shortest_edge, longest_edge}``)."""
    size = getattr(image_processor, "size", None)
    size = dict(size) if size is not None else {}
    if size.get("longest_edge") is None or not hasattr(image_processor, "merge_size"):
        raise BackendError(
            f"max_pixels: the image processor of {model_id} ({type(image_processor).__name__}, size={size}) "
            "has no pixel budget to set; leave max_pixels unset for this model"
        )
    size = {k: v for k, v in size.items() if v is not None}
    size["longest_edge"] = int(max_pixels)
    size["shortest_edge"] = min(int(size.get("shortest_edge") or max_pixels), int(max_pixels))
    image_processor.size = size


def _refuse_remote_code(model_path: Path, model_id: str) -> None:
    """The hf backend never runs a model folder's own code; say which backend does."""
    try:
        config = json.loads((model_path / "config.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise BackendError(f"{model_id}: cannot read {model_path / 'config.json'}: {exc}") from exc
    if "auto_map" in config:
        raise BackendError(
            f"{model_id} ships its own model code (auto_map in config.json); the hf backend runs only models "
            "transformers supports natively. Remote-code models use --backend minicpm-v2.5 or qwen-vl-chat "
            "with --trust-remote-code."
        )


def pixel_budget(image_processor) -> int | None:
    """The pixel count a Qwen-style image processor resizes images down to, or None if it has none."""
    size = dict(getattr(image_processor, "size", None) or {})
    if not hasattr(image_processor, "merge_size") or not size.get("longest_edge"):
        return None
    return int(size["longest_edge"])


class HFBackend(Backend):
    """Native transformers VLMs; greedy batched, seeded one by one, optional constrained decoding."""

    name = "hf"
    supports_constrained = True

    def __init__(self, model_id: str, model_path: Path, options: BackendOptions) -> None:
        super().__init__(model_id, model_path, options)
        self.device = torch_device(options.device)
        dtype = resolve_dtype(options.dtype, self.device)
        _refuse_remote_code(model_path, model_id)
        try:
            self.processor = AutoProcessor.from_pretrained(model_path, local_files_only=True)
        except (OSError, ValueError) as exc:
            raise BackendError(f"cannot load the processor of {model_id} from {model_path}: {exc}") from exc
        tokenizer = getattr(self.processor, "tokenizer", None)
        if tokenizer is None:
            raise BackendError(f"{model_id}: the processor ({type(self.processor).__name__}) has no tokenizer")
        if getattr(self.processor, "chat_template", None) is None and tokenizer.chat_template is None:
            raise BackendError(f"{model_id}: no chat template in {model_path}; the hf backend needs one")
        tokenizer.padding_side = "left"
        if tokenizer.pad_token_id is None:
            tokenizer.pad_token = tokenizer.eos_token
        self.tokenizer = tokenizer
        if options.max_pixels is not None:
            apply_max_pixels(self.processor.image_processor, options.max_pixels, model_id)
        self.pixel_budget = pixel_budget(getattr(self.processor, "image_processor", None))
        load_kwargs = {"dtype": dtype, "local_files_only": True}
        if options.attn_implementation:
            load_kwargs["attn_implementation"] = options.attn_implementation
        try:
            self.model = AutoModelForImageTextToText.from_pretrained(model_path, **load_kwargs)
        except ValueError as exc:
            raise BackendError(
                f"{model_id}: transformers {transformers.__version__} cannot load it as an image-text-to-text "
                f"model ({exc}). Remote-code models use --backend minicpm-v2.5 or qwen-vl-chat."
            ) from exc
        self.model.to(self.device).eval()
        eos = self.model.generation_config.eos_token_id
        if eos is None:
            eos = tokenizer.eos_token_id
        self.eos_token_ids = [eos] if isinstance(eos, int) else list(eos)
        self._trie: CommandTrie | None = None
        self._templates: dict[str, str] = {}
        self.settings.update(device=str(self.device), dtype=str(self.model.dtype), batch_size=options.batch_size)

    @property
    def trie(self) -> CommandTrie:
        """The trie of canonical answers in this model's tokens (built on first constrained use)."""
        if self._trie is None:
            self._trie = CommandTrie(self.tokenizer, self.eos_token_ids)
        return self._trie

    def generate(self, requests: Sequence[GenRequest]) -> list[str]:
        self._check_requests(requests)
        answers: list[str | None] = [None] * len(requests)
        greedy: dict[tuple[bool, int], list[int]] = {}
        for i, req in enumerate(requests):
            if req.seed is None:
                budget = 0 if req.constrained else self._max_new_tokens(req)
                greedy.setdefault((req.constrained, budget), []).append(i)
            else:
                answers[i] = self._run([req], seed=req.seed)[0]
        bs = self.options.batch_size
        for idx in greedy.values():
            idx.sort(key=lambda i: (len(requests[i].prompt), requests[i].image.size))
            for start in range(0, len(idx), bs):
                chunk = idx[start : start + bs]
                for i, text in zip(chunk, self._run([requests[i] for i in chunk], seed=None)):
                    answers[i] = text
        return answers  # type: ignore[return-value]

    def _chat_text(self, prompt: str) -> str:
        """The chat-templated text of one user turn (image, then prompt), with the generation prompt."""
        text = self._templates.get(prompt)
        if text is None:
            messages = [{"role": "user", "content": [{"type": "image"}, {"type": "text", "text": prompt}]}]
            text = self.processor.apply_chat_template(messages, add_generation_prompt=True, tokenize=False)
            self._templates[prompt] = text
        return text

    def _run(self, batch: list[GenRequest], *, seed: int | None) -> list[Answer]:
        """One ``generate`` call over requests that share constrained / max_new_tokens."""
        enc = self.processor(
            text=[self._chat_text(r.prompt) for r in batch],
            images=[r.image for r in batch],
            padding=True,
            return_tensors="pt",
        ).to(self.device, dtype=self.model.dtype)
        prompt_len = enc["input_ids"].shape[1]
        max_new = self._max_new_tokens(batch[0])
        kwargs = {
            "max_new_tokens": max_new,
            "pad_token_id": self.tokenizer.pad_token_id,
            "eos_token_id": self.eos_token_ids,
        }
        if batch[0].constrained:
            kwargs["logits_processor"] = LogitsProcessorList([CommandLogitsProcessor(self.trie, prompt_len)])
            # a constrained answer needs exactly its own tokens + EOS; a smaller cap could only cut it
            kwargs["max_new_tokens"] = self.trie.max_len
        if seed is None:
            kwargs["do_sample"] = False
        else:
            seed_all(seed)
            kwargs.update(do_sample=True, temperature=self.options.temperature, top_p=self.options.top_p, top_k=0)
        with torch.inference_mode():
            out = self.model.generate(**enc, **kwargs)
        new = out[:, prompt_len:]
        ended = torch.isin(new, torch.tensor(self.eos_token_ids, device=new.device)).any(dim=1).tolist()
        cut = new.shape[1] >= kwargs["max_new_tokens"]  # a sequence without EOS that used every token
        texts = self.processor.batch_decode(new, skip_special_tokens=True)
        return [Answer(t, STOP if e or not cut else LENGTH) for t, e in zip(texts, ended)]
