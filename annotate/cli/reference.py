"""``realad reference``: the commands each frame's recorded ego motion implies (:mod:`annotate.reference`)."""
from __future__ import annotations

import dataclasses
import json
import os
import sys
from pathlib import Path

import typer

from annotate import reference as ref
from annotate.cli.common import SPLIT_OPTION, VERSION_OPTION, cli_errors, options_from_flags
from store.outputs import check_output

#: Problems printed on stderr; the output's header / metadata lists them all.
SHOWN_PROBLEMS = 10


def register(app: typer.Typer) -> None:
    """Add ``realad reference`` to the ``realad`` app."""

    @app.command("reference")
    def reference_cmd(
        root: str = typer.Argument(..., help="Dataset root (nuScenes root holding v1.0-*/, or Bench2Drive root holding v1/)."),
        source: str = typer.Option(..., "--source", "-s", help="nuscenes | bench2drive."),
        version: str | None = VERSION_OPTION,
        split: str | None = SPLIT_OPTION,
        out: str | None = typer.Option(None, "--out", help="Write FILE.parquet or FILE.jsonl instead of printing "
                                          "JSON lines."),
        set_constant: list[str] = typer.Option([], "--set-constant", help="NAME=VALUE: override a rule's constant "
                                               "(repeatable; `--constants` lists them)."),
        constants: bool = typer.Option(False, "--constants", help="Print the rules' constants with their values "
                                       "and exit."),
    ) -> None:
        """One JSON object per frame: key, dataset, direction, lane, speed, emergency (canonical options or
        null where the data cannot say) and the measured quantities the rules used.

        The first line is a header ``{"realad_reference": {...}}`` with the rules' constants, the source
        and its options. Problems (samples without LIDAR_TOP, ...) go to stderr. Exit status 2 when the
        source cannot be read or an option is refused, 1 when the dataset has no frame.
        """
        with cli_errors():
            rules = ref.Rules.with_overrides(set_constant)
            if constants:
                docs = _constant_docs(ref.Rules)
                for f in dataclasses.fields(rules):
                    typer.echo(f"{f.name} = {getattr(rules, f.name)}    # {docs.get(f.name, '')}")
                return
            if out is not None:
                _check_out(Path(out), ref)
            table = ref.compute_reference(root, source, rules, **options_from_flags(version, split, False))
        info = ref.reference_info(table)
        problems = info.get("problems", [])
        for problem in problems[:SHOWN_PROBLEMS]:
            typer.echo(f"problem: {problem}", err=True)
        if len(problems) > SHOWN_PROBLEMS:
            typer.echo(f"... and {len(problems) - SHOWN_PROBLEMS} more problem(s), all listed in the output's "
                       f"header / metadata (`problems`)", err=True)
        if out is None:
            try:
                for line in ref.jsonl_lines(table):
                    typer.echo(line)
            except BrokenPipeError:  # `realad reference ... | head`
                os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
                return
        else:
            with cli_errors():
                ref.write_reference(table, out)
            typer.echo(f"{table.num_rows} frames -> {out}", err=True)
        for cat, c in ref.summary_counts(table).items():
            typer.echo(f"  {cat:<9} " + ", ".join(f"{k} {v}" for k, v in c.items() if v), err=True)
        typer.echo(f"{len(problems)} problem(s)", err=True)
        if table.num_rows == 0:
            typer.echo(f"error: {root}: no frame to give a reference for", err=True)
            raise typer.Exit(1)


def _check_out(path: Path, ref) -> None:
    """Refuse an --out that cannot be written before any table is read."""
    ref.file_kind(path)
    if path.is_dir():
        raise ref.ReferenceDataError(f"--out {path} is a folder; give a file name ending in .parquet or .jsonl")
    check_output(path, "--out")  # never inside a store folder
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir():
        raise ref.ReferenceDataError(f"--out {path}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise ref.ReferenceDataError(f"--out {path}: folder {parent} is not writable")


def _constant_docs(cls) -> dict[str, str]:
    """Each constant's line from the Attributes block of :class:`annotate.reference.Rules`."""
    docs, name = {}, None
    for line in (cls.__doc__ or "").splitlines():
        stripped = line.strip()
        head, sep, rest = stripped.partition(":")
        if sep and head.isidentifier() and head in {f.name for f in dataclasses.fields(cls)}:
            name, docs[head] = head, rest.strip()
        elif name and stripped:
            docs[name] += " " + stripped
        else:
            name = None
    return {k: json.dumps(v)[1:-1] for k, v in docs.items()}
