"""The prompts, as text files with stable ids.

The paper's three prompts ship with the package (``paper_strategy``, ``paper_command``,
``paper_command_probs``; their text is the paper's appendix, verbatim). A prompt's id is its file
name without ``.txt``; its sha256 is over the exact text (the file's content less its final
newline), and every stored row records both.

Users add prompts by putting ``NAME.txt`` files in a folder named by ``--prompt-dir`` or the
``REALAD_PROMPT_DIRS`` environment variable (``os.pathsep``-separated), or by passing a file path
where a prompt id is expected. A user prompt may not reuse a bundled id with other text.
"""
from __future__ import annotations

import hashlib
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from schemas.errors import RealadError

PACKAGE_DIR = Path(__file__).resolve().parent
ENV_VAR = "REALAD_PROMPT_DIRS"

STRATEGY = "paper_strategy"
COMMAND = "paper_command"
COMMAND_PROBS = "paper_command_probs"

#: Default prompt ids per role: the strategy prompt, and the command prompt of each command mode.
DEFAULTS = {"strategy": STRATEGY, "free": COMMAND, "constrained": COMMAND, "probs": COMMAND_PROBS}


class PromptError(RealadError, ValueError):
    """A prompt id that cannot be found, or a file that cannot be a prompt."""


@dataclass(frozen=True)
class Prompt:
    id: str
    text: str
    path: Path

    @property
    def sha256(self) -> str:
        return sha256_text(self.text)


def sha256_text(text: str) -> str:
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _read(path: Path) -> Prompt:
    try:
        raw = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise PromptError(f"cannot read prompt file {path}: {exc}") from exc
    text = raw[:-1] if raw.endswith("\n") else raw
    if not text.strip():
        raise PromptError(f"prompt file {path} is empty")
    return Prompt(id=path.stem, text=text, path=path)


def search_dirs(extra: Iterable[str | os.PathLike] = ()) -> list[Path]:
    """Folders searched for prompt ids: the given ones, then ``$REALAD_PROMPT_DIRS``, then the package."""
    dirs = [Path(d) for d in extra]
    env = os.environ.get(ENV_VAR, "")
    dirs += [Path(d) for d in env.split(os.pathsep) if d]
    return dirs + [PACKAGE_DIR]


def list_prompts(extra_dirs: Iterable[str | os.PathLike] = ()) -> dict[str, Prompt]:
    """Every prompt that can be selected by id, bundled ones included."""
    found: dict[str, Prompt] = {}
    for d in reversed(search_dirs(extra_dirs)):  # package first, so user files are checked against it
        if not d.is_dir():
            continue
        for path in sorted(d.glob("*.txt")):
            p = _read(path)
            prev = found.get(p.id)
            if prev is not None and prev.path.parent == PACKAGE_DIR and prev.text != p.text:
                raise PromptError(
                    f"prompt file {path} reuses the bundled id {p.id!r} with other text; give it another name"
                )
            found[p.id] = p
    return found


def names_a_file(id_or_path: str | os.PathLike) -> bool:
    """Whether :func:`load_prompt` reads ``id_or_path`` as a file path (it ends in ``.txt`` or holds a
    path separator) rather than looking it up as an id."""
    s = str(id_or_path)
    return Path(s).suffix == ".txt" or os.sep in s


def load_prompt(id_or_path: str | os.PathLike, extra_dirs: Iterable[str | os.PathLike] = ()) -> Prompt:
    """A prompt by id (searched as :func:`search_dirs` says) or by the path of a ``.txt`` file."""
    s = str(id_or_path)
    path = Path(s)
    if names_a_file(s):
        if not path.is_file():
            raise PromptError(f"prompt file not found: {path}")
        return _read(path.resolve())
    prompts = list_prompts(extra_dirs)
    if s not in prompts:
        raise PromptError(f"unknown prompt id {s!r}; known: {', '.join(sorted(prompts))}")
    return prompts[s]
