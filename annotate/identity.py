"""Location-free identities of model and encoder folders.

Resume and shared stores match stored rows by annotation set, so the identity of a model or an
encoder must not depend on where its folder is mounted or how its path was typed
(``/models/x``, ``x``, ``/models/x/``): it is the folder's name and a digest of its configuration
files (and of its weight files' names and sizes, which tells checkpoints apart cheaply).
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


def model_identity(model: str | os.PathLike) -> str:
    """The identity an annotation set records for ``--model`` (``demo``, a folder or a cached hub id).

    A hub id keeps its name (``hub:Qwen/Qwen2-VL-2B-Instruct@<digest>``), so two machines with the
    same snapshot agree; a local folder is identified by :func:`folder_id`.
    """
    from annotate.backends import resolve_model

    s = str(model)
    folder = resolve_model(s)
    if s == "demo":
        return folder_id(folder, prefix="demo")
    if Path(s).expanduser().is_dir():
        return folder_id(folder)
    return folder_id(folder, prefix="hub").replace(f"hub:{folder.name}@", f"hub:{s}@", 1)
