"""Location-free identities of model and encoder folders.

Resume and shared stores match stored rows by annotation set, so the identity of a model or an
encoder must not depend on where its folder is mounted or how its path was typed
(``/models/x``, ``x``, ``/models/x/``): it is the folder's name and a digest of its configuration
files (and of its weight files' names and sizes, which tells checkpoints apart cheaply). The
model's identity (:func:`annotate.identity.model_identity`) builds on :func:`folder_id`.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path


def folder_id(path: str | os.PathLike, prefix: str = "local") -> str:
    """``"<prefix>:<folder name>@<12 hex>"`` for a model or encoder folder."""
    path = Path(path).resolve()
    h = hashlib.sha256()
    for name in sorted(os.listdir(path)):
        p = path / name
        if p.is_file() and p.suffix in {".json", ".txt", ".jinja", ".model", ".py"}:
            h.update(name.encode())
            h.update(p.read_bytes())
        elif p.is_file():  # weights: name and size are enough to tell versions apart cheaply
            h.update(f"{name}:{p.stat().st_size}".encode())
    return f"{prefix}:{path.name}@{h.hexdigest()[:12]}"
