"""Front-camera image loading, off the model's critical path, bounded in memory whatever the file says.

Each image is decoded exactly once per frame; the same decoded image serves both prompts and
every regeneration. Loading runs in a thread pool a few batches ahead of generation (PIL's
decoders release the GIL), so the model never waits on disk or JPEG decoding.

What a file can do to a run is bounded here, and every failure is a per-frame ``error``, never an
exception:

- only regular files are opened (a FIFO would block the run forever, a device could be endless);
- the size a file *declares* in its header is checked against ``max_image_pixels`` before any pixel
  is decoded (a 48 KB PNG can declare 20000x20000). The check is ours, with our limit: files are
  identified without :func:`PIL.Image.open`, whose own check reads PIL's process-wide
  ``MAX_IMAGE_PIXELS`` and raises ``DecompressionBombError`` (or warns) on its own terms;
- right after decoding, an image is brought down to the model's pixel budget: JPEGs are decoded at a
  reduced DCT scale, other formats reduced by the largest integer factor that keeps the budget, so a
  returned image has fewer than 4x the budget's pixels (and at least the budget when the file had
  that many: the VLM processor then resizes it exactly as it would have resized the original);
- decoding itself is gated: the threads of one :func:`prefetch` decode at most ``max_image_pixels``
  pixels at once between them (an image alone always proceeds), so four workers meeting four huge
  frames do not hold four full-size images;
- 16-bit and 32-bit integer grayscale (modes ``I;16*``, ``I``) are scaled from their 16-bit range to
  8 bits, float images (``F``) from [0, 1] (or [0, 255]); values outside those ranges are refused with
  the reason (plain ``convert("RGB")`` clips them, which turns a 16-bit frame all white);
- EXIF orientation is applied, as image viewers do (a camera held upright writes landscape pixels and
  an orientation tag). nuScenes and Bench2Drive frames carry no orientation tag, so this only ever
  changes images from folders and manifests.
"""
from __future__ import annotations

import ctypes
import functools
import math
import os
import struct
import threading
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import IO

import numpy as np
from PIL import ExifTags, Image, ImageFile, ImageOps, UnidentifiedImageError

from store.files import file_kind

#: Default cap on the pixels an image may declare (``--max-image-pixels``): 200 megapixels holds any
#: camera frame (a 200 MP phone sensor is 16320x12240; driving datasets are 1-8 MP) while refusing
#: decompression bombs (20000x20000 = 400 MP). Decoding one such image takes about 1 GB at most.
DEFAULT_MAX_IMAGE_PIXELS = 200_000_000
#: Pixel budget used when the model's is unknown (remote-code backends size images in their own code):
#: 4096x4096, above every VLM processor's default (Qwen2-VL's is 12.8 MP), so only images of more than
#: four times that are reduced.
FALLBACK_PIXEL_BUDGET = 4096 * 4096
#: After decoding more pixels than this at full size (64 MB in RGB), freed memory is handed back to the
#: system (see :func:`_release_freed_memory`); camera frames (1-12 MP) never pay for it.
RELEASE_ABOVE_PIXELS = 16_000_000

_ORIENTATION = ExifTags.Base.Orientation


@dataclass
class LoadedImage:
    image: Image.Image | None
    error: str | None


class _Refused(Exception):
    """An image that decodes but has no defined 8-bit RGB form (the message says why)."""


class PixelGate:
    """Bounds the pixels being decoded at once by several threads.

    ``hold(n)`` waits until ``n`` more pixels fit under ``capacity``; a request alone always passes, so
    an image larger than the capacity is decoded by itself rather than never.
    """

    def __init__(self, capacity: int) -> None:
        self.capacity = max(1, int(capacity))
        self._used = 0
        self._cond = threading.Condition()

    @contextmanager
    def hold(self, pixels: int) -> Iterator[None]:
        with self._cond:
            while self._used and self._used + pixels > self.capacity:
                self._cond.wait()
            self._used += pixels
        try:
            yield
        finally:
            with self._cond:
                self._used -= pixels
                self._cond.notify_all()


