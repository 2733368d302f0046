"""The reference's files: Parquet, with the rules, dataset and source options as JSON in the schema
metadata (``realad.reference``), or JSON lines, with that JSON as a first header line
``{"realad_reference": {...}}`` before the frame objects. :func:`load_reference` reads both back
into the same table (:data:`annotate.reference.rules.SCHEMA`), strictly: one line names the file,
line or column of anything else."""
from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pyarrow as pa

import schemas
from annotate.reference.rules import SCHEMA, ReferenceDataError
from annotate.sources.base import json_objects
from store.outputs import write_output

FORMAT = "realad-reference/1"
METADATA_KEY = b"realad.reference"
HEADER_KEY = "realad_reference"


def make_table(rows: list[dict[str, Any]], info: dict[str, Any]) -> pa.Table:
    """Rows of :data:`SCHEMA` as a reference table carrying ``info`` (what :func:`reference_info` reads)."""
    table = pa.Table.from_pylist(rows, schema=SCHEMA) if rows else SCHEMA.empty_table()
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(info).encode()})


def reference_info(table: pa.Table) -> dict[str, Any]:
    """What a reference table records about itself (format, dataset, rules, source options, problems)."""
    meta = table.schema.metadata or {}
    if METADATA_KEY not in meta:
        return {}
    return json.loads(meta[METADATA_KEY])


def jsonl_lines(table: pa.Table) -> Iterable[str]:
    """The JSON-lines form: a header line with :func:`reference_info`, then one object per frame."""
    yield json.dumps({HEADER_KEY: reference_info(table)})
    for row in table.to_pylist():
        yield json.dumps(row)


def write_reference(table: pa.Table, path: str | os.PathLike) -> Path:
    """Write ``table`` to ``path`` (``.parquet`` or ``.jsonl``) by :func:`store.outputs.write_output`:
    atomically onto a regular or new file, through a FIFO or device, never inside a store."""
    import pyarrow.parquet as pq

    path = Path(path)
    kind = file_kind(path)

    def fill(fh) -> None:
        if kind == "parquet":
            pq.write_table(table, fh)
        else:
            for line in jsonl_lines(table):
                fh.write((line + "\n").encode("utf-8"))

    write_output(path, fill, "--out")
    return path


def load_reference(path: str | os.PathLike) -> pa.Table:
    """A reference written by :func:`write_reference` / ``realad reference --out`` (or its stdout saved).

    Returns the table in :data:`SCHEMA` with its metadata; :class:`ReferenceDataError` names the file and
    line (or column) when it is not a reference.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    if not path.is_file():
        raise ReferenceDataError(f"{path}: no such reference file")
    kind = file_kind(path)
    if kind == "parquet":
        try:
            table = pq.read_table(path)
        except (OSError, pa.ArrowException) as exc:
            raise ReferenceDataError(f"{path}: not a readable Parquet file ({exc})") from None
        missing = [n for n in ("key", "dataset", *schemas.CATEGORIES) if n not in table.column_names]
        if missing:
            raise ReferenceDataError(f"{path}: not a reference (no column {', '.join(missing)})")
        info = reference_info(table)
        table = table.select([n for n in SCHEMA.names if n in table.column_names])
        try:
            table = table.cast(pa.schema([SCHEMA.field(n) for n in table.column_names]))
        except (pa.ArrowException, ValueError) as exc:
            raise ReferenceDataError(f"{path}: columns of unexpected types ({exc})") from None
    else:
        info, rows = {}, []

        with open(path, encoding="utf-8") as f:
            for n, obj in json_objects(f, path, ReferenceDataError):
                if HEADER_KEY in obj and "key" not in obj:
                    info = obj[HEADER_KEY] if isinstance(obj[HEADER_KEY], dict) else {}
                    continue
                if not isinstance(obj.get("key"), str) or not isinstance(obj.get("dataset"), str):
                    raise ReferenceDataError(f"{path}: line {n}: a frame needs string 'key' and 'dataset' fields")
                rows.append({name: obj.get(name) for name in SCHEMA.names})
        try:
            table = pa.Table.from_pylist(rows, schema=SCHEMA) if rows else SCHEMA.empty_table()
        except (pa.ArrowException, TypeError, ValueError) as exc:
            raise ReferenceDataError(f"{path}: values of unexpected types ({exc})") from None
    for cat in schemas.CATEGORIES:
        if cat not in table.column_names:
            continue
        bad = set(v for v in table.column(cat).to_pylist() if v is not None) - set(schemas.OPTIONS[cat])
        if bad:
            raise ReferenceDataError(f"{path}: column {cat} holds non-canonical option(s) {', '.join(sorted(bad))}")
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(info).encode()})


def file_kind(path: Path) -> str:
    """``parquet`` or ``jsonl``, by the name of a reference file; ReferenceDataError for any other name."""
    name = path.name.lower()
    if name.endswith(".parquet"):
        return "parquet"
    if name.endswith(".jsonl") or name.endswith(".json"):
        return "jsonl"
    raise ReferenceDataError(f"{path}: a reference file must end in .parquet or .jsonl")


def summary_counts(table: pa.Table) -> dict[str, dict[str, int]]:
    """Per category, frames per option (``null`` for frames the data cannot decide)."""
    out = {}
    for cat in schemas.CATEGORIES:
        values = table.column(cat).to_pylist()
        out[cat] = {opt: values.count(opt) for opt in schemas.OPTIONS[cat]} | {"null": values.count(None)}
    return out


__all__ = ["FORMAT", "HEADER_KEY", "METADATA_KEY", "file_kind", "jsonl_lines", "load_reference", "make_table",
           "reference_info", "summary_counts", "write_reference"]
