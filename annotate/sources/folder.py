"""``folder`` source: every image under a folder, recursively, keyed by its path without extension."""
from __future__ import annotations

import os
from collections.abc import Callable, Iterator

import schemas
from annotate.sources.base import Frame, Source

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".bmp", ".webp")


class FolderSource(Source):
    """Images found recursively under ``root`` (extensions in :data:`IMAGE_EXTENSIONS`, any case).

    Order: sorted by path components (``a.jpg`` < ``b/10.jpg`` < ``b/2.jpg`` < ``c.jpg``), listed lazily.
    Key: the path relative to ``root`` without its extension, ``/``-separated (``"town1/000017"``).
    Names starting with ``.`` (hidden files, macOS ``._*`` resource forks) are skipped. Two images that
    differ only by extension would share a key: the first in sorted order is kept, the other is noted
    in ``problems``, and so is an image whose path is not UTF-8 (a store keys frames by valid Unicode).
    Symlink loops and unreadable folders are noted in ``problems`` and skipped; an
    image-named entry that is no regular file (a FIFO, a dangling link) is yielded and noted, so the
    run stores it with its error.
    """

    name = "folder"

    def __init__(self, root: str | os.PathLike) -> None:
        super().__init__(root)
        self._require_dir("a folder of images")

    def _iter_frames(self) -> Iterator[Frame]:
        seen: dict[str, str] = {}
        for path, regular in _walk_sorted(self.root, self._problem):
            rel = os.path.relpath(path, self.root).replace(os.sep, "/")
            if schemas.unicode_problem(path):  # a name that is not UTF-8: no store column can hold its key
                self._problem(os.fsencode(path).decode("utf-8", "backslashreplace"),
                              "file or folder name is not UTF-8 (no store can hold it as a key); skipped")
                continue
            key = os.path.splitext(rel)[0]
            if key in seen:
                self._problem(path, f"key {key!r} already used by {seen[key]}; skipped")
                continue
            seen[key] = path
            meta = {"relative_path": rel}
            # an image-named entry that is no regular file (a FIFO, a dangling link) is still a frame: the
            # engine stores it with its error, and the problem is noted here
            yield Frame(key=key, image_path=path, source=self.name, meta=meta) if regular else \
                self._frame(key, path, meta)


def _walk_sorted(folder: str | os.PathLike, problem: Callable[[str, str], None],
                 ancestors: frozenset[str] = frozenset()) -> Iterator[tuple[str, bool]]:
    """(path, is a regular file) of the image-named entries under ``folder`` in path-component order
    (files and sub-folders merged by name), lazily.

    Symlinked folders are followed like ``find -L``; a link back to a folder being walked is not (no loop).
    What cannot be walked (a symlink loop, a folder that cannot be read) goes to ``problem`` and the walk
    goes on.
    """
    real = os.path.realpath(folder)
    if real in ancestors:
        return
    ancestors = ancestors | {real}
    try:
        with os.scandir(folder) as it:
            entries = sorted((e for e in it if not e.name.startswith(".")), key=lambda e: e.name)
    except OSError as exc:
        problem(str(folder), f"folder cannot be listed ({exc.strerror or exc}); skipped")
        return
    for entry in entries:
        try:
            is_dir = entry.is_dir()
        except OSError as exc:  # ELOOP: a symlink loop (a -> b -> a)
            problem(entry.path, f"cannot be followed ({exc.strerror or exc}); skipped")
            continue
        if is_dir:
            yield from _walk_sorted(entry.path, problem, ancestors)
        elif os.path.splitext(entry.name)[1].lower() in IMAGE_EXTENSIONS:
            try:
                regular = entry.is_file()
            except OSError:
                regular = False
            yield entry.path, regular
        elif entry.is_symlink() and not os.path.exists(entry.path):  # it may have named a folder of images
            problem(entry.path, f"dangling symlink (to {os.readlink(entry.path)}); skipped")
