"""The review file: what ``realad report --review N``'s page downloads, and its strict reader.

One JSON object (UTF-8), version-tagged like the store's manifests::

    {"format": "realad-reviews", "version": 1,
     "reviewer": "ana",                              # who judged (not empty)
     "saved_at": "2026-12-18T10:02:03.000Z",         # when the page wrote the file
     "page": {"id": "...", "written_at": "...", "seed": 0, "sample": 12},   # the review page
     "store": {"id": "...", "created_at": "...", "encoder_id": "...", "embedding_dim": 384, "path": "..."},
     "verdicts": [
       {"key": "...", "annotation_set": "...", "field": "direction",       # direction | lane | speed |
        "verdict": "wrong",                                                #   emergency | strategy
        "corrected": "LEFT_TURN",   # the option it should be: only with "wrong", never for strategy
        "note": "",                 # free text, kept as text
        "time": "2026-12-18T10:01:59.000Z",
        "annotation": "CONTINUE_STRAIGHT"}]}   # the answer the reviewer saw (null: it was invalid)

``store`` is :func:`store.reviews.store_identity` of the store the page was made from (``path`` is
where it was then, for the reader's eyes only: a moved store keeps its identity). The reader
refuses, each in one line that names the file and what is wrong: a file that is empty, not UTF-8,
not JSON, cut short (a download that stopped), another kind of JSON (a foreign file), a newer
version, a field missing or of the wrong type, an unknown verdict, field or option, a correction
with a verdict other than ``wrong``, a repeated (key, set, field), a time without a time zone.
:func:`check_against_store` then refuses a file of another store, or naming a set or a key the
store does not hold.
"""
from __future__ import annotations

import datetime as dt
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pyarrow as pa

from schemas import OPTIONS
from schemas.errors import RealadError
from store import Store
from store.reviews import FIELDS, REVIEW_SCHEMA, VERDICTS, store_identity

FORMAT = "realad-reviews"
VERSION = 1
#: A review file is a few hundred kB; anything far larger is not one.
MAX_BYTES = 64 * 1024 * 1024
_TOP = {"format": str, "version": int, "reviewer": str, "saved_at": str, "page": dict, "store": dict, "verdicts": list}
_VERDICT = {"key": str, "annotation_set": str, "field": str, "verdict": str, "corrected": (str, type(None)),
            "note": str, "time": str, "annotation": (str, type(None))}
_STORE = {"id": str, "created_at": str, "encoder_id": str, "embedding_dim": int}


class ReviewFileError(RealadError, ValueError):
    """A review file cannot be used: the message names the file and what is wrong, in one line."""


@dataclass(frozen=True)
class Verdict:
    """One reviewer's judgment of one field of one frame of one annotation set."""

    key: str
    annotation_set: str
    field: str
    verdict: str
    corrected: str | None
    note: str
    time: dt.datetime
    annotation: str | None


@dataclass
class ReviewFile:
    """A review file as read (checked in itself; :func:`check_against_store` checks it against a store)."""

    path: Path
    sha256: str
    reviewer: str
    saved_at: dt.datetime
    page: dict[str, Any]
    store: dict[str, Any]
    verdicts: list[Verdict] = field(default_factory=list)


def _type_name(t: Any) -> str:
    names = {str: "a string", int: "an integer", dict: "an object", list: "a list", type(None): "null"}
    return " or ".join(names[x] for x in t) if isinstance(t, tuple) else names[t]


def _typed(obj: dict[str, Any], spec: dict[str, Any], fail: Any, what: str, *, extra: bool = False) -> None:
    for name, t in spec.items():
        if name not in obj:
            fail(f"{what} has no {name!r}")
        value = obj[name]
        if isinstance(value, bool) or not isinstance(value, t):
            fail(f"{what}: {name!r} must be {_type_name(t)}, got {json.dumps(value)[:60]}")
    unknown = sorted(set(obj) - set(spec))
    if unknown and not extra:
        fail(f"{what} has unexpected field(s) {', '.join(map(repr, unknown))}")


def _time(text: str, fail: Any, what: str) -> dt.datetime:
    try:
        t = dt.datetime.fromisoformat(text[:-1] + "+00:00" if text.endswith("Z") else text)
    except ValueError:
        fail(f"{what}: {text!r} is not an ISO 8601 time")
    if t.tzinfo is None:
        fail(f"{what}: {text!r} has no time zone (the page writes UTC, ending in Z)")
    return t.astimezone(dt.timezone.utc)


def _decode(path: Path) -> tuple[Any, bytes]:
    def fail(why: str) -> None:
        raise ReviewFileError(f"{path}: {why}")

    try:
        size = path.stat().st_size
        if not path.is_file():
            fail("not a file")
        if size > MAX_BYTES:
            fail(f"{size / 1e6:.0f} MB, far more than a review file holds: not a review file")
        raw = path.read_bytes()
    except OSError as exc:
        raise ReviewFileError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    if not raw.strip():
        fail("empty: the download wrote nothing; download the reviews again")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        fail(f"not a text file (byte {exc.start} is not UTF-8): not a review file")
    try:
        return json.loads(text), raw
    except json.JSONDecodeError as exc:
        rest = text[exc.pos:].strip()
        if (exc.pos >= len(text.rstrip()) or exc.msg.startswith("Unterminated string")
                or any(word.startswith(rest) for word in ("true", "false", "null"))):
            fail(f"cut short after {len(raw)} bytes (the JSON stops before it is complete): download the "
                 "reviews again from the page, which keeps them")
        fail(f"not JSON (line {exc.lineno}, column {exc.colno}: {exc.msg}): not a review file")


