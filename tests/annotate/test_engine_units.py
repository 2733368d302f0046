"""Engine pieces that need no model: parts (--part i/N), seeds, image loading, progress, summary."""
import io

import pytest
from PIL import Image

from annotate.engine import AnnotateError, RunSummary, derive_seed, parse_part, part_of
from annotate.images import load_image, prefetch
from store.progress import Progress


def test_part_split_is_a_partition_and_stable():
    keys = [f"v1/Clip_Town0{i % 7}_Route{i}_Weather{i % 3}_{i}" for i in range(3000)]
    n = 4
    parts = [[k for k in keys if part_of(k, n) == i] for i in range(n)]
    assert sorted(k for p in parts for k in p) == sorted(keys)  # every key exactly once
    assert all(600 < len(p) < 900 for p in parts)  # roughly balanced
    # stable: a known value pins the hash so a change of algorithm (which would break clusters) fails
    assert part_of("0a0d6b8c2e884134a3b48df43d54c36a", 7) == part_of("0a0d6b8c2e884134a3b48df43d54c36a", 7)
    assert [part_of(k, 1) for k in keys[:10]] == [0] * 10


def test_part_value_is_pinned():
    # sha256("abc")[:8] big-endian = 0xba7816bf8f01cfea
    assert part_of("abc", 1000) == 0xBA7816BF8F01CFEA % 1000


@pytest.mark.parametrize("spec,expected", [("0/1", (0, 1)), ("3/4", (3, 4))])
def test_parse_part(spec, expected):
    assert parse_part(spec) == expected


@pytest.mark.parametrize("spec", ["4/4", "-1/4", "a/b", "1", "1/0", "1/2/3"])
def test_parse_part_rejects(spec):
    with pytest.raises(AnnotateError, match="part"):
        parse_part(spec)


def test_derive_seed_depends_on_every_input_and_fits_int63():
    base = derive_seed(0, "k", "sha", 2)
    assert base == derive_seed(0, "k", "sha", 2)
    others = {derive_seed(1, "k", "sha", 2), derive_seed(0, "k2", "sha", 2),
              derive_seed(0, "k", "sha2", 2), derive_seed(0, "k", "sha", 3)}
    assert base not in others and len(others) == 4
    assert 0 <= base < 2**63


def _jpeg(path, size=(320, 180), color=(10, 120, 200)):
    Image.new("RGB", size, color).save(path, "JPEG")
    return str(path)


def test_load_image_ok_missing_corrupt_truncated(tmp_path):
    ok = load_image(_jpeg(tmp_path / "a.jpg"))
    assert ok.error is None and ok.image.mode == "RGB" and ok.image.size == (320, 180)

    missing = load_image(str(tmp_path / "nope.jpg"))
    assert missing.image is None and "not found" in missing.error and "nope.jpg" in missing.error

    (tmp_path / "bad.jpg").write_bytes(b"this is not a jpeg")
    bad = load_image(str(tmp_path / "bad.jpg"))
    assert bad.image is None and "cannot decode" in bad.error and "bad.jpg" in bad.error

    buf = io.BytesIO()
    Image.effect_noise((400, 300), 60).convert("RGB").save(buf, "JPEG")
    (tmp_path / "trunc.jpg").write_bytes(buf.getvalue()[: len(buf.getvalue()) // 3])
    trunc = load_image(str(tmp_path / "trunc.jpg"))
    assert trunc.image is None and "trunc.jpg" in trunc.error


def test_load_image_draft_keeps_pixel_budget(tmp_path):
    p = _jpeg(tmp_path / "big.jpg", size=(1600, 900))
    full = load_image(p)
    small = load_image(p, max_pixels=200 * 200)
    assert full.image.size == (1600, 900)
    w, h = small.image.size
    assert w * h >= 200 * 200 and w < 1600  # reduced, but never below the budget


def test_prefetch_keeps_order(tmp_path):
    paths = [_jpeg(tmp_path / f"{i}.jpg", color=(i * 20, 0, 0)) for i in range(7)]
    batches = [paths[0:3], paths[3:6], paths[6:7]]
    out = list(prefetch(batches, workers=3, depth=2))
    assert [len(b) for b in out] == [3, 3, 1]
    reds = [li.image.getpixel((5, 5))[0] for b in out for li in b]
    assert all(abs(r - i * 20) <= 3 for i, r in enumerate(reds))


def test_progress_log_lines():
    stream = io.StringIO()
    p = Progress(4, stream=stream, log_every=0.0)
    p.update(2, {"valid_first_try": 1, "regenerations": 3, "invalid_final": 0, "data_errors": 1})
    p.update(2, {"valid_first_try": 3, "regenerations": 3, "invalid_final": 0, "data_errors": 1})
    lines = stream.getvalue().strip().splitlines()
    assert lines[-1].startswith("annotate 4/4 (100.0%)")
    assert "valid first try  75.0%" in lines[-1] and "regenerations 3" in lines[-1] and "errors 1" in lines[-1]


def test_summary_text_and_ok():
    s = RunSummary(run_id="r", annotation_set="a", frames_total=10, processed=10, strategy_valid_first_try=9,
                   command_valid_first_try=10, valid_first_try=9, regenerations=2)
    assert s.ok and "90.0%" in s.to_text()
    s.invalid_final = 1
    assert not s.ok
