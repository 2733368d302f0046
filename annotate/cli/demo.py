"""``realad demo`` (registered by :mod:`annotate.cli.main`); the demo itself is :func:`annotate.demo.run.run_demo`."""
from __future__ import annotations

import typer

from annotate.backends import BackendError
from annotate.demo.run import run_demo
from annotate.engine import AnnotateError


def register(app: typer.Typer) -> None:
    """Add ``realad demo`` to the ``realad`` app."""

    @app.command("demo")
    def demo_cmd(
        out: str = typer.Option("realad-demo", "--out", help="Folder for the generated dataset and the store."),
        frames: int = typer.Option(24, "--frames", help="How many frames to generate and annotate."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    ) -> None:
        """Annotate generated driving scenes with the bundled demo model, end to end, offline."""
        try:
            run_demo(out, frames, progress=not quiet, echo=typer.echo)
        except (AnnotateError, BackendError, ValueError) as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2)
