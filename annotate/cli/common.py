"""What every ``realad`` command module shares: the common options, opening a store for a command,
table / CSV formatting, writing a command's output, and the one error policy (:func:`cli_errors`).

Each command module (:mod:`annotate.cli.annotate`, :mod:`annotate.cli.store`, ...) imports its
shared pieces from here and from nowhere else, so no command module imports another.
"""
from __future__ import annotations

import contextlib
import csv
import io
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import typer

from annotate import reference as ref_module
from annotate.sources import SOURCES
from schemas.errors import RealadError
from store.jsonout import dumps, to_plain
from store.outputs import write_output_text
from store.reader import Store, open_store

# -- errors ---------------------------------------------------------------------------------------


class UsageError(RealadError, ValueError):
    """Flags that do not go together, or a value no check accepts (``--format xml``, ``--frames 0``)."""


@contextlib.contextmanager
def cli_errors() -> Iterator[None]:
    """The error policy of every ``realad`` command: a refusal of ours (:class:`RealadError`) is one line
    ``error: ...`` on stderr and exit code 2; anything else is a bug and keeps its traceback (exit 1)."""
    try:
        yield
    except RealadError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None


# -- options shared by several commands -----------------------------------------------------------

SKIP_BAD = typer.Option(False, "--skip-bad", help="Leave out unreadable or foreign shards (each is reported on stderr).")

# The source flags, declared once: `realad frames`, `realad annotate`, `realad reference`, `realad eval` and
# `realad report` take the same ones.
SOURCE_OPTION = typer.Option(..., "--source", "-s", help=f"One of: {', '.join(SOURCES)}.")
VERSION_OPTION = typer.Option(None, "--version", help="nuscenes: table folder, e.g. v1.0-trainval (default v1.0-mini).")
SPLIT_OPTION = typer.Option(None, "--split", help="nuscenes: official split name (train, val, mini_train, ...), a file "
                            "with one scene name per line, or a comma-separated list of scene names.")
READ_ANNO_OPTION = typer.Option(False, "--read-anno", help="bench2drive: add speed, commands, ... from each frame's "
                                "gzip JSON to meta (slower).")


def options_from_flags(version: str | None, split: str | None, read_anno: bool) -> dict[str, Any]:
    """The keyword options of ``open_source`` that the flags above set (unset flags are left out)."""
    given = (("version", version), ("split", split), ("read_anno", read_anno or None))
    return {k: v for k, v in given if v is not None}


def reference_table(reference: str | None, root: str | None, source: str | None, version: str | None,
                    split: str | None) -> tuple[pa.Table, dict]:
    """The reference of ``realad eval`` and ``realad report`` (``--reference FILE`` or ``--reference-root ROOT
    --source S``): its table and what describes it in the report (where it came from, its rules)."""
    if reference is not None:
        if root is not None or source is not None or version is not None or split is not None:
            raise UsageError("--reference FILE takes no --reference-root / --source / --version / --split "
                             "(they say how to compute a reference, the file already is one)")
        table = ref_module.load_reference(reference)
        where = {"path": str(Path(reference).resolve())}
    else:
        if source not in ref_module.DATASETS:
            raise UsageError(f"--reference-root needs --source {' or '.join(ref_module.DATASETS)}"
                             + (f", not {source!r}" if source else ""))
        table = ref_module.compute_reference(root, source, **options_from_flags(version, split, False))
        where = {"root": str(Path(root).resolve())}
    info = ref_module.reference_info(table)
    problems = info.get("problems") or []
    if problems:  # what the dataset reader skipped; `realad reference` lists every one
        typer.echo(f"note: the reference skipped {len(problems)} record(s) of the dataset, e.g. {problems[0]}", err=True)
    # a file keeps the dataset root it was computed from: grounding reads the boxes there when it is here
    recorded = {k: info[k] for k in ("root", "source_options", "rules") if k in info}
    return table, {**recorded, **where, "problems": len(problems)}


# -- stores, tables, output -----------------------------------------------------------------------


def open_for_command(path: str, skip_bad: bool, **options: Any) -> Store:
    """``open_store`` for a command: each shard left out by ``skip_bad`` is a warning on stderr."""
    store = open_store(path, skip_bad=skip_bad, **options)
    for item in store.skipped:
        typer.echo(f"warning: skipped {item}", err=True)
    return store


#: A value as JSON-able Python, for every DuckDB type (``store.jsonout``: NaN/inf as null, ...).
plain = to_plain


def cell(value: Any, width: int = 48) -> str:
    """A value shortened for an aligned text table (long vectors show their head and length)."""
    if isinstance(value, list) and len(value) > 6:
        head = ", ".join(f"{v:.3g}" if isinstance(v, float) else str(v) for v in value[:3])
        text = f"[{head}, ... ({len(value)})]"
    elif isinstance(value, float):
        text = f"{value:.6g}"
    else:
        text = "" if value is None else str(plain(value))
    text = text.replace("\n", "\\n")
    return text if len(text) <= width else text[: width - 3] + "..."


def format_table(table: pa.Table) -> str:
    """An aligned text table of ``table`` with a closing ``(N rows)`` line."""
    rows = table.to_pylist()
    names = table.column_names
    cells = [[cell(r[n]) for n in names] for r in rows]
    widths = [max([len(n)] + [len(c[i]) for c in cells]) for i, n in enumerate(names)]
    lines = ["  ".join(n.ljust(w) for n, w in zip(names, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(c.ljust(w) for c, w in zip(row, widths)) for row in cells]
    lines.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(lines)


def format_csv(table: pa.Table) -> str:
    """``table`` as CSV: a header line, then one line per row."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")  # shell-friendly: `... --format csv | tail -1` has no \r
    writer.writerow(table.column_names)
    for r in table.to_pylist():
        writer.writerow([csv_value(v) for v in r.values()])
    return buf.getvalue()


def csv_value(v: Any) -> Any:
    """A CSV cell: nested values as strict JSON, scalars as text (a float keeps nan / inf)."""
    if isinstance(v, float):
        return v
    v = plain(v)
    return dumps(v) if isinstance(v, (list, dict)) else ("" if v is None else v)


def emit(text: str, out: str | None, stores: Sequence[str] = ()) -> None:
    """``text`` to the file ``out`` (``store.outputs``: never inside a store, ``-`` is stdout,
    special files written through), or to stdout."""
    if out:
        write_output_text(out, text, "--out", stores)
    else:
        typer.echo(text, nl=not text.endswith("\n"))
