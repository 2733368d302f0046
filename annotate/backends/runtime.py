"""Torch runtime choices shared by the backends: device, dtype, seeding."""
from __future__ import annotations

import random

import torch

from annotate.backends import BackendError

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def resolve_device(device: str) -> torch.device:
    """``cpu``, ``cuda`` (error if none is visible) or ``auto`` (cuda when available)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda"):
        if not torch.cuda.is_available():
            raise BackendError(f"device {device!r} requested but no CUDA GPU is visible; use --device cpu")
        return torch.device(device)
    if device == "cpu":
        return torch.device("cpu")
    raise BackendError(f"unknown device {device!r}; use cpu, cuda or auto")


def resolve_dtype(dtype: str, device: torch.device) -> torch.dtype | str:
    """A torch dtype for ``from_pretrained``.

    ``auto`` is the checkpoint's own dtype on a GPU, and float32 on CPU (half precision on CPU is
    slow and some kernels lack it).
    """
    if dtype == "auto":
        return "auto" if device.type == "cuda" else torch.float32
    if dtype not in DTYPES:
        raise BackendError(f"unknown dtype {dtype!r}; use auto, {', '.join(DTYPES)}")
    return DTYPES[dtype]


def seed_all(seed: int) -> None:
    """Seed every RNG sampling can touch, so a seeded request reproduces on its own."""
    random.seed(seed)
    torch.manual_seed(seed)
    if torch.cuda.is_available():
        torch.cuda.manual_seed_all(seed)
