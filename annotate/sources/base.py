"""What every dataset source yields (:class:`Frame`) and the contract a source honours (:class:`Source`).

A source turns a dataset on disk into an ordered stream of front-camera frames, each with the key the
planner dataloaders join on (nuScenes sample token, Bench2DriveZoo ``"v1/<clip>_<idx>"``, ...).
Problems that do not stop the listing (a frame without an image, a missing file) are collected as
``"path: reason"`` lines in :attr:`Source.problems` instead of aborting a run over millions of frames.
"""
from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from schemas.errors import RealadError
from store.files import file_kind


class SourceError(RealadError):
    """The dataset cannot be listed at all (bad root, unknown source or option, corrupt table, ...)."""


@dataclass(frozen=True)
class Frame:
    """One front-camera frame to annotate.

    key: the join key planners use to look the annotation up (nuScenes: the sample token, VAD's and
        UniAD's ``info['token']``; Bench2Drive: ``folder + '_' + str(frame_idx)`` as Bench2DriveZoo names samples).
    image_path: absolute path of the image (it may be missing on disk; the engine reports that per frame).
    source: name of the source that produced the frame (``"nuscenes"``, ``"bench2drive"``, ...).
    meta: small JSON-serialisable facts about the frame (scene, timestamp, clip, ...).
    """

    key: str
    image_path: str
    source: str
    meta: dict[str, Any] = field(default_factory=dict)


class Source:
    """A dataset listing. Subclasses set :attr:`name` and implement :meth:`_iter_frames`.

    ``frames()`` is deterministic: the same data on disk always gives the same frames in the same order.
    ``problems`` is reset at the start of each ``frames()`` pass and filled while it runs.
    """

    name: ClassVar[str] = ""

    def __init__(self, root: str | os.PathLike) -> None:
        self.root = Path(os.path.abspath(root))
        self.problems: list[str] = []

    def frames(self) -> Iterator[Frame]:
        """Yield the frames in a deterministic order, collecting non-fatal problems on the way."""
        self.problems = []
        yield from self._iter_frames()

    def _iter_frames(self) -> Iterator[Frame]:
        raise NotImplementedError

    def _require_dir(self, what: str) -> None:
        """SourceError unless the root is a folder (``what`` names the expected content)."""
        if not self.root.is_dir():
            raise SourceError(f"{self.root}: not a folder (expected {what})")

    def _problem(self, path: str | os.PathLike, reason: str) -> None:
        """Record a non-fatal problem as ``"path: reason"``."""
        self.problems.append(f"{path}: {reason}")

    def _frame(self, key: str, image_path: str | os.PathLike, meta: dict[str, Any]) -> Frame:
        """Build a frame; an image that is missing or not a regular file is still yielded (the engine stores
        the frame with its ``error``) but noted in ``problems``."""
        path = os.path.abspath(image_path)
        if not os.path.isfile(path):
            self._problem(path, f"{image_problem(path)} (frame {key!r})")
        return Frame(key=key, image_path=path, source=self.name, meta=meta)


def image_problem(path: str | os.PathLike) -> str:
    """Why ``path`` is not a readable regular file: missing, a dangling or looping link, a FIFO, ..."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        if os.path.islink(path):
            return f"symlink to a missing file ({os.readlink(path)})"
        return "image file missing"
    except OSError as exc:  # ELOOP (a symlink loop), EACCES on a folder above, ...
        return f"image path unreadable ({exc.strerror or exc})"
    kind = file_kind(mode)
    return f"image path is {kind}, not a regular file" if kind else "image file unreadable"


def json_objects(lines: Iterable[str], path: str | os.PathLike,
                 error: type[Exception]) -> Iterator[tuple[int, dict[str, Any]]]:
    """(line number, object) for each non-blank line of a JSON-lines file; a line that is not JSON, or
    not a JSON object, raises ``error`` naming the file and the line."""
    for line_no, line in enumerate(lines, start=1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as exc:
            raise error(f"{path}: line {line_no}: not valid JSON ({exc.msg})") from None
        if not isinstance(obj, dict):
            raise error(f"{path}: line {line_no}: expected a JSON object, got {type(obj).__name__}")
        yield line_no, obj
