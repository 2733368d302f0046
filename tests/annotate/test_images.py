"""Image loading against hostile and unusual files: bombs, FIFOs, huge frames, 16-bit and float modes, EXIF.

Every file here is real (written with PIL or byte by byte), and loading goes through the engine's own
``annotate.images.load_image`` / ``prefetch``.
"""
from __future__ import annotations

import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from image_files import fifo, good_jpeg, jpeg_bomb, png_bomb
from PIL import Image

from annotate import images
from annotate.images import PixelGate, load_image, prefetch

BUDGET = 401_408  # a Qwen2-VL pixel budget (512 patches of 28x28)


@pytest.mark.parametrize("make", [png_bomb, jpeg_bomb], ids=["png", "jpeg"])
def test_bombs_are_refused_from_their_header_without_pil_errors_or_warnings(tmp_path, make):
    path = make(tmp_path / ("bomb.png" if make is png_bomb else "bomb.jpg"))
    assert path.stat().st_size < 100_000  # 400 megapixels declared in a few KB
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # PIL's DecompressionBombWarning would fail the test
        loaded = load_image(str(path), BUDGET)
    assert loaded.image is None
    assert "20000x20000" in loaded.error and "--max-image-pixels" in loaded.error and str(path) in loaded.error


def test_the_pixel_cap_is_ours_whatever_pils_global_says(tmp_path, monkeypatch):
    ok = str(good_jpeg(tmp_path / "ok.jpg", size=(160, 90)))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 1000)  # PIL itself would refuse 14,400 pixels now
    assert load_image(ok).image.size == (160, 90)
    refused = load_image(ok, max_image_pixels=10_000)
    assert refused.image is None and "160x90 = 14,400 pixels" in refused.error and "10,000" in refused.error
    # and a cap above PIL's: 64 MP, which PIL's global would refuse (> 2 x 10 MP), decodes when allowed
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 10_000_000)
    big = load_image(str(png_bomb(tmp_path / "b.png", 8000, 8000)), BUDGET, max_image_pixels=64_000_000)
    assert big.error is None and big.image.size == (667, 667)  # reduced by 12 right after decoding


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_non_regular_image_paths_are_never_opened(tmp_path, kind):
    path = tmp_path / "frame.jpg"
    if kind == "fifo":
        fifo(path)
    else:
        path.mkdir()
    with ThreadPoolExecutor(1) as pool:
        future = pool.submit(load_image, str(path))
        try:
            loaded = future.result(timeout=20)  # opening a FIFO for reading would block until a writer comes
        finally:
            if kind == "fifo" and not future.done():  # unblock the reader so the test can end
                os.close(os.open(path, os.O_WRONLY | os.O_NONBLOCK))
    assert loaded.image is None and "not a regular file" in loaded.error
    assert ("a FIFO" if kind == "fifo" else "a folder") in loaded.error


