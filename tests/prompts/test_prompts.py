"""prompts: the bundled prompts are the paper's appendix verbatim; ids, user folders, the CLI."""
from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from typer.testing import CliRunner

import prompts
from annotate.cli import app

REPO = Path(__file__).resolve().parents[2]
#: CI clones the repository into a folder beside ``shared/``, which holds the paper's LaTeX.
PAPER = REPO.parent / "shared" / "paper" / "000_917cbe8142743e8b.txt"
BUNDLED = {"paper_strategy": "Strategy Prompt", "paper_command": "Command Prompt",
           "paper_command_probs": "Probability-based Command Prompt"}


# ------------------------------------------------------------------- the paper's appendix, as text

def _balanced_end(s: str, start: int, open_: str, close: str) -> int:
    """Index just past the bracket group that opens at ``s[start]`` (``{}`` nesting inside counted)."""
    depth = 0
    for i in range(start, len(s)):
        if s[i] in (open_, "{"):
            depth += 1
        elif s[i] in (close, "}"):
            depth -= 1
            if depth == 0:
                return i + 1
    raise ValueError(f"unbalanced {open_} at {start}")


def tcolorboxes(latex: str) -> dict[str, str]:
    """Title -> raw LaTeX body of every ``tcolorbox`` (its ``[options]`` removed)."""
    boxes = {}
    for m in re.finditer(r"\\begin\{tcolorbox\}", latex):
        pos = m.end()
        options = ""
        if latex[pos] == "[":
            end = _balanced_end(latex, pos, "[", "]")
            options, pos = latex[pos:end], end
        title = re.search(r"\\textbf\{([^{}]*)\}", options)
        body_end = latex.index(r"\end{tcolorbox}", pos)
        boxes[title.group(1) if title else f"box{len(boxes)}"] = latex[pos:body_end]
    return boxes


def latex_to_text(body: str) -> str:
    """The text a reader sees in a prompt box: list items as ``-`` / ``1.``, listings verbatim."""
    out: list[str] = []
    envs: list[list] = []  # [name, item counter]
    verbatim = False
    for line in body.splitlines():
        if verbatim:
            if line.strip().startswith(r"\end{lstlisting}"):
                verbatim = False
            else:
                out.append(line)
            continue
        if re.match(r"\s*\\begin\{lstlisting\}", line):
            verbatim = True
            continue
        if m := re.match(r"\s*\\begin\{(itemize|enumerate)\}", line):
            envs.append([m.group(1), 0])
            continue
        if re.match(r"\s*\\end\{(itemize|enumerate)\}", line):
            envs.pop()
            continue
        if m := re.match(r"\s*\\item\s*", line):
            env = envs[-1]
            env[1] += 1
            line = ("- " if env[0] == "itemize" else f"{env[1]}. ") + line[m.end():]
        for _ in range(3):  # nested \textbf{\textit{...}}
            line = re.sub(r"\\(?:textbf|textit|texttt|emph)\{([^{}]*)\}", r"\1", line)
        line = re.sub(r"\\(?:vspace|hspace)\{[^{}]*\}", "", line)
        line = re.sub(r"\\(?:noindent|ttfamily|medskip|smallskip|bigskip|centering)\b", "", line)
        line = line.replace(r"\_", "_").replace(r"\%", "%").replace(r"\&", "&")
        out.append(line)
    return "\n".join(out)


@pytest.fixture(scope="module")
def paper_prompts() -> dict[str, str]:
    if not PAPER.is_file():
        pytest.skip(f"the paper's LaTeX is not at {PAPER} (expected a shared/ folder beside the repository)")
    boxes = tcolorboxes(PAPER.read_text(encoding="utf-8"))
    return {pid: latex_to_text(boxes[title]) for pid, title in BUNDLED.items()}