def load_image(path: str, max_pixels: int | None = None, max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS,
               *, gate: PixelGate | None = None) -> LoadedImage:
    """Decode ``path`` to an 8-bit RGB image. Never raises: any problem gives ``error`` (see the module docstring).

    ``max_pixels`` is the model's pixel budget (None: unknown, :data:`FALLBACK_PIXEL_BUDGET`); an image
    larger than that comes back with fewer than 4x its pixels. ``max_image_pixels`` caps the size the
    file declares, checked before decoding. ``gate`` bounds decoding across threads (see :func:`prefetch`).
    """
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return LoadedImage(None, f"image file not found: {path}")
    except OSError as exc:  # a symlink loop, a folder we may not enter, ...
        return LoadedImage(None, f"cannot read image {path}: {exc.strerror or exc}")
    kind = file_kind(st.st_mode)
    if kind:
        return LoadedImage(None, f"image path is {kind}, not a regular file; not opened: {path}")
    budget = max_pixels if max_pixels and max_pixels > 0 else FALLBACK_PIXEL_BUDGET
    try:
        # O_NONBLOCK: should the path have been swapped for a FIFO since the stat, opening does not block
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
        with os.fdopen(fd, "rb") as f:
            kind = file_kind(os.fstat(f.fileno()).st_mode)
            if kind:
                return LoadedImage(None, f"image path is {kind}, not a regular file; not decoded: {path}")
            img, decoded = _decode(f, path, budget, max_image_pixels, gate)
    except _Refused as exc:
        return LoadedImage(None, f"{exc}: {path}")
    except Exception as exc:  # noqa: BLE001 - a frame's decoding failure, whatever PIL raises, is its error row
        return LoadedImage(None, f"cannot decode image {path}: {type(exc).__name__}: {exc}")
    if decoded > RELEASE_ABOVE_PIXELS:  # the full-size pixels are freed by now: give them back to the system
        _release_freed_memory()
    return LoadedImage(img, None)


#: The grey of the blind baseline's blank image (RGB): the middle of the 8-bit range.
BLANK_GREY = (128, 128, 128)


def blank_like(image: Image.Image) -> Image.Image:
    """A mid-grey RGB image of ``image``'s size: what ``--image-policy blank`` sends instead of the frame."""
    return Image.new("RGB", image.size, BLANK_GREY)


