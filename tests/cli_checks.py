"""Checks the CLI tests share: a refusal is one ``error:`` line and exit 2; a folder's files byte for byte."""
from __future__ import annotations

from pathlib import Path


def one_error_line(result) -> str:
    """The one ``error: ...`` line of a refused command (a typer ``CliRunner`` result), checked."""
    assert result.exit_code == 2, (result.exit_code, result.output)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in result.output, result.output
    return lines[0]


def files_of(root: Path) -> dict[Path, bytes]:
    """Every file under ``root`` with its bytes (to show a command changed nothing)."""
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file()}
