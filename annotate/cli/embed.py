"""``realad embed``, ``realad search``, ``realad store add-reference`` and ``add-reviews`` (registered by
:mod:`annotate.cli.main`).

Both turn store errors into one ``error: ...`` line and exit code 2, like the other store commands.
"""
from __future__ import annotations

import json
from dataclasses import asdict

import typer

from annotate.cli.common import SKIP_BAD, cli_errors, format_table, open_for_command, plain
from annotate.reference import load_reference
from annotate.review import read_reviews, verdict_table
from store.encoder import resolve_device
from store.reembed import reembed
from store.references import add_reference
from store.reviews import add_reviews

_ENCODER_HELP = ("Folder of the store's own text encoder, where its run records do not name one that exists "
                 "here (the default encoder needs none).")


def _format_hits(hits) -> str:
    """The search table (key, similarity, commands) with each hit's whole strategy on the line below it."""
    lines = format_table(hits.drop_columns(["annotation_set", "strategy_text"])).splitlines()
    out = lines[:2]
    for row, text in zip(lines[2:-1], hits.column("strategy_text").to_pylist()):
        out += [row.rstrip(), "      " + (text or "(no strategy text)").replace("\n", " ")]
    return "\n".join(out + lines[-1:])


def register(app: typer.Typer, store_app: typer.Typer) -> None:
    """Add ``embed`` and ``search`` to the ``realad`` app, ``add-reference`` and ``add-reviews`` to ``realad store``."""

    @app.command("embed")
    def embed_cmd(
        store: str = typer.Argument(..., help="Source store folder."),
        encoder: str = typer.Option(..., "--encoder", help="Text encoder: 'default' (all-MiniLM-L6-v2) or a local "
                                    "sentence-transformers / transformers folder."),
        out: str = typer.Option(..., "--out", help="The new store (created; rerun with the same arguments to resume)."),
        device: str = typer.Option("cpu", "--device", help="cpu | cuda | cuda:N | auto (CUDA when present)."),
        batch_size: int = typer.Option(64, "--batch-size", help="Texts per encoder batch."),
        annotation_set: str | None = typer.Option(None, "--annotation-set",
                                                     help="Only this set (id, unique prefix or SQL predicate over the "
                                                          "set's identity, e.g. \"command_mode = 'constrained'\")."),
        rows_per_shard: int = typer.Option(8192, "--rows-per-shard", help="Rows per atomic shard of the new store."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress line."),
        as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Re-embed every stored strategy with another text encoder into a new store; the VLM does not run."""
        with cli_errors():
            if not quiet:
                from transformers.utils import logging as hf_logging

                hf_logging.disable_progress_bar()  # the embed progress line is the one to watch
            summary = reembed(store, out, encoder, device=resolve_device(device), batch_size=batch_size,
                              annotation_set=annotation_set, rows_per_shard=rows_per_shard, progress=not quiet,
                              skip_bad=skip_bad)
        typer.echo(json.dumps(asdict(summary)) if as_json else summary.to_text())

    @app.command("search")
    def search_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        text: str = typer.Argument(..., help="What to look for, in words (embedded by the store's own encoder)."),
        k: int = typer.Option(5, "-k", "--k", help="How many strategies to list, best first."),
        annotation_set: str | None = typer.Option(None, "--annotation-set",
                                                     help="The set to search (id, unique prefix or SQL predicate)."),
        where: str | None = typer.Option(None, "--where", help="Only rows satisfying this SQL predicate."),
        encoder: str | None = typer.Option(None, "--encoder", help=_ENCODER_HELP),
        device: str = typer.Option("cpu", "--device", help="Where the query text is embedded."),
        as_json: bool = typer.Option(False, "--json", help="Print the hits as JSON lines."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Stored strategies nearest in meaning to TEXT (exact cosine search): key, similarity, strategy, commands."""
        with cli_errors():
            st = open_for_command(store, skip_bad, encoder=encoder, encoder_device=resolve_device(device))
            hits = st.search(text, k, annotation_set=annotation_set, where=where)
            if as_json:
                typer.echo("\n".join(json.dumps(plain(r)) for r in hits.to_pylist()))
            else:
                typer.echo(_format_hits(hits))

    @store_app.command("add-reference")
    def add_reference_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        reference: str = typer.Argument(..., help="A reference file written by `realad reference --out` (.parquet or .jsonl)."),
    ) -> None:
        """Keep reference commands in the store: SQL and where= predicates then see them as ref_* columns
        of the view `annotations_ref` (e.g. `direction = ref_direction`)."""
        with cli_errors():
            path = add_reference(store, load_reference(reference))
            st = open_for_command(store, False)
            t = st.sql("SELECT count(*) AS rows, count(ref_dataset) AS matched FROM annotations_ref").to_pylist()[0]
        typer.echo(f"reference stored in {path}: {t['matched']} of {t['rows']} current rows have a reference "
                   f"(columns {', '.join(st.reference_columns or [])})")

    @store_app.command("add-reviews")
    def add_reviews_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        files: list[str] = typer.Argument(..., help="Review file(s) that `realad report --review N`'s page downloaded."),
    ) -> None:
        """Keep human verdicts in the store: SQL and where= predicates then see them as review_* columns of
        the view `annotations_reviewed` (e.g. `review_accepted`: frames a reviewer accepted)."""
        with cli_errors():
            st = open_for_command(store, False)
            checked = read_reviews(files, st)  # every file checked before any is kept
            st.close()
            for rf in checked:
                done = add_reviews(store, verdict_table(rf))
                typer.echo(f"{rf.path}: {done.added} verdict(s) of {rf.reviewer} kept ({done.replaced} older ones "
                           f"replaced); the store keeps {done.total} from {', '.join(done.reviewers)} in {done.path}")
            with open_for_command(store, False) as st:
                t = st.sql("SELECT count(*) FILTER (WHERE reviewed) AS reviewed, count(*) FILTER (WHERE review_accepted) "
                           "AS accepted FROM annotations_reviewed").to_pylist()[0]
        typer.echo(f"{t['reviewed']} frame(s) reviewed, {t['accepted']} accepted (every verdict 'right'); where= "
                   "predicates see the review_* columns, e.g. where=\"review_accepted\"")
