"""``realad report STORE --out report.html`` (registered by :mod:`annotate.cli.main`); the page is :mod:`annotate.report`'s.

Errors (a bad ``--where``, an unknown set, a reference that shares no key) are one ``error: ...``
line and exit code 2, as for the other store commands.
"""
from __future__ import annotations

import typer

from annotate.cli.common import (
    SKIP_BAD,
    SPLIT_OPTION,
    VERSION_OPTION,
    UsageError,
    cli_errors,
    open_for_command,
    reference_table,
)
from annotate.report import DEFAULT_PAIRS, DEFAULT_SAMPLE, write_report
from store.outputs import STDOUT, check_output


def register(app: typer.Typer) -> None:
    """Add ``realad report`` to the ``realad`` app."""

    @app.command("report")
    def report_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        out: str = typer.Option(..., "--out", "-o", help="The HTML file to write (one self-contained file)."),
        set_ids: list[str] | None = typer.Option(None, "--set", help="Only this annotation set (id or unique "
                                                    "prefix; repeatable); default: every set."),
        sample: int = typer.Option(DEFAULT_SAMPLE, "--sample", help="Frames in each set's gallery."),
        seed: int = typer.Option(0, "--seed", help="Seed of the gallery's draw (same seed, same frames)."),
        where: str | None = typer.Option(None, "--where", help="SQL condition choosing gallery frames, over the "
                                            "annotations view, e.g. \"emergency = 'EMERGENCY_BRAKE'\"."),
        pairs: int = typer.Option(DEFAULT_PAIRS, "--pairs", help="Disagreeing frames shown side by side per pair "
                                  "of sets and against the reference."),
        top: int = typer.Option(10, "--top", help="How many of the most frequent failure reasons to list."),
        review: int = typer.Option(0, "--review", help="Put a review mode in the page with this many frames to judge "
                                   "(a seeded sample stratified by set and by disagreement with the reference; "
                                   "`realad eval STORE --human FILE` scores what it downloads)."),
        reference: str | None = typer.Option(None, "--reference", help="Reference file that `realad reference "
                                                "--out` wrote (as `realad eval` takes it)."),
        reference_root: str | None = typer.Option(None, "--reference-root", help="Dataset root: compute the "
                                                     "reference from its recorded ego motion."),
        source: str | None = typer.Option(None, "--source", "-s", help="With --reference-root: nuscenes | bench2drive."),
        version: str | None = VERSION_OPTION,
        split: str | None = SPLIT_OPTION,
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """One self-contained HTML page: figures, command charts, failures and a filterable gallery per set."""
        with cli_errors():
            check_output(out, "--out", [store])  # before the work: never inside a store, not a folder
            ref_table, ref_info = None, None
            if reference is not None or reference_root is not None:
                ref_table, ref_info = reference_table(reference, reference_root, source, version, split)
            elif source is not None or version is not None or split is not None:
                raise UsageError("--source / --version / --split describe --reference-root; give it too")
            st = open_for_command(store, skip_bad)
            result = write_report(st, out, sets=set_ids, sample=sample, seed=seed, where=where, pairs=pairs, top=top,
                                  reference=ref_table, reference_info=ref_info, review=review)
            for note in result.notes:
                typer.echo(f"note: {note}", err=True)
            typer.echo(f"wrote {result.path} ({result.bytes / 1e6:.2f} MB: {result.frames} gallery frames, "
                       + (f"{result.review} frames to review, " if review else "")
                       + f"{result.images} images, {result.missing_images} unavailable) in {result.seconds:.1f} s",
                       err=out == STDOUT)  # with --out -, the page alone is on stdout
