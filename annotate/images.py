"""Front-camera image loading, off the model's critical path.

Each image is decoded exactly once per frame; the same decoded image serves both prompts and
every regeneration. Loading runs in a thread pool a few batches ahead of generation (PIL's
decoders release the GIL), so the model never waits on disk or JPEG decoding.
"""
from __future__ import annotations

import os
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Iterator, Sequence

from PIL import Image, UnidentifiedImageError


@dataclass
class LoadedImage:
    image: Image.Image | None
    error: str | None


def load_image(path: str, max_pixels: int | None = None) -> LoadedImage:
    """Decode ``path`` to RGB. Never raises: a missing or corrupt file gives ``error``.

    With ``max_pixels``, a large JPEG is decoded at a reduced DCT scale that still keeps at least
    ``max_pixels`` pixels (the VLM processor downsizes to that budget anyway), which makes
    decoding 1600x900 Bench2Drive frames several times cheaper.
    """
    if not os.path.exists(path):
        return LoadedImage(None, f"image file not found: {path}")
    try:
        with Image.open(path) as im:
            if max_pixels and im.format == "JPEG":
                w, h = im.size
                scale = 1
                while scale < 8 and (w // (scale * 2)) * (h // (scale * 2)) >= max_pixels:
                    scale *= 2
                if scale > 1:
                    im.draft("RGB", (w // scale, h // scale))
            img = im.convert("RGB")
            img.load()
        if img.width < 1 or img.height < 1:
            return LoadedImage(None, f"image has no pixels: {path}")
        return LoadedImage(img, None)
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as exc:
        return LoadedImage(None, f"cannot decode image {path}: {type(exc).__name__}: {exc}")


def prefetch(paths_batches: Iterable[Sequence[str]], *, workers: int = 4, depth: int = 2,
             max_pixels: int | None = None) -> Iterator[list[LoadedImage]]:
    """Yield the decoded images of each batch of paths, decoding up to ``depth`` batches ahead."""
    batches = iter(paths_batches)
    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="realad-img") as pool:
        window: list[list[Future]] = []

        def submit_next() -> bool:
            try:
                paths = next(batches)
            except StopIteration:
                return False
            window.append([pool.submit(load_image, p, max_pixels) for p in paths])
            return True

        for _ in range(max(1, depth)):
            if not submit_next():
                break
        while window:
            futs = window.pop(0)
            submit_next()
            yield [f.result() for f in futs]
