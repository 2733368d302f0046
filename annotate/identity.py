"""The location-free identity of a model (``--model``): :func:`store.identity.folder_id` of its folder,
with a hub id keeping its name."""
from __future__ import annotations

import os
from pathlib import Path

from annotate.backends import resolve_model
from store.identity import folder_id


def model_identity(model: str | os.PathLike) -> str:
    """The identity an annotation set records for ``--model`` (``demo``, a folder or a cached hub id).

    A hub id keeps its name (``hub:Qwen/Qwen2-VL-2B-Instruct@<digest>``), so two machines with the
    same snapshot agree; a local folder is identified by :func:`folder_id`.
    """
    s = str(model)
    folder = resolve_model(s)
    if s == "demo":
        return folder_id(folder, prefix="demo")
    if Path(s).expanduser().is_dir():
        return folder_id(folder)
    return folder_id(folder, prefix="hub").replace(f"hub:{folder.name}@", f"hub:{s}@", 1)
