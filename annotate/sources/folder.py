"""``folder`` source: every image under a folder, recursively, keyed by its path without extension."""
from __future__ import annotations

import os
from typing import Dict, Iterator

from annotate.sources.base import Frame, Source

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


class FolderSource(Source):
    """Images found recursively under ``root`` (extensions in :data:`IMAGE_EXTENSIONS`, any case).

    Order: paths sorted (folders walked in sorted order, files sorted within a folder).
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
        for dirpath, dirnames, filenames in os.walk(self.root):
            dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
            for filename in sorted(filenames):
                stem, ext = os.path.splitext(filename)
                if filename.startswith(".") or ext.lower() not in IMAGE_EXTENSIONS:
                    continue
                path = os.path.join(dirpath, filename)
                rel = os.path.relpath(path, self.root)
                key = os.path.splitext(rel)[0].replace(os.sep, "/")
                if key in seen:
                    self._problem(path, f"key {key!r} already used by {seen[key]}; skipped")
                    continue
                seen[key] = path
                yield Frame(key=key, image_path=path, source=self.name, meta={"relative_path": rel.replace(os.sep, "/")})