@pytest.mark.parametrize("mode", ["L", "P", "I;16"])
def test_huge_images_come_back_reduced_right_after_decoding(tmp_path, mode):
    width, height = 6000, 4000
    if mode == "I;16":
        im = Image.fromarray(np.full((height, width), 40000, dtype=np.uint16))
    else:
        im = Image.new("L", (width, height), 128).convert(mode)
    path = tmp_path / "huge.png"
    im.save(path)
    loaded = load_image(str(path), BUDGET)
    w, h = loaded.image.size
    # at least the budget (the processor then resizes as it would the original), fewer than 4x it
    assert BUDGET <= w * h < 4 * BUDGET and abs(w / h - 1.5) < 0.01 and loaded.image.mode == "RGB"
    expected = 128 if mode != "I;16" else round(40000 * 255 / 65535)
    assert abs(loaded.image.getpixel((w // 2, h // 2))[0] - expected) <= 1


def test_unknown_budget_still_bounds_what_comes_back(tmp_path):
    path = tmp_path / "huge.png"
    Image.new("L", (9000, 8000), 7).save(path)
    w, h = load_image(str(path)).image.size  # remote-code backends have no known budget
    assert images.FALLBACK_PIXEL_BUDGET <= w * h < 4 * images.FALLBACK_PIXEL_BUDGET


def test_pixel_gate_lets_one_image_alone_through_and_serialises_what_does_not_fit():
    gate = PixelGate(100)
    holding, release, second_in = threading.Event(), threading.Event(), threading.Event()

    def first():
        with gate.hold(60):
            holding.set()
            release.wait(10)

    def second():
        with gate.hold(60):
            second_in.set()

    t1 = threading.Thread(target=first)
    t1.start()
    assert holding.wait(10)
    t2 = threading.Thread(target=second)
    t2.start()
    assert not second_in.wait(0.3)  # 60 + 60 > 100: waits for the first
    release.set()
    assert second_in.wait(10)
    t1.join(10)
    t2.join(10)
    with gate.hold(1000):  # larger than the capacity, but alone: passes
        pass


def test_prefetch_workers_share_one_decode_budget(tmp_path, monkeypatch):
    peaks: list[int] = []

    class RecordingGate(PixelGate):
        def hold(self, pixels):
            outer = super().hold(pixels)

            class _Ctx:
                def __enter__(ctx):
                    outer.__enter__()
                    peaks.append(self._used)

                def __exit__(ctx, *exc):
                    return outer.__exit__(*exc)
            return _Ctx()

    monkeypatch.setattr(images, "PixelGate", RecordingGate)
    paths = []
    for i in range(6):
        paths.append(str(tmp_path / f"{i}.png"))
        Image.new("L", (3000, 3000), 10 * i).save(paths[-1])
    batches = [paths[:2], paths[2:4], paths[4:]]
    out = list(prefetch(batches, workers=4, depth=3, max_pixels=BUDGET, max_image_pixels=10_000_000))
    assert all(li.error is None for b in out for li in b)
    assert len(peaks) == 6 and max(peaks) == 9_000_000  # one 9 MP decode at a time under a 10 MP cap


def _png16(path, values, mode="I;16"):
    arr = np.array([values], dtype=np.uint16 if mode == "I;16" else ">u2")
    Image.frombytes(mode, (len(values), 1), arr.tobytes()).save(path)
    return str(path)


@pytest.mark.parametrize("mode,suffix", [("I;16", ".png"), ("I;16B", ".tif")])
def test_16_bit_grayscale_is_scaled_by_its_range_not_clipped(tmp_path, mode, suffix):
    values = [0, 257, 1000, 32768, 65535]
    loaded = load_image(_png16(tmp_path / f"g16{suffix}", values, mode))
    assert loaded.error is None and loaded.image.mode == "RGB"
    got = [loaded.image.getpixel((i, 0)) for i in range(len(values))]
    assert got == [(round(v * 255 / 65535),) * 3 for v in values]  # 0, 1, 4, 128, 255: not all white


def test_32_bit_integer_and_float_images_are_scaled_or_refused_with_a_reason(tmp_path):
    Image.fromarray(np.array([[0, 65535, 30000]], dtype=np.int32), "I").save(tmp_path / "i32.tif")
    assert [load_image(str(tmp_path / "i32.tif")).image.getpixel((i, 0))[0] for i in range(3)] == [0, 255, 117]
    Image.fromarray(np.array([[-5, 70000]], dtype=np.int32), "I").save(tmp_path / "wide.tif")
    wide = load_image(str(tmp_path / "wide.tif"))
    assert wide.image is None and "-5..70000" in wide.error and "wide.tif" in wide.error

    Image.fromarray(np.array([[0.0, 0.5, 1.0]], dtype=np.float32), "F").save(tmp_path / "unit.tif")
    assert [load_image(str(tmp_path / "unit.tif")).image.getpixel((i, 0))[0] for i in range(3)] == [0, 128, 255]
    Image.fromarray(np.array([[0.0, 1000.0]], dtype=np.float32), "F").save(tmp_path / "hdr.tif")
    hdr = load_image(str(tmp_path / "hdr.tif"))
    assert hdr.image is None and "0..1000" in hdr.error and "[0, 1]" in hdr.error


@pytest.mark.parametrize("fmt", ["JPEG", "PNG"])
def test_exif_orientation_is_applied(tmp_path, fmt):
    stored = Image.new("RGB", (80, 40), (255, 0, 0))
    stored.paste((0, 0, 255), (40, 0, 80, 40))  # left half red, right half blue, as the sensor wrote it
    exif = Image.Exif()
    exif[0x0112] = 6  # "rotate 90 degrees clockwise to display"
    path = tmp_path / f"upright.{fmt.lower()}"
    stored.save(path, fmt, exif=exif.tobytes())
    shown = load_image(str(path)).image
    assert shown.size == (40, 80)
    top, bottom = shown.getpixel((20, 10)), shown.getpixel((20, 70))
    assert top[0] > 200 and top[2] < 60 and bottom[2] > 200 and bottom[0] < 60  # red above blue

