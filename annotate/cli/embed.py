"""``realad embed``, ``realad search`` and ``realad store add-reference`` (registered by :mod:`annotate.cli.main`).

Both turn store errors into one ``error: ...`` line and exit code 2, like the other store commands.
"""
from __future__ import annotations

import json

import typer

from annotate.cli.common import SKIP_BAD, cli_errors, format_table, open_for_command, plain

_ENCODER_HELP = ("Folder of the store's own text encoder, where its run records do not name one that exists "
                 "here (the default encoder needs none).")


def _device(device: str) -> str:
    if device != "auto":
        return device
    import torch

    return "cuda" if torch.cuda.is_available() else "cpu"


def _format_hits(hits) -> str:
    """The search table (key, similarity, commands) with each hit's whole strategy on the line below it."""
    lines = format_table(hits.drop_columns(["annotation_set", "strategy_text"])).splitlines()
    out = lines[:2]
    for row, text in zip(lines[2:-1], hits.column("strategy_text").to_pylist()):
        out += [row.rstrip(), "      " + (text or "(no strategy text)").replace("\n", " ")]
    return "\n".join(out + lines[-1:])


def register(app: typer.Typer, store_app: typer.Typer) -> None:
    """Add ``embed`` and ``search`` to the ``realad`` app, ``add-reference`` to ``realad store``."""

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
        from dataclasses import asdict

        from store.reembed import reembed

        with cli_errors():
            if not quiet:
                from transformers.utils import logging as hf_logging

                hf_logging.disable_progress_bar()  # the embed progress line is the one to watch
            summary = reembed(store, out, encoder, device=_device(device), batch_size=batch_size,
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
            st = open_for_command(store, skip_bad, encoder=encoder, encoder_device=_device(device))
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
        from annotate.reference import load_reference
        from store.references import add_reference

        with cli_errors():
            path = add_reference(store, load_reference(reference))
            st = open_for_command(store, False)
            t = st.sql("SELECT count(*) AS rows, count(ref_dataset) AS matched FROM annotations_ref").to_pylist()[0]
        typer.echo(f"reference stored in {path}: {t['matched']} of {t['rows']} current rows have a reference "
                   f"(columns {', '.join(st.reference_columns or [])})")