def _decode(f: IO[bytes], path: str, budget: int, max_image_pixels: int,
            gate: PixelGate | None) -> tuple[Image.Image, int]:
    """(8-bit RGB image within the budget, pixels decoded at full size on the way)."""
    im = _open_unchecked(f, path)
    w, h = im.size
    if w < 1 or h < 1:
        raise _Refused(f"image has no pixels ({w}x{h})")
    if w * h > max_image_pixels:
        raise _Refused(f"image declares {w}x{h} = {w * h:,} pixels, over the limit of {max_image_pixels:,} "
                       f"(--max-image-pixels); not decoded")
    if im.format in ("JPEG", "MPO"):
        scale = 1
        while scale < 8 and (w // (scale * 2)) * (h // (scale * 2)) >= budget:
            scale *= 2
        if scale > 1:
            im.draft("RGB", (w // scale, h // scale))  # the DCT decodes at 1/scale: never the full size
    decoded = im.size[0] * im.size[1]
    with (gate.hold(decoded) if gate is not None else _no_gate()):
        im.load()
        img = _reduce(im, budget)
    img = _oriented(img)
    return _to_rgb(img), decoded


@contextmanager
def _no_gate() -> Iterator[None]:
    yield


@functools.lru_cache(maxsize=1)
def _malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(None).malloc_trim  # glibc
    except (OSError, AttributeError):  # macOS, musl: nothing to call
        return None


def _release_freed_memory() -> None:
    """Return freed heap memory to the system (glibc's ``malloc_trim``; a no-op elsewhere).

    A full-size decode allocates in the heap arena of its worker thread, and glibc keeps what is freed
    there for reuse: without this, each of four workers keeps the memory of its largest image (measured:
    six 12000x12000 PNGs through a 4-worker prefetch peak at about 1 GB above the baseline, 0.4 GB with it).
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def _open_unchecked(f: IO[bytes], path: str) -> ImageFile.ImageFile:
    """:func:`PIL.Image.open` without PIL's global decompression-bomb check (the caller applies its own).

    Tries the format plugins in PIL's registry order, the common ones first, as ``Image.open`` does.
    """
    prefix = f.read(16)
    tried: set[str] = set()
    for register in (Image.preinit, Image.init):
        register()
        for fmt in list(Image.ID):
            if fmt in tried or fmt not in Image.OPEN:
                continue
            tried.add(fmt)
            factory, accept = Image.OPEN[fmt]
            accepted = accept(prefix) if accept else True
            if not accepted or isinstance(accepted, str):  # a str is PIL's "almost, but no" reason
                continue
            f.seek(0)
            try:
                return factory(f, path)
            except (SyntaxError, IndexError, TypeError, struct.error):
                continue  # not this format after all, as Image.open treats it
    raise UnidentifiedImageError(f"cannot identify image file {path!r}")


def _reduce(im: Image.Image, budget: int) -> Image.Image:
    """``im`` reduced by the largest integer factor that keeps at least ``budget`` pixels (box filter)."""
    w, h = im.size
    factor = math.isqrt(max(0, w * h // max(1, budget)))
    if factor < 2:
        return im
    if im.mode in ("1", "P", "PA") or im.mode.startswith("I;16"):  # palettes and I;16 cannot be averaged
        im = im.convert({"1": "L", "PA": "RGBA"}.get(im.mode) or
                        ("I" if im.mode.startswith("I;16") else "RGBA" if "transparency" in im.info else "RGB"))
    return im.reduce(factor)


def _oriented(img: Image.Image) -> Image.Image:
    """``img`` turned as its EXIF orientation says (a malformed EXIF block is ignored, as viewers do)."""
    try:
        orientation = img.getexif().get(_ORIENTATION, 1)
    except Exception:  # noqa: BLE001 - unreadable EXIF: show the pixels as stored
        return img
    if orientation in (None, 1):
        return img
    return ImageOps.exif_transpose(img)


def _to_rgb(img: Image.Image) -> Image.Image:
    """8-bit RGB; 16/32-bit integer and float grayscale scaled by their range (see the module docstring)."""
    mode = img.mode
    if mode == "RGB":
        return img
    if mode.startswith("I;16"):
        img, mode = img.convert("I"), "I"
    if mode == "I":
        values = np.asarray(img)
        lo, hi = int(values.min()), int(values.max())
        if lo < 0 or hi > 65535:
            raise _Refused(f"32-bit integer pixels span {lo}..{hi}, outside the 16-bit range 0..65535; "
                           f"no defined 8-bit scale")
        gray = ((values.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
        return Image.fromarray(gray, "L").convert("RGB")
    if mode == "F":
        values = np.asarray(img)
        if not np.isfinite(values).all():
            raise _Refused("float pixels include NaN or infinity; no defined 8-bit scale")
        lo, hi = float(values.min()), float(values.max())
        if lo < 0 or hi > 255:
            raise _Refused(f"float pixels span {lo:g}..{hi:g}, neither [0, 1] nor [0, 255]; no defined 8-bit scale")
        scale = 255.0 if hi <= 1.0 else 1.0
        gray = np.rint(values * scale).astype(np.uint8)
        return Image.fromarray(gray, "L").convert("RGB")
    return img.convert("RGB")


def prefetch(paths_batches: Iterable[Sequence[str]], *, workers: int = 4, depth: int = 2,
             max_pixels: int | None = None,
             max_image_pixels: int = DEFAULT_MAX_IMAGE_PIXELS) -> Iterator[list[LoadedImage]]:
    """Yield the decoded images of each batch of paths, decoding up to ``depth`` batches ahead.

    What it holds is bounded: ``depth`` batches of images of fewer than 4x ``max_pixels`` pixels each
    (see :func:`load_image`), plus at most ``max_image_pixels`` pixels being decoded at once by all
    ``workers`` together.
    """
    batches = iter(paths_batches)
    gate = PixelGate(max_image_pixels)
    with ThreadPoolExecutor(max_workers=max(1, workers), thread_name_prefix="realad-img") as pool:
        window: list[list[Future]] = []

        def submit_next() -> bool:
            try:
                paths = next(batches)
            except StopIteration:
                return False
            window.append([pool.submit(load_image, p, max_pixels, max_image_pixels, gate=gate) for p in paths])
            return True

        for _ in range(max(1, depth)):
            if not submit_next():
                break
        while window:
            futs = window.pop(0)
            submit_next()
            yield [f.result() for f in futs]