def read_review_file(path: str | os.PathLike) -> ReviewFile:
    """Read and check one review file; :class:`ReviewFileError` in one line when it is not a good one."""
    path = Path(path)

    def fail(why: str) -> None:
        raise ReviewFileError(f"{path}: {why}")

    data, raw = _decode(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        got = (f"\"format\": {json.dumps(data.get('format'))[:40]}" if isinstance(data, dict) and "format" in data
               else f"a JSON {type(data).__name__ if not isinstance(data, dict) else 'object'} without it")
        fail(f"not a realad review file (no \"format\": \"{FORMAT}\"; {got.replace('dict', 'object')})")
    version = data.get("version")
    if isinstance(version, int) and not isinstance(version, bool) and version > VERSION:
        fail(f"review file version {version}, newer than this reader's {VERSION}: upgrade realad-annotate to read it")
    _typed(data, _TOP, fail, "the file")
    if version < 1:
        fail(f"review file version {version} is not one this reader knows (1 to {VERSION})")
    reviewer = data["reviewer"].strip()
    if not reviewer:
        fail("the reviewer's name is empty: type it in the page and download again")
    _typed(data["store"], _STORE, fail, "its \"store\"", extra=True)
    saved_at = _time(data["saved_at"], fail, "saved_at")
    verdicts, seen = [], {}
    for i, v in enumerate(data["verdicts"], 1):
        if not isinstance(v, dict):
            fail(f"verdict {i} is not an object")
        what = f"verdict {i}"
        _typed(v, _VERDICT, fail, what)
        what = f"verdict {i} (key {v['key']!r}, {v['field']})"
        if v["field"] not in FIELDS:
            fail(f"{what}: field {v['field']!r} is not one of {', '.join(FIELDS)}")
        if v["verdict"] not in VERDICTS:
            fail(f"{what}: verdict {v['verdict']!r} is not one of {', '.join(VERDICTS)}")
        if v["corrected"] is not None:
            if v["verdict"] != "wrong":
                fail(f"{what}: a corrected option ({v['corrected']!r}) goes only with the verdict 'wrong', "
                     f"not {v['verdict']!r}")
            options = OPTIONS.get(v["field"], ())
            if v["corrected"] not in options:
                fail(f"{what}: corrected option {v['corrected']!r} is not one of "
                     + (", ".join(options) if options else "anything: a strategy has no options (say it in the note)"))
        ident = (v["key"], v["annotation_set"], v["field"])
        if ident in seen:
            fail(f"{what} repeats verdict {seen[ident]} (same key, set and field)")
        seen[ident] = i
        verdicts.append(Verdict(v["key"], v["annotation_set"], v["field"], v["verdict"], v["corrected"], v["note"],
                                _time(v["time"], fail, f"{what}: time"), v["annotation"]))
    sha = hashlib.sha256(raw).hexdigest()
    return ReviewFile(path, sha, reviewer, saved_at, dict(data["page"]), dict(data["store"]), verdicts)


def check_against_store(rf: ReviewFile, st: Store) -> None:
    """Refuse (one line naming the file and the mismatch) a file of another store, or whose verdicts
    name an annotation set or a key this store does not hold."""
    mine = store_identity(st.root)
    theirs = rf.store
    if theirs.get("id") != mine["id"]:
        differ = [f"{k} {theirs.get(k)!r} vs {mine[k]!r}" for k in ("created_at", "encoder_id", "embedding_dim")
                  if theirs.get(k) != mine[k]]
        raise ReviewFileError(f"{rf.path}: reviews of another store (store id {theirs.get('id')}, made from "
                              f"{theirs.get('path', '?')}) than {st.root} (store id {mine['id']}): "
                              + ("; ".join(differ) or "ids differ"))
    sets = {s["id"] for s in st.annotation_sets()}
    foreign = sorted({v.annotation_set for v in rf.verdicts} - sets)
    if foreign:
        raise ReviewFileError(f"{rf.path}: verdicts on annotation set(s) {', '.join(foreign)}, which store {st.root} "
                              f"does not hold (its sets: {', '.join(sorted(sets)) or 'none'})")
    pairs = sorted({(v.annotation_set, v.key) for v in rf.verdicts})
    if not pairs:
        return
    found = st.sql("SELECT annotation_set::VARCHAR AS s, key FROM annotations WHERE key IN (SELECT unnest($k))",
                   {"k": sorted({k for _, k in pairs})}).to_pylist()
    held = {(r["s"], r["key"]) for r in found}
    absent = [p for p in pairs if p not in held]
    if absent:
        sid, key = absent[0]
        raise ReviewFileError(f"{rf.path}: {len(absent)} reviewed frame(s) are not in store {st.root}, e.g. key "
                              f"{key!r} of annotation set {sid}")


def verdict_table(rf: ReviewFile) -> pa.Table:
    """The file's verdicts as :data:`store.reviews.REVIEW_SCHEMA` rows (what ``add_reviews`` keeps)."""
    rows = [{"reviewer": rf.reviewer, "annotation_set": v.annotation_set, "key": v.key, "field": v.field,
             "verdict": v.verdict, "corrected": v.corrected, "note": v.note, "time": v.time,
             "annotation": v.annotation, "source_file": rf.path.name, "source_sha256": rf.sha256}
            for v in rf.verdicts]
    return pa.Table.from_pylist(rows, schema=REVIEW_SCHEMA)


def read_reviews(paths: list[str | os.PathLike], st: Store) -> list[ReviewFile]:
    """Every file read and checked against ``st`` (the first bad one refuses all: nothing half-applied)."""
    files = [read_review_file(p) for p in paths]
    for rf in files:
        check_against_store(rf, st)
    return files
