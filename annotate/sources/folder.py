"""``folder`` source: every image under a folder, recursively, keyed by its path without extension."""
from __future__ import annotations

import os
from typing import Dict, FrozenSet, Iterator

from annotate.sources.base import Frame, Source

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


class FolderSource(Source):
    """Images found recursively under ``root`` (extensions in :data:`IMAGE_EXTENSIONS`, any case).

    Order: sorted by path components (``a.jpg`` < ``b/10.jpg`` < ``b/2.jpg`` < ``c.jpg``), listed lazily.
    Key: the path relative to ``root`` without its extension, ``/``-separated (``"town1/000017"``).
    Names starting with ``.`` (hidden files, macOS ``._*`` resource forks) are skipped. Two images that
    differ only by extension would share a key: the first in sorted order is kept, the other is noted
    in ``problems``.
    """

    name = "folder"

    def __init__(self, root: str | os.PathLike) -> None:
        super().__init__(root)
        self._require_dir("a folder of images")

    def _iter_frames(self) -> Iterator[Frame]:
        seen: Dict[str, str] = {}
        for path in _walk_sorted(self.root):
            rel = os.path.relpath(path, self.root).replace(os.sep, "/")
            key = os.path.splitext(rel)[0]
            if key in seen:
                self._problem(path, f"key {key!r} already used by {seen[key]}; skipped")
                continue
            seen[key] = path
            yield Frame(key=key, image_path=path, source=self.name, meta={"relative_path": rel})


def _walk_sorted(folder: str | os.PathLike, ancestors: FrozenSet[str] = frozenset()) -> Iterator[str]:
    """Image paths under ``folder`` in path-component order (files and sub-folders merged by name), lazily.

    Symlinked folders are followed like ``find -L``; a link back to a folder being walked is not (no loop).
    """
    real = os.path.realpath(folder)
    if real in ancestors:
        return
    ancestors = ancestors | {real}
    with os.scandir(folder) as it:
        entries = sorted((e for e in it if not e.name.startswith(".")), key=lambda e: e.name)
    for entry in entries:
        if entry.is_dir():
            yield from _walk_sorted(entry.path, ancestors)
        elif os.path.splitext(entry.name)[1].lower() in IMAGE_EXTENSIONS and entry.is_file():
            yield entry.path
