"""``realad frames``: list what a source would feed the annotator, one JSON object per frame."""
from __future__ import annotations

import itertools
import json
import os
import sys

import typer

from annotate.cli.common import (
    READ_ANNO_OPTION,
    SOURCE_OPTION,
    SPLIT_OPTION,
    VERSION_OPTION,
    cli_errors,
    options_from_flags,
)
from annotate.sources import open_source


def register(app: typer.Typer) -> None:
    """Add ``realad frames`` to the ``realad`` app."""

    @app.command("frames")
    def frames_cmd(
        root: str = typer.Argument(..., help="Dataset root (the manifest file for --source manifest)."),
        source: str = SOURCE_OPTION,
        version: str | None = VERSION_OPTION,
        split: str | None = SPLIT_OPTION,
        read_anno: bool = READ_ANNO_OPTION,
        limit: int | None = typer.Option(None, "--limit", min=0, help="Stop after this many frames."),
    ) -> None:
        """Print one JSON object per frame: key, image_path (absolute), source, meta.

        Problems (frames skipped, images missing) go to stderr, followed by their count.
        Exit status 2 when the source cannot be opened or read.
        """
        try:
            with cli_errors():
                src = open_source(source, root, **options_from_flags(version, split, read_anno))
                for frame in itertools.islice(src.frames(), limit):
                    typer.echo(json.dumps({"key": frame.key, "image_path": frame.image_path, "source": frame.source,
                                           "meta": frame.meta}, default=str))
        except BrokenPipeError:  # `realad frames ... | head`: the reader has seen enough
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit flush
            return
        for problem in src.problems:
            typer.echo(f"problem: {problem}", err=True)
        typer.echo(f"{len(src.problems)} problem(s)", err=True)