def test_normaliser_turns_latex_into_prompt_text():
    body = ("Intro text.\n\\medskip\n\\textbf{Head}\n\\begin{enumerate}[nosep]\n\\item one\n\\item two\n"
            "\\end{enumerate}\n\\begin{itemize}\n\\item \\textbf{LEFT\\_TURN}: go\n\\end{itemize}\n"
            "\\begin{lstlisting}[x]\nA_B: <\\textbf{y}>\n\\end{lstlisting}")
    assert latex_to_text(body).split() == ["Intro", "text.", "Head", "1.", "one", "2.", "two",
                                           "-", "LEFT_TURN:", "go", "A_B:", "<\\textbf{y}>"]


@pytest.mark.parametrize("prompt_id", BUNDLED)
def test_bundled_prompt_is_the_papers_text_word_for_word(prompt_id, paper_prompts):
    shipped = prompts.load_prompt(prompt_id).text.split()
    paper = paper_prompts[prompt_id].split()
    assert shipped == paper, _first_difference(shipped, paper)


def _first_difference(a: list[str], b: list[str]) -> str:
    for i, (x, y) in enumerate(zip(a, b)):
        if x != y:
            return f"word {i}: shipped {' '.join(a[max(0, i - 5):i + 3])!r} vs paper {' '.join(b[max(0, i - 5):i + 3])!r}"
    return f"lengths differ: shipped {len(a)} words, paper {len(b)}"


def test_a_typo_in_a_prompt_would_be_caught(paper_prompts):
    text = prompts.load_prompt("paper_command").text.replace("LEFT_TURN:", "LEFT_TRUN:", 1)
    assert text.split() != paper_prompts["paper_command"].split()


# --------------------------------------------------------------------------------- bundled prompts

@pytest.mark.parametrize("prompt_id", BUNDLED)
def test_bundled_prompts_load_by_id_with_their_sha256(prompt_id):
    p = prompts.load_prompt(prompt_id)
    assert p.id == prompt_id
    assert p.path == prompts.PACKAGE_DIR / f"{prompt_id}.txt"
    assert p.sha256 == hashlib.sha256(p.text.encode("utf-8")).hexdigest()
    # the text is the file's content less its final newline
    assert p.path.read_text(encoding="utf-8").rstrip("\n") == p.text
    assert not p.text.endswith("\n")


def test_defaults_name_bundled_prompts():
    assert prompts.DEFAULTS == {"strategy": "paper_strategy", "free": "paper_command",
                                "constrained": "paper_command", "probs": "paper_command_probs"}


def test_the_papers_quirks_are_kept():
    command = prompts.load_prompt("paper_command").text
    types, fmt = command.split("Output Format")
    assert "Lane Positioning" in types and "Speed Regulation" in types
    assert "Lane Management" not in types and "Speed Control" not in types
    assert "Lane Management: <Lane Management>" in fmt and "Speed Control: <Speed Control>" in fmt

    probs = prompts.load_prompt("paper_command_probs").text
    types, fmt = probs.split("Output Format")
    assert '"STOP": <probability>' in fmt
    assert "STOP" not in types
    assert "**Strictly adhere" in probs  # the paper's literal markdown stars


def test_strategy_prompt_template_matches_the_parser():
    from annotate.parse import STRATEGY_OPENING

    assert f"'{STRATEGY_OPENING}, the driving decision-making thinking process is:...'." in \
        prompts.load_prompt("paper_strategy").text


# ------------------------------------------------------------------------------------ user prompts

