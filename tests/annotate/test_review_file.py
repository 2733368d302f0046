"""The review file's strict reader: a good file reads; malformed, truncated and foreign files, and files
of another store, set or key, are refused in one line naming the file and what is wrong."""
from __future__ import annotations

import json
import shutil

import pytest
from review_rows import KEYS, SID_A, SID_B, answer, build_store, other, review_doc, verdict, write_review

from annotate.review import ReviewFileError, check_against_store, read_review_file, read_reviews
from store import open_store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return build_store(tmp_path_factory.mktemp("review-file") / "store")


@pytest.fixture()
def good(store, tmp_path):
    return review_doc(store, "ana", [verdict(KEYS[0], "direction", "right"),
                                     verdict(KEYS[0], "speed", "wrong", corrected=other("speed", answer(KEYS[0], "speed")),
                                             note="<script>alert(1)</script>"),
                                     verdict(KEYS[1], "strategy", "unsure")])


def _one_line(exc: pytest.ExceptionInfo, path, *words: str) -> str:
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"{path}: "), msg
    for w in words:
        assert w in msg, msg
    return msg


def test_a_good_file_reads_with_every_verdict(store, good, tmp_path):
    path = tmp_path / "r.json"
    path.write_text(json.dumps(good))
    rf = read_review_file(path)
    assert rf.reviewer == "ana" and len(rf.verdicts) == 3
    v = rf.verdicts[1]
    assert (v.key, v.field, v.verdict, v.note) == (KEYS[0], "speed", "wrong", "<script>alert(1)</script>")
    assert v.time.tzinfo is not None and v.time.isoformat() == "2026-12-18T10:00:00+00:00"
    with open_store(store) as st:
        check_against_store(rf, st)
        assert len(read_reviews([path], st)) == 1


def _mutations():
    def drop(key):
        return lambda d: d.pop(key)

    def set_(key, value):
        return lambda d: d.__setitem__(key, value)

    def verdict_(i, key, value):
        return lambda d: d["verdicts"][i].__setitem__(key, value)

    def repeat(d):
        d["verdicts"].append(dict(d["verdicts"][0]))

    return [
        (set_("format", "something-else"), ["not a realad review file", "something-else"]),
        (set_("version", 2), ["version 2", "upgrade"]),
        (set_("version", "1"), ["'version' must be an integer"]),
        (drop("reviewer"), ["has no 'reviewer'"]),
        (set_("reviewer", "  "), ["reviewer's name is empty"]),
        (set_("verdicts", {}), ["'verdicts' must be a list"]),
        (set_("extra", 1), ["unexpected field(s) 'extra'"]),
        (verdict_(0, "verdict", "maybe"), ["verdict 1", "'maybe' is not one of right, wrong, unsure"]),
        (verdict_(0, "field", "colour"), ["verdict 1", "field 'colour' is not one of"]),
        (verdict_(0, "corrected", "LEFT_TURN"), ["verdict 1", "goes only with the verdict 'wrong'"]),
        (verdict_(1, "corrected", "FLY"), ["verdict 2", "'FLY' is not one of ACCELERATE"]),
        (verdict_(2, "verdict", "wrong"), []),  # a strategy judged wrong, no correction: fine
        (verdict_(2, "time", "2026-12-18T10:00:00"), ["verdict 3", "no time zone"]),
        (verdict_(2, "time", "yesterday"), ["verdict 3", "not an ISO 8601 time"]),
        (verdict_(0, "note", None), ["verdict 1", "'note' must be a string"]),
        (repeat, ["verdict 4", "repeats verdict 1"]),
    ]


@pytest.mark.parametrize("mutate, words", _mutations())
def test_a_malformed_file_is_one_line_naming_what_is_wrong(good, tmp_path, mutate, words):
    mutate(good)
    path = tmp_path / "r.json"
    path.write_text(json.dumps(good))
    if not words:
        read_review_file(path)
        return
    with pytest.raises(ReviewFileError) as exc:
        read_review_file(path)
    _one_line(exc, path, *words)


@pytest.mark.parametrize("fraction", [0.0, 0.3, 0.5, 0.7, 0.97, 1.0])
def test_a_truncated_download_is_named_as_such(good, tmp_path, fraction):
    text = json.dumps(good, indent=1)
    n = min(len(text) - 1, max(1, int(len(text) * fraction)))  # from the first character to all but the last
    path = tmp_path / "r.json"
    path.write_text(text[:n])
    with pytest.raises(ReviewFileError) as exc:
        read_review_file(path)
    _one_line(exc, path, "cut short", "download the reviews again")


@pytest.mark.parametrize("content, words", [
    (b"", ["empty"]),
    (b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR", ["not a text file", "not UTF-8"]),
    (b"key,field,verdict\nframe-000,direction,right\n", ["not JSON", "line 1"]),
    (b'[{"key": "frame-000"}]', ["not a realad review file", "a JSON list"]),
    (json.dumps({"format": "realad-store", "manifest_version": 1}).encode(), ["not a realad review file",
                                                                              '"format": "realad-store"']),
])
def test_a_foreign_file_is_one_line(tmp_path, content, words):
    path = tmp_path / "foreign.json"
    path.write_bytes(content)
    with pytest.raises(ReviewFileError) as exc:
        read_review_file(path)
    _one_line(exc, path, *words)


def test_a_missing_file_is_one_line(tmp_path):
    with pytest.raises(ReviewFileError) as exc:
        read_review_file(tmp_path / "nope.json")
    _one_line(exc, tmp_path / "nope.json", "cannot be read")


def test_reviews_of_another_store_are_refused_naming_both(store, tmp_path):
    other = build_store(tmp_path / "other")  # same rows, another store (created later)
    path = write_review(tmp_path / "r.json", other, "ana", [verdict(KEYS[0], "direction", "right")])
    rf = read_review_file(path)
    with open_store(store) as st, pytest.raises(ReviewFileError) as exc:
        check_against_store(rf, st)
    _one_line(exc, path, "another store", str(other), str(store), "created_at")


def test_a_copied_store_keeps_its_identity(store, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(store, copy)
    path = write_review(tmp_path / "r.json", store, "ana", [verdict(KEYS[0], "direction", "right")])
    with open_store(copy) as st:
        check_against_store(read_review_file(path), st)


def test_an_unknown_set_or_key_is_refused_naming_it(store, tmp_path):
    bad_set = "f" * 12
    path = write_review(tmp_path / "s.json", store, "ana", [verdict(KEYS[0], "direction", "right", sid=bad_set)])
    with open_store(store) as st, pytest.raises(ReviewFileError) as exc:
        check_against_store(read_review_file(path), st)
    _one_line(exc, path, bad_set, "does not hold", SID_A, SID_B)
    # set B holds only the first 24 keys
    path = write_review(tmp_path / "k.json", store, "ana", [verdict(KEYS[30], "direction", "right", sid=SID_B,
                                                                    salt="b")])
    with open_store(store) as st, pytest.raises(ReviewFileError) as exc:
        check_against_store(read_review_file(path), st)
    _one_line(exc, path, "not in store", repr(KEYS[30]), SID_B)
