"""Torch runtime choices shared by the backends: device (read by :func:`store.encoder.resolve_device`), dtype, seeding."""
from __future__ import annotations

import random

import torch

from annotate.backends import BackendError
from store.encoder import DeviceError, resolve_device

DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


def torch_device(device: str) -> torch.device:
    """``--device`` as :func:`store.encoder.resolve_device` reads it, as a torch device; BackendError
    for a device the model cannot run on."""
    try:
        return torch.device(resolve_device(device))
    except DeviceError as exc:
        raise BackendError(str(exc)) from None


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