def _write(folder: Path, name: str, text: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{name}.txt"
    path.write_text(text + "\n", encoding="utf-8")
    return path


def test_user_prompt_dir_by_argument(tmp_path):
    _write(tmp_path / "mine", "short_strategy", "Describe the scene briefly.")
    p = prompts.load_prompt("short_strategy", [tmp_path / "mine"])
    assert p.text == "Describe the scene briefly."
    assert p.path == tmp_path / "mine" / "short_strategy.txt"
    assert set(prompts.list_prompts([tmp_path / "mine"])) == set(BUNDLED) | {"short_strategy"}


def test_user_prompt_dir_by_environment(tmp_path, monkeypatch):
    _write(tmp_path / "a", "from_a", "Prompt A.")
    _write(tmp_path / "b", "from_b", "Prompt B.")
    monkeypatch.setenv(prompts.ENV_VAR, f"{tmp_path / 'a'}{os.pathsep}{tmp_path / 'b'}")
    assert prompts.load_prompt("from_a").text == "Prompt A."
    assert prompts.load_prompt("from_b").text == "Prompt B."
    monkeypatch.delenv(prompts.ENV_VAR)
    with pytest.raises(prompts.PromptError):
        prompts.load_prompt("from_a")


def test_argument_dirs_win_over_environment_dirs(tmp_path, monkeypatch):
    _write(tmp_path / "env", "same", "from the environment")
    _write(tmp_path / "arg", "same", "from the argument")
    monkeypatch.setenv(prompts.ENV_VAR, str(tmp_path / "env"))
    assert prompts.load_prompt("same", [tmp_path / "arg"]).text == "from the argument"


def test_select_a_prompt_by_path(tmp_path):
    path = _write(tmp_path, "anything", "A prompt given by its path.")
    p = prompts.load_prompt(str(path))
    assert (p.id, p.text, p.path) == ("anything", "A prompt given by its path.", path.resolve())
    with pytest.raises(prompts.PromptError, match="prompt file not found"):
        prompts.load_prompt(str(tmp_path / "missing.txt"))


def test_unknown_id_lists_the_known_ones(tmp_path):
    _write(tmp_path, "mine", "x")
    with pytest.raises(prompts.PromptError) as err:
        prompts.load_prompt("paper_strategyy", [tmp_path])
    msg = str(err.value)
    assert "unknown prompt id 'paper_strategyy'" in msg
    assert "known: mine, paper_command, paper_command_probs, paper_strategy" in msg


def test_user_file_may_not_reuse_a_bundled_id_with_other_text(tmp_path):
    _write(tmp_path, "paper_command", prompts.load_prompt("paper_command").text + " Be brief.")
    with pytest.raises(prompts.PromptError, match="reuses the bundled id 'paper_command'"):
        prompts.load_prompt("paper_command", [tmp_path])
    with pytest.raises(prompts.PromptError, match="reuses the bundled id"):
        prompts.list_prompts([tmp_path])


def test_user_copy_of_a_bundled_prompt_with_the_same_text_is_accepted(tmp_path):
    _write(tmp_path, "paper_command", prompts.load_prompt("paper_command").text)
    p = prompts.load_prompt("paper_command", [tmp_path])
    assert p.sha256 == prompts.load_prompt("paper_command").sha256


def test_empty_prompt_file_is_refused(tmp_path):
    _write(tmp_path, "blank", "  ")
    with pytest.raises(prompts.PromptError, match="is empty"):
        prompts.load_prompt("blank", [tmp_path])


# -------------------------------------------------------------------------------------------- CLI

def _listed(output: str) -> dict[str, dict]:
    return {d["id"]: d for d in map(json.loads, output.splitlines())}


def test_cli_lists_the_prompts_with_sha256(tmp_path):
    _write(tmp_path, "mine", "My prompt.")
    result = CliRunner().invoke(app, ["prompts", "--prompt-dir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    listed = _listed(result.stdout)
    assert set(listed) == set(BUNDLED) | {"mine"}
    for pid, entry in listed.items():
        assert entry["sha256"] == prompts.load_prompt(pid, [tmp_path]).sha256


def test_cli_shows_a_prompt_and_reports_an_unknown_one():
    runner = CliRunner()
    shown = runner.invoke(app, ["prompts", "--show", "paper_strategy"])
    assert shown.exit_code == 0
    assert shown.stdout.rstrip("\n") == prompts.load_prompt("paper_strategy").text
    bad = runner.invoke(app, ["prompts", "--show", "nope"])
    assert bad.exit_code == 2
    assert "unknown prompt id 'nope'" in bad.stderr


def test_cli_in_a_real_process():
    proc = subprocess.run([sys.executable, "-m", "annotate.cli", "prompts"], capture_output=True, text=True,
                          timeout=120, cwd=REPO)
    assert proc.returncode == 0, proc.stderr
    listed = _listed(proc.stdout)
    assert set(listed) >= set(BUNDLED)
    assert listed["paper_command"]["sha256"] == prompts.load_prompt("paper_command").sha256
