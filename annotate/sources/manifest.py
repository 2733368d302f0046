"""``manifest`` source: an explicit list of frames in a CSV, JSON-lines or Parquet file.

Required columns ``key`` and ``image_path``; a relative ``image_path`` is resolved against the folder of
the manifest. Every other column goes to ``meta``. CSV and JSON lines are read as UTF-8 (a byte-order mark,
as spreadsheets write, is accepted); a CSV row with more or fewer fields than its header is an error. The whole manifest is read and checked when the source
is opened, so a missing column or a duplicate key fails before any frame is annotated.
"""
from __future__ import annotations

import codecs
import csv
import os
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import schemas
from annotate.sources.base import Frame, Source, SourceError, json_objects

REQUIRED = ("key", "image_path")
FORMATS = {".csv": "csv", ".jsonl": "jsonl", ".ndjson": "jsonl", ".json": "jsonl", ".parquet": "parquet",
           ".pq": "parquet"}


class ManifestSource(Source):
    """Frames listed in the manifest file ``root``, in file order (see the module docstring)."""

    name = "manifest"

    def __init__(self, root: str | os.PathLike) -> None:
        super().__init__(root)
        if not self.root.is_file():
            raise SourceError(f"{self.root}: manifest file not found")
        fmt = FORMATS.get(self.root.suffix.lower())
        if fmt is None:
            raise SourceError(f"{self.root}: unknown manifest format {self.root.suffix!r}; "
                              f"use one of {', '.join(sorted(FORMATS))}")
        rows, columns = {"csv": _read_csv, "jsonl": _read_jsonl, "parquet": _read_parquet}[fmt](self.root)
        missing = [c for c in REQUIRED if c not in columns]
        if missing:
            raise SourceError(f"{self.root}: manifest lacks column(s) {', '.join(missing)} "
                              f"(has: {', '.join(columns) or 'none'})")
        self.rows = [_check_row(self.root, where, row) for where, row in rows]
        duplicates = [k for k, n in Counter(r["key"] for r in self.rows).items() if n > 1]
        if duplicates:
            shown = ", ".join(repr(k) for k in duplicates[:10])
            more = f" and {len(duplicates) - 10} more" if len(duplicates) > 10 else ""
            raise SourceError(f"{self.root}: duplicate keys {shown}{more}")

    def _iter_frames(self) -> Iterator[Frame]:
        base = str(self.root.parent)  # os.path.join, not pathlib: a 2M-row manifest lists in seconds
        for row in self.rows:
            meta = {k: v for k, v in row.items() if k not in REQUIRED}
            yield self._frame(row["key"], os.path.join(base, row["image_path"]), meta)


def _check_row(path: os.PathLike, where: str, row: dict[str, Any]) -> dict[str, Any]:
    """A row whose key and image_path are non-empty strings of valid Unicode (integer keys are accepted as
    their text); ``where`` names the row in an error (``row 2``; in a JSON-lines file its line, ``line 3``).
    A lone surrogate (JSON's ``"\\ud800"``) is refused here (:func:`schemas.unicode_problem`)."""
    for column in REQUIRED:
        value = row.get(column)
        if isinstance(value, int) and not isinstance(value, bool) and column == "key":
            row[column] = value = str(value)
        if not isinstance(value, str) or not value:
            raise SourceError(f"{path}: {where}: {column} must be a non-empty string, got {value!r}")
        bad = schemas.unicode_problem(value)
        if bad:
            raise SourceError(f"{path}: {where}: {column} is {bad}")
    return row


def _numbered(rows: list[dict[str, Any]]) -> list[tuple[str, dict[str, Any]]]:
    return [(f"row {number}", row) for number, row in enumerate(rows, start=1)]


def _read_csv(path: os.PathLike) -> tuple[list[tuple[str, dict[str, Any]]], list[str]]:
    """Rows of a UTF-8 CSV (with or without the byte-order mark spreadsheets write); a row whose number of
    fields differs from the header's is an error naming its line (its columns would be shifted)."""
    with _text(path) as f:
        reader = csv.DictReader(f)
        columns = list(reader.fieldnames or [])
        rows = []
        for row in reader:
            extra = row.pop(None, None)  # DictReader's restkey for fields beyond the header
            if extra is not None or None in row.values():
                found = sum(v is not None for v in row.values()) + len(extra or ())
                raise SourceError(f"{path}: line {reader.line_num}: {found} field(s), the header has "
                                  f"{len(columns)} (a value with an unquoted comma?)")
            rows.append(row)
        return _numbered(rows), columns


def _read_jsonl(path: os.PathLike) -> tuple[list[tuple[str, dict[str, Any]]], list[str]]:
    rows: list[tuple[str, dict[str, Any]]] = []
    columns: dict[str, None] = {}
    with _text(path) as f:
        for line_no, row in json_objects(f, path, SourceError):
            rows.append((f"line {line_no}", row))
            columns.update(dict.fromkeys(row))
    # Columns are the union over rows; a row that lacks a required one is named by _check_row.
    return rows, list(columns)


def _read_parquet(path: os.PathLike) -> tuple[list[tuple[str, dict[str, Any]]], list[str]]:
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for a corrupt or non-Parquet file
        raise SourceError(f"{path}: cannot read Parquet ({exc})") from None
    return _numbered(table.to_pylist()), table.column_names


@contextmanager
def _text(path: os.PathLike) -> Iterator[Any]:
    """A manifest opened as UTF-8 text (a leading byte-order mark is dropped); bytes that are not UTF-8
    give one SourceError naming the file, the line and the byte."""
    with open(path, newline="", encoding="utf-8-sig") as f:
        try:
            yield f
        except UnicodeDecodeError:
            pass
        else:
            return
    raw = Path(path).read_bytes()
    try:
        raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        start = exc.start + (len(codecs.BOM_UTF8) if raw.startswith(codecs.BOM_UTF8) else 0)
        line = raw.count(b"\n", 0, start) + 1
        raise SourceError(f"{path}: not UTF-8 text: byte 0x{raw[start:start + 1].hex()} at offset {start} "
                          f"(line {line}) is {exc.reason}; save the manifest as UTF-8") from None
    raise SourceError(f"{path}: not UTF-8 text; save the manifest as UTF-8")
