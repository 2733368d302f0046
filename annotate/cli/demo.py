"""``realad demo`` (registered by :mod:`annotate.cli.main`); the demo itself is :func:`annotate.demo.run.run_demo`."""
from __future__ import annotations

import typer

from annotate.cli.common import cli_errors
from annotate.demo.run import run_demo


def register(app: typer.Typer) -> None:
    """Add ``realad demo`` to the ``realad`` app."""

    @app.command("demo")
    def demo_cmd(
        out: str = typer.Option("realad-demo", "--out", help="Folder for the generated dataset and the store."),
        frames: int = typer.Option(24, "--frames", help="How many frames to generate and annotate."),
        quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
    ) -> None:
        """Annotate generated driving scenes with the bundled demo model, end to end, offline."""
        with cli_errors():
            run_demo(out, frames, progress=not quiet, echo=typer.echo)
