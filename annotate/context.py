"""The context of a run's per-frame work, built from its :class:`annotate.config.AnnotateConfig`:
the prompts, regeneration seeds, the backend (its class, opening and checking it), the annotation
set's identity, where the text encoder runs, and :class:`WorkContext`, all of it loaded once per
process (or per cluster worker). The scheduler, the executors and the engine import it; it imports
none of them.
"""
from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import prompts as prompt_registry
import schemas
from annotate import parse
from annotate.backends import Backend, BackendError, BackendOptions, backend_class, get_backend
from annotate.config import AnnotateConfig, AnnotateError
from annotate.identity import model_identity
from store.encoder import resolve_device


def derive_seed(run_seed: int, key: str, prompt_sha256: str, attempt: int) -> int:
    """Seed of a regeneration: a pure function of (run seed, frame key, prompt, attempt), int63."""
    blob = f"{run_seed}|{key}|{prompt_sha256}|{attempt}".encode()
    return int.from_bytes(hashlib.sha256(blob).digest()[:8], "big") & 0x7FFF_FFFF_FFFF_FFFF


class Prompts:
    """The run's two prompts (id, text, sha256) and the command parser of its command mode."""

    def __init__(self, cfg: AnnotateConfig) -> None:
        try:
            self.strategy = prompt_registry.load_prompt(cfg.strategy_prompt, cfg.prompt_dirs)
            self.command = prompt_registry.load_prompt(
                cfg.command_prompt or prompt_registry.DEFAULTS[cfg.command_mode], cfg.prompt_dirs)
        except prompt_registry.PromptError as exc:
            raise AnnotateError(str(exc)) from exc
        self.mode = cfg.command_mode
        self.parse_command: Callable = parse.parse_command_probs if self.mode == "probs" else parse.parse_command


def identity_columns(cfg: AnnotateConfig, pr: Prompts, encoder_id: str, model_id: str, model_key: str) -> dict[str, str]:
    """The set columns (and ``annotation_set`` id) of a run of ``cfg`` with ``pr``, ``encoder_id`` and the model's
    (``model_id`` column, model key)."""
    return schemas.set_identity(
        model_id=model_id, model_key=model_key, backend=cfg.backend, command_mode=cfg.command_mode,
        strategy_prompt_id=pr.strategy.id, strategy_prompt_sha256=pr.strategy.sha256,
        command_prompt_id=pr.command.id, command_prompt_sha256=pr.command.sha256, encoder_id=encoder_id,
        image_policy=cfg.image_policy)


def set_identity_for(cfg: AnnotateConfig, encoder_id: str, backend=None) -> dict[str, str]:
    """The set columns (and ``annotation_set`` id) a run of ``cfg`` writes in every row; resume
    matches stored rows against that id. A served backend's identity (served model name and server
    kind, not its URL) comes from ``backend``, built here when not given (that asks the servers)."""
    if backend is None and not backend_class_of(cfg).loads_weights:
        backend = open_backend(cfg)
    return identity_columns(cfg, Prompts(cfg), encoder_id, *model_identity_of(cfg, backend))


def backend_class_of(cfg: AnnotateConfig) -> type[Backend]:
    """The backend class ``cfg.backend`` names (imports no model code), or AnnotateError."""
    try:
        return backend_class(cfg.backend)
    except BackendError as exc:
        raise AnnotateError(str(exc)) from exc


def model_identity_of(cfg: AnnotateConfig, backend=None) -> tuple[str, str]:
    """(``model_id`` column, model key of the set id) for the run."""
    if backend is not None and backend.identity is not None:
        return backend.model_id, backend.identity
    if not cfg.model:
        raise AnnotateError(f"backend {cfg.backend!r} needs --model (a model folder, a cached hub id or 'demo')")
    try:
        return cfg.model, model_identity(cfg.model)
    except BackendError as exc:
        raise AnnotateError(str(exc)) from exc


def open_backend(cfg: AnnotateConfig):
    """Build the backend ``cfg`` names (loads the model; a served backend probes its servers) and
    check that it can run ``cfg``'s command mode."""
    backend = get_backend(cfg.backend, cfg.model, trust_remote_code=cfg.trust_remote_code,
                          batch_size=cfg.batch_size, **cfg.backend_options)
    check_backend(cfg, backend)
    return backend


def check_backend(cfg: AnnotateConfig, backend) -> None:
    """AnnotateError unless ``backend`` can run ``cfg``'s command mode (constrained decoding)."""
    if cfg.command_mode == "constrained" and not backend.supports_constrained:
        why = getattr(backend, "cannot_constrain_reason", None) or f"backend {cfg.backend!r} cannot constrain decoding"
        raise AnnotateError(f"{why}; use --command-mode free or probs")


def encoder_device(cfg: AnnotateConfig) -> str:
    """The text encoder runs where the VLM runs (CUDA when asked for and present), else on the CPU."""
    return resolve_device(str(cfg.backend_options.get("device") or BackendOptions.device), strict=False)


@dataclass
class WorkContext:
    """Everything the per-frame work needs, loaded once per process (or per cluster worker).

    ``base`` is the set identity columns plus ``run_id``, put in every row.
    """

    cfg: AnnotateConfig
    prompts: Prompts
    backend: Any  # annotate.backends.Backend
    encoder: Any  # store.encoder.TextEncoder (id, dim, encode)
    base: dict[str, str]

    @property
    def window(self) -> int:
        """Frames in progress at most (images decoded, requests queued or in flight)."""
        return max(2, 2 * self.backend.lanes * self.backend.max_batch)


__all__ = ["Prompts", "WorkContext", "backend_class_of", "check_backend", "derive_seed", "encoder_device",
           "identity_columns", "model_identity_of", "open_backend", "set_identity_for"]
