"""``realad query | show | stats | export | store compact`` (registered into the main app)."""
from __future__ import annotations

import typer


def register(app: typer.Typer) -> None:
    """Add the store's subcommands to the ``realad`` app."""
