"""The ``realad`` app: every command module of :mod:`annotate.cli` registers its commands into it.

The console script ``realad`` (``[project.scripts]``) and ``python -m annotate.cli`` run :func:`main`.
"""
from __future__ import annotations

import typer

from annotate.cli import annotate, demo, embed, evaluate, frames, reference, report, store

app = typer.Typer(
    name="realad",
    help="Annotation pipeline and feature store for reasoning-augmented driving planners (ReAL-AD).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _root() -> None:
    """Annotation pipeline and feature store for reasoning-augmented driving planners (ReAL-AD)."""


annotate.register(app)  # prompts, annotate
store.register(app)  # query, show, stats, export
store_app = typer.Typer(help="Maintain a store.", no_args_is_help=True)
app.add_typer(store_app, name="store")
embed.register(app, store_app)  # embed, search, store add-reference
store.register_maintenance(store_app)  # store compact, store verify
frames.register(app)
demo.register(app)
reference.register(app)
evaluate.register(app)
report.register(app)


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
