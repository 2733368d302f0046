"""The ``realad`` command line. Each area registers its own subcommands here."""
from __future__ import annotations

import json
from typing import List, Optional

import typer

import prompts as prompt_registry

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


@app.command("prompts")
def prompts_cmd(
    prompt_dir: Optional[List[str]] = typer.Option(None, "--prompt-dir", help="Extra folder of NAME.txt prompts."),
    show: Optional[str] = typer.Option(None, "--show", help="Print the full text of this prompt id."),
) -> None:
    """List the prompts that can be selected by id, with their sha256."""
    try:
        if show:
            p = prompt_registry.load_prompt(show, prompt_dir or ())
            typer.echo(p.text)
            return
        for p in prompt_registry.list_prompts(prompt_dir or ()).values():
            typer.echo(json.dumps({"id": p.id, "sha256": p.sha256, "path": str(p.path)}))
    except prompt_registry.PromptError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2)


def _register_all() -> None:
    from store.cli import register as register_store

    register_store(app)


_register_all()


def main() -> None:  # console-script entry point
    app()


if __name__ == "__main__":
    main()
