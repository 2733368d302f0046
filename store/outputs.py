"""Files the user names for a command's output (``--out``, ``--disagreements``, ``--plots``): one
check and one writer, used by every command that writes such a file.

:func:`check_output` refuses, in one line (:class:`OutputPathError`):

- a path inside a store folder: the store the command reads and any other (each folder from the
  path up to ``/`` is checked for a store's ``manifest.json`` or its ``.lock`` + ``shards/``),
  after resolving symlinks, since writing there could replace a store's own files
  (``--out STORE/manifest.json``, ``--disagreements STORE/shards/<shard>.parquet`` did);
- a folder (name a file in it) and a block device.

:func:`write_output` then writes, choosing by what the path is now:

- ``-``: standard output;
- a new path or a regular file (through symlinks: the link stays, its target is replaced):
  atomically, through a temporary file renamed onto it (:mod:`store.atomic`), so a reader sees
  the old file or the whole new one;
- a FIFO, a character device (``/dev/null``, a terminal), a socket, or a process's open file
  (``/dev/stdout`` = ``/proc/self/fd/1``, whatever it is redirected to): written through, never
  replaced (renaming onto ``/dev/full`` once replaced the system's device node);
  a write that fails there (``/dev/full``: no space) is one line too.
"""
from __future__ import annotations

import json
import os
import stat
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import BinaryIO

from store.atomic import atomic_write_with
from store.errors import StoreError
from store.files import file_kind
from store.manifest import FEATURES_FORMAT, FORMAT, LOCK_NAME, MANIFEST_NAME, SHARD_DIR

#: The name that means standard output.
STDOUT = "-"


class OutputPathError(StoreError):
    """An output path the command will not write (inside a store, a folder, a block device)."""


def is_store_folder(folder: Path) -> bool:
    """Whether ``folder`` holds a realad store (or a feature set of one): its manifest says so, or
    it has a store's lock file and shards folder (a store whose first shard is being written)."""
    manifest = folder / MANIFEST_NAME
    try:
        if manifest.is_file():
            with open(manifest, "rb") as fh:
                doc = json.load(fh)
            if isinstance(doc, dict) and doc.get("format") in (FORMAT, FEATURES_FORMAT):
                return True
    except (OSError, ValueError):
        pass
    return (folder / LOCK_NAME).is_file() and (folder / SHARD_DIR).is_dir()


def store_holding(path: str | os.PathLike) -> Path | None:
    """The nearest store folder that holds ``path`` (resolved) or is ``path`` itself, else None."""
    target = Path(os.path.realpath(path))
    for folder in (target, *target.parents):
        if is_store_folder(folder):
            return folder
    return None


def _names_a_descriptor(path: str | os.PathLike) -> bool:
    """Whether ``path`` reaches, link by link, a file descriptor of a process (``/proc/<pid>/fd/N``,
    ``/dev/fd/N``): ``/dev/stdout`` redirected to a file is then that open file, written through."""
    p = os.path.abspath(path)
    for _ in range(40):  # the kernel's own limit on links followed
        if os.path.realpath(os.path.dirname(p)).startswith("/proc/"):
            return True
        if not os.path.islink(p):
            return False
        p = os.path.normpath(os.path.join(os.path.dirname(p), os.readlink(p)))
    return False


def check_output(out: str | os.PathLike, what: str = "--out", stores: Sequence[str | os.PathLike] = ()) -> None:
    """Raise :class:`OutputPathError` where ``out`` must not be written (see the module docstring).
    ``stores`` are the stores the command reads (refused even where their manifest is unreadable)."""
    if str(out) == STDOUT:
        return
    try:
        mode = os.stat(out).st_mode
    except (FileNotFoundError, NotADirectoryError):
        mode = None  # a new path (writing it says why, if its folder cannot be made)
    except OSError as exc:
        raise OutputPathError(f"{what} {out}: cannot be written ({exc.strerror or exc})") from None
    kind = None if mode is None else file_kind(mode)
    if kind in ("a character device", "a FIFO", "a socket"):
        return  # written through, never replaced: not one of a store's files
    target = Path(os.path.realpath(out))
    for store in stores:
        root = Path(os.path.realpath(store))
        if target == root or root in target.parents:
            raise OutputPathError(f"{what} {out} is inside the store folder {store} (resolved: {target}); writing "
                                  "there could replace the store's own files: choose a path outside it")
    holder = store_holding(target)
    if holder is not None:
        raise OutputPathError(f"{what} {out} is inside the store folder {holder} (resolved: {target}); writing "
                              "there could replace a store's own files: choose a path outside any store")
    if kind is not None:  # a folder or a block device
        raise OutputPathError(f"{what} {out} is {kind}; name a file" + (" in it" if kind == "a folder" else ""))


def check_output_folder(folder: str | os.PathLike, what: str, stores: Sequence[str | os.PathLike] = ()) -> None:
    """Raise :class:`OutputPathError` where files may not be written into ``folder`` (``--plots``):
    it is, or is inside, a store folder, or it exists and is not a folder."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise OutputPathError(f"{what} {folder} is not a folder; name a folder for the files")
    check_output(os.path.join(folder, "plot.png"), what, stores)


def write_output(out: str | os.PathLike, fill: Callable[[BinaryIO], None], what: str = "--out",
                 stores: Sequence[str | os.PathLike] = ()) -> str:
    """Check ``out`` (:func:`check_output`) and write it with ``fill(binary_file)``; returns where
    the bytes went (the path, or ``<stdout>``). See the module docstring for how each kind is written."""
    check_output(out, what, stores)
    if str(out) == STDOUT:
        sys.stdout.flush()
        fill(sys.stdout.buffer)
        sys.stdout.buffer.flush()
        return "<stdout>"
    try:
        mode = os.stat(out).st_mode
    except (FileNotFoundError, NotADirectoryError):
        mode = None
    try:
        if mode is not None and (not stat.S_ISREG(mode) or _names_a_descriptor(out)):
            with open(out, "wb") as fh:  # FIFO, device, socket, an open descriptor: through it, never replaced
                fill(fh)
        else:
            atomic_write_with(os.path.realpath(out), fill)  # through a symlink: its target is replaced
    except OSError as exc:
        raise OutputPathError(f"{what} {out}: could not write it ({exc.strerror or exc})") from None
    return str(out)


def write_output_text(out: str | os.PathLike, text: str, what: str = "--out",
                      stores: Sequence[str | os.PathLike] = ()) -> str:
    """:func:`write_output` of ``text`` as UTF-8."""
    data = text.encode("utf-8")
    return write_output(out, lambda fh: fh.write(data), what, stores)
