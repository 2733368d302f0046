"""Backends for hub "remote code" VLMs: MiniCPM-Llama3-V-2.5 and Qwen-VL-Chat (v1).

These models ship their own Python code with the weights and answer through their own
``model.chat``; loading them runs that code, so :func:`annotate.backends.get_backend` refuses them
unless ``trust_remote_code`` is set. Both answer one request per call (MiniCPM's ``chat`` takes one
image; Qwen-VL-Chat degrades when batched), so requests run one at a time, in input order.
Loading is local only (``local_files_only=True``). Constrained decoding is not offered: their
``chat`` does not expose logits processors.

Decoding: greedy requests call ``chat`` deterministically (MiniCPM: ``sampling=False``, which the
model runs as its own 3-beam search; Qwen-VL-Chat: ``do_sample=False``). Seeded requests seed the
RNGs, then sample at the backend's temperature / top-p.
"""
from __future__ import annotations

import abc
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from transformers import AutoModel, AutoModelForCausalLM, AutoProcessor, AutoTokenizer

from annotate.backends import Backend, BackendError, BackendOptions, GenRequest
from annotate.backends.runtime import resolve_dtype, seed_all, torch_device

_PROCESSOR_FILES = ("processor_config.json", "preprocessor_config.json")


class RemoteCodeBackend(Backend):
    """Common loading and one-at-a-time scheduling for remote-code models."""

    needs_remote_code = True
    auto_model_class: Any = AutoModel

    def __init__(self, model_id: str, model_path: Path, options: BackendOptions) -> None:
        super().__init__(model_id, model_path, options)
        if options.max_pixels is not None:
            raise BackendError(f"max_pixels is not supported by the {self.name!r} backend (its code sizes images)")
        self.device = torch_device(options.device)
        kwargs: dict[str, Any] = {
            "trust_remote_code": options.trust_remote_code,  # True: get_backend refused to get here otherwise
            "local_files_only": True,
            "dtype": resolve_dtype(options.dtype, self.device),
        }
        if options.attn_implementation:
            kwargs["attn_implementation"] = options.attn_implementation
        try:
            self.tokenizer = AutoTokenizer.from_pretrained(model_path, trust_remote_code=options.trust_remote_code,
                                                           local_files_only=True)
            self.model = self.auto_model_class.from_pretrained(model_path, **kwargs)
        except (OSError, ValueError, ImportError) as exc:
            raise BackendError(f"cannot load {model_id} from {model_path} with the {self.name!r} backend: {exc}") from exc
        self.model.to(self.device).eval()
        self.settings.update(device=str(self.device), dtype=str(self.model.dtype), batch_size=1)

    def generate(self, requests: Sequence[GenRequest]) -> list[str]:
        self._check_requests(requests)
        out = []
        for req in requests:
            if req.seed is not None:
                seed_all(req.seed)
            with torch.inference_mode():
                out.append(self._chat(req))
        return out

    @abc.abstractmethod
    def _chat(self, req: GenRequest) -> str:
        """One ``model.chat`` call for ``req`` (RNGs already seeded for seeded requests)."""


class MiniCPMV25Backend(RemoteCodeBackend):
    """MiniCPM-Llama3-V-2.5 (the paper's VLM) through its ``model.chat(image, msgs, tokenizer, ...)``."""

    name = "minicpm-v2.5"
    auto_model_class = AutoModel

    def __init__(self, model_id: str, model_path: Path, options: BackendOptions) -> None:
        super().__init__(model_id, model_path, options)
        # Passed explicitly: with processor=None the model loads one by its hub name (network).
        # Snapshots from before the processor existed have no processor files; their chat takes none.
        self.processor = None
        if any((model_path / f).is_file() for f in _PROCESSOR_FILES):
            try:
                self.processor = AutoProcessor.from_pretrained(model_path, trust_remote_code=options.trust_remote_code,
                                                               local_files_only=True)
            except (OSError, ValueError, ImportError) as exc:
                raise BackendError(f"cannot load the processor of {model_id} from {model_path}: {exc}") from exc

    def _chat(self, req: GenRequest) -> str:
        kwargs: dict[str, Any] = {"sampling": req.seed is not None}
        if req.seed is not None:
            kwargs.update(temperature=self.options.temperature, top_p=self.options.top_p)
        answer = self.model.chat(
            image=req.image,
            msgs=[{"role": "user", "content": req.prompt}],
            tokenizer=self.tokenizer,
            processor=self.processor,
            max_new_tokens=self._max_new_tokens(req),
            stream=False,
            **kwargs,
        )
        return answer if isinstance(answer, str) else "".join(answer)


class QwenVLChatBackend(RemoteCodeBackend):
    """Qwen-VL-Chat (v1) through ``model.chat(tokenizer, query, history=None)``.

    Its query names the image by file path (``tokenizer.from_list_format``), so each image is
    written to a private temporary folder for the call and removed afterwards.
    """

    name = "qwen-vl-chat"
    auto_model_class = AutoModelForCausalLM

    def _chat(self, req: GenRequest) -> str:
        kwargs: dict[str, Any] = {"max_new_tokens": self._max_new_tokens(req)}
        if req.seed is None:
            kwargs["do_sample"] = False
        else:
            kwargs.update(do_sample=True, temperature=self.options.temperature, top_p=self.options.top_p, top_k=0)
        with tempfile.TemporaryDirectory(prefix="realad-qwenvl-") as tmp:
            path = Path(tmp) / "frame.png"
            req.image.save(path)
            query = self.tokenizer.from_list_format([{"image": str(path)}, {"text": req.prompt}])
            response, _history = self.model.chat(self.tokenizer, query, history=None, **kwargs)
        return response
