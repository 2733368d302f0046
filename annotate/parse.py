"""Validation of VLM answers to the paper's three prompts.

Each parser takes the raw text a VLM produced and says whether it is a usable answer, what it
means, and, when it is not, why (the reason is stored in ``strategy_error`` / ``command_error``
and drives regeneration). The rules follow the paper's appendix:

- Strategy (:func:`parse_strategy`): the answer must begin with "When driving in the current
  scenario" and, after the template's colon, carry an actual decision (at least three words).
- Command, one-hot prompt (:func:`parse_command`): for each category the word after its
  "<Label>:" must be one of that category's options (the paper extracts it with a regex and
  checks it against the category's dictionary).
- Command, probability prompt (:func:`parse_command_probs`): a JSON object giving, for every
  category, a probability per option that sums to 1.

They are strict about meaning (a wrong, missing, ambiguous or conflicting option is invalid) and
tolerant about form (case, markdown, quotes, bullets, chatter around the answer, JSON-shaped
answers). The vocabulary comes from :mod:`schemas.commands` only.

None of them raises on any input: a non-string or any string gives a result with ``ok=False``
and a reason. All scanning is linear in the input (no unbounded nested quantifiers), so even a
large garbage answer returns quickly.
"""
from __future__ import annotations

import json
import math
import re
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from functools import lru_cache
from itertools import islice
from typing import Any

import numpy as np

from schemas.commands import (
    CATEGORIES,
    LABEL_ALIASES,
    LABELS,
    OPTIONS,
    PROB_OPTIONS,
    onehot,
    probs_to_choices,
)

__all__ = [
    "STRATEGY_OPENING",
    "MAX_STRATEGY_CHARS",
    "PROB_SUM_TOLERANCE",
    "StrategyResult",
    "CommandResult",
    "ProbsResult",
    "parse_strategy",
    "parse_command",
    "parse_command_probs",
]

#: The opening the strategy prompt asks for (matched case-insensitively, any whitespace).
STRATEGY_OPENING = "When driving in the current scenario"
#: Words an answer must carry after the template's colon to count as a decision.
MIN_STRATEGY_WORDS = 3
#: Characters a valid strategy may have at most (the answer of a runaway model is no strategy).
MAX_STRATEGY_CHARS = 10_000
#: How far each category's probabilities may sum away from 1.
PROB_SUM_TOLERANCE = 0.01


# --------------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class StrategyResult:
    """Outcome of :func:`parse_strategy`: ``text`` is the cleaned answer when ``ok``."""

    ok: bool
    text: str | None = None
    error: str | None = None


@dataclass(frozen=True, eq=False)
class CommandResult:
    """Outcome of :func:`parse_command`.

    ``choices`` maps each category to its option name and ``onehot`` is the read-only int8[12]
    vector of :func:`schemas.onehot`; both are None unless ``ok``. Compared by identity (the
    one-hot is an array); compare the fields to compare results.
    """

    ok: bool
    choices: dict[str, str] | None = None
    onehot: np.ndarray | None = None
    error: str | None = None


@dataclass(frozen=True, eq=False)
class ProbsResult:
    """Outcome of :func:`parse_command_probs`.

    ``probs`` maps category -> option -> probability over :data:`schemas.PROB_OPTIONS` (speed has
    STOP); ``choices`` / ``onehot`` are its argmax by :func:`schemas.probs_to_choices`. All None
    unless ``ok``.
    """

    ok: bool
    probs: dict[str, dict[str, float]] | None = None
    error: str | None = None
    choices: dict[str, str] | None = None
    onehot: np.ndarray | None = None


def _not_text(value: Any) -> str | None:
    """Reason to refuse a non-string or blank answer, else None."""
    if not isinstance(value, str):
        return f"answer is not a string (got {type(value).__name__})"
    if not value.strip():
        return "empty answer"
    return None


def _quote_start(text: str, n: int = 40) -> str:
    """The first ``n`` characters of ``text`` for an error message, newlines shown as ``\\n``."""
    head = text[:n].replace("\n", "\\n")
    return f'"{head}..."' if len(text) > n else f'"{head}"'


_MAX_PROBLEMS = 6  # reasons kept in one error message (a garbage answer can have thousands)


def _join(problems: list[str]) -> str:
    """One error message from a list of reasons, bounded in length."""
    shown = problems[:_MAX_PROBLEMS]
    more = len(problems) - len(shown)
    return "; ".join(shown) + (f"; ... and {more} more problem(s)" if more else "")


def _frozen_onehot(choices: Mapping[str, str]) -> np.ndarray:
    vec = onehot(choices)
    vec.flags.writeable = False
    return vec


# -------------------------------------------------------------------------------------- strategy

#: Opening and closing quote pairs an answer may be wrapped in (the prompt shows it in '...').
_QUOTES = {'"': '"', "'": "'", "`": "`", "\u201c": "\u201d", "\u2018": "\u2019", "\u201e": "\u201c",
           "\u00ab": "\u00bb", "\u201d": "\u201d", "\u2019": "\u2019"}
_EMPHASIS_LEAD = re.compile(r"^(?:\*{1,3}|_{1,3})")
_OPENING_RE = re.compile(r"when\s+driving\s+in\s+the\s+current\s+scenario(?![A-Za-z0-9])", re.IGNORECASE)
_EMPHASIS_AFTER_OPENING = re.compile(r"\*{1,3}|_{1,3}")
_WORD_RE = re.compile(r"[^\W_]+")
_COLON_RE = re.compile("[:\uff1a]")  # ASCII or full-width colon


def _strip_emphasis(text: str) -> str:
    """Remove a leading markdown emphasis run (``**``, ``*``, ``__``, ``_``) and its closing twin."""
    m = _EMPHASIS_LEAD.match(text)
    if not m:
        return text
    run = m.group(0)
    text = text[len(run):]
    if text.endswith(run):
        text = text[: -len(run)]
    return text.strip()


def _strip_quotes(text: str) -> str:
    """Remove one pair of enclosing quotes; the template's closing ``'.`` counts as the close."""
    if len(text) < 2 or text[0] not in _QUOTES:
        return text
    close = _QUOTES[text[0]]
    if text.endswith(close):
        return text[1:-1].strip()
    if text.endswith(close + "."):
        return text[1:-2].strip()
    return text


def _clean_strategy(text: str) -> str:
    """Strip whitespace, markdown emphasis and one pair of quotes around the answer."""
    text = _strip_emphasis(text.strip())
    text = _strip_quotes(text)
    text = _strip_emphasis(text)
    m = _OPENING_RE.match(text)
    if m:  # "**When driving in the current scenario**, ..." : drop the closing emphasis run
        e = _EMPHASIS_AFTER_OPENING.match(text, m.end())
        if e:
            text = text[: m.end()] + text[e.end():]
    return text


def parse_strategy(text: Any) -> StrategyResult:
    """Validate a strategy answer (the paper's "Strategy Prompt").

    Valid when, after stripping whitespace, markdown emphasis and one pair of enclosing quotes,
    the answer begins (case-insensitively) with "When driving in the current scenario" and has
    at least three words after the template's colon (the first ``:`` after that opening; a
    full-width colon counts too). The cleaned text is returned in ``text``; the answer may span
    several paragraphs, up to :data:`MAX_STRATEGY_CHARS` characters (a longer one is invalid: it is
    stored raw, embedded and shown by the report in every row, and no planner uses an essay).
    """
    bad = _not_text(text)
    if bad:
        return StrategyResult(ok=False, error=bad)
    cleaned = _clean_strategy(text)
    if len(cleaned) > MAX_STRATEGY_CHARS:
        return StrategyResult(ok=False, error=f"the strategy is {len(cleaned)} characters long, longer than "
                                              f"{MAX_STRATEGY_CHARS} characters: it begins {_quote_start(cleaned)}")
    m = _OPENING_RE.match(cleaned)
    if not m:
        return StrategyResult(
            ok=False, error=f'answer does not begin with "{STRATEGY_OPENING}": it begins {_quote_start(cleaned)}')
    found = _COLON_RE.search(cleaned, m.end())
    colon = found.start() if found else -1
    if colon < 0:
        return StrategyResult(
            ok=False, error="no ':' after the opening: the template is '...the driving decision-making thinking process is: ...'")
    words = sum(1 for _ in islice(_WORD_RE.finditer(cleaned, colon + 1), MIN_STRATEGY_WORDS))
    if words < MIN_STRATEGY_WORDS:
        return StrategyResult(
            ok=False,
            error=f"fewer than {MIN_STRATEGY_WORDS} words after the template's colon (got {words}): "
                  f"{_quote_start(cleaned[colon:])}")
    return StrategyResult(ok=True, text=cleaned)


# ------------------------------------------------------------------------------- command (one-hot)


def _label_words(label: str) -> list[str]:
    return label.lower().split()


#: Every label of every category (output-format labels first, then the paper's other names).
_CATEGORY_LABELS: dict[str, tuple[str, ...]] = {
    cat: (LABELS[cat], *LABEL_ALIASES[cat]) for cat in CATEGORIES
}
_LABEL_TO_CAT: dict[str, str] = {
    " ".join(_label_words(lab)): cat for cat, labs in _CATEGORY_LABELS.items() for lab in labs
}

_SEP = r"[ \t_\-]{1,3}"  # between label words: spaces, underscores, hyphens


def _label_alternatives(cat: str) -> str:
    labels = sorted(_CATEGORY_LABELS[cat], key=len, reverse=True)
    return "|".join(_SEP.join(map(re.escape, _label_words(lab))) for lab in labels)


#: "<Label>:" of any category; the named group that matched (``lastgroup``) is the category.
#: Within a category the longer label is tried first ("Speed Control" vs "Speed Regulation" share a word).
_LABEL_RE = re.compile(
    r"(?<![A-Za-z0-9])(?:"
    + "|".join(f"(?P<{cat}>{_label_alternatives(cat)})" for cat in CATEGORIES)
    + r")(?![A-Za-z0-9])[ \t*_`'\"]{0,8}[:=\uff1a]",  # ':' '=' or the full-width colon
    re.IGNORECASE,
)

#: Every option name of either prompt -> the categories it belongs to (speed's STOP included).
_OPTION_CATS: dict[str, tuple[str, ...]] = {}
for _cat in CATEGORIES:
    for _opt in PROB_OPTIONS[_cat]:
        _OPTION_CATS[_opt] = _OPTION_CATS.get(_opt, ()) + (_cat,)
del _cat, _opt

#: The value right after a label, on a normalised (upper-case, separators as "_") copy of the line.
_VALUE_RE = re.compile(
    r"[_*`'\"<\[(]{0,8}(?P<opt>"
    + "|".join(map(re.escape, sorted(_OPTION_CATS, key=len, reverse=True)))
    + r")(?![A-Z0-9])"
)
_PLACEHOLDER_RE = re.compile(r"[*`'\"]{0,4}<[^<>\n]{0,60}>")
_NORMALISE = str.maketrans({" ": "_", "\t": "_", "-": "_"})


def _mention_pattern(opt: str) -> str:
    """An option as written in an explanation: in capitals (any separator), or underscored in any case.

    Plain lower-case words ("no need to park") are ordinary prose, not option mentions.
    """
    words = opt.split("_")
    caps = "[ _-]".join(words)
    if len(words) == 1:
        return caps
    return f"{caps}|(?i:{'_'.join(words)})"


#: Per category: mentions of any of its one-hot options, to catch a value line naming two of them.
_MENTION_RE: dict[str, re.Pattern[str]] = {
    cat: re.compile(
        r"(?<![A-Za-z0-9])(?:" + "|".join(_mention_pattern(o) for o in OPTIONS[cat]) + r")(?![A-Za-z0-9])")
    for cat in CATEGORIES
}
#: The same in any case, for a value that was itself written in prose case ("Left Turn or Right Turn"):
#: then a second option written the same way is a second option, not an explanation.
_LOOSE_MENTION_RE: dict[str, re.Pattern[str]] = {
    cat: re.compile(
        r"(?<![A-Za-z0-9])(?:" + "|".join("[ _-]".join(o.split("_")) for o in OPTIONS[cat]) + r")(?![A-Za-z0-9])",
        re.IGNORECASE)
    for cat in CATEGORIES
}
_NO_LABELS = f"no command labels found (expected lines like '{LABELS[CATEGORIES[0]]}: {OPTIONS[CATEGORIES[0]][0]}')"
_VALUE_SPAN = 400  # characters after a label searched for its value (the value line is cut there)


@lru_cache(maxsize=4096)
def _option_name(written: str) -> str:
    return written.upper().translate(_NORMALISE)


def _read_value(cat: str, segment: str) -> tuple[str | None, str | None]:
    """The option a label's segment gives for ``cat``: (option, None) or (None, reason)."""
    label = LABELS[cat]
    line = segment.lstrip()
    nl = line.find("\n")
    if nl >= 0:
        line = line[:nl]
    line = line.rstrip()
    if not line:
        return None, f"{label}: no value after the label"
    m = _VALUE_RE.match(line.upper().translate(_NORMALISE))
    if not m:
        if _PLACEHOLDER_RE.match(line):
            return None, f"{label}: got the prompt's placeholder {_quote_start(line)} instead of an option"
        return None, (f"{label}: {_quote_start(line)} is not one of its options "
                      f"({', '.join(OPTIONS[cat])})")
    opt = m.group("opt")
    if opt not in OPTIONS[cat]:
        others = [LABELS[c] for c in _OPTION_CATS[opt] if c != cat]
        where = f"an option of {', '.join(others)}" if others else "an option of the probability prompt only"
        return None, f"{label}: {opt} is {where}, not of {label} ({', '.join(OPTIONS[cat])})"
    written = line[m.start("opt"):m.end("opt")]
    mentions = _MENTION_RE[cat] if written.isupper() else _LOOSE_MENTION_RE[cat]
    named = {_option_name(x.group(0)) for x in mentions.finditer(line, m.end())} - {opt}
    if named:
        return None, f"{label}: names more than one option ({', '.join([opt, *sorted(named)])})"
    return opt, None


def parse_command(text: Any) -> CommandResult:
    """Validate an answer to the one-hot command prompt (the paper's "Command Prompt").

    Finds every "<Label>:" (any category label or alias, any case, markdown or JSON quoting
    around it) and reads the value after it: the first word(s) must be one of the category's
    options (any case; spaces or hyphens for underscores; quotes, emphasis, brackets around it
    and text after it are fine). Invalid when a category is missing, a value is not one of its
    category's options, a line names two options of its category, or two lines disagree.
    """
    bad = _not_text(text)
    if bad:
        return CommandResult(ok=False, error=bad)
    hits = list(_LABEL_RE.finditer(text))
    if not hits:
        return CommandResult(ok=False, error=_NO_LABELS)
    found: dict[str, list[str]] = {cat: [] for cat in CATEGORIES}
    problems: list[str] = []
    bad_value: set[str] = set()  # categories with a label whose value was refused
    for i, hit in enumerate(hits):
        cat = hit.lastgroup
        end = hits[i + 1].start() if i + 1 < len(hits) else len(text)
        opt, why = _read_value(cat, text[hit.end(): min(end, hit.end() + _VALUE_SPAN)])
        if why:
            problems.append(why)
            bad_value.add(cat)
        elif opt not in found[cat]:
            found[cat].append(opt)
    for cat in CATEGORIES:
        if len(found[cat]) > 1:
            problems.append(f"{LABELS[cat]}: given more than once with different options ({', '.join(found[cat])})")
    missing = [LABELS[cat] for cat in CATEGORIES if not found[cat] and cat not in bad_value]
    if missing:  # first, so a long list of bad values cannot hide it
        problems.insert(0, f"missing: {', '.join(missing)}")
    if problems:
        return CommandResult(ok=False, error=_join(problems))
    choices = {cat: found[cat][0] for cat in CATEGORIES}
    return CommandResult(ok=True, choices=choices, onehot=_frozen_onehot(choices))


# --------------------------------------------------------------------------- command (probability)

_BRACE_RE = re.compile(r'[{}"\\]')
_MAX_OBJECTS = 8  # balanced {...} candidates tried before giving up (chatter may hold braces)


class _DuplicateKey(ValueError):
    pass


def _pairs_no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in pairs:
        if k in out:
            raise _DuplicateKey(k)
        out[k] = v
    return out


_DECODER = json.JSONDecoder(object_pairs_hook=_pairs_no_duplicates)


def _object_end(text: str, start: int) -> int | None:
    """Index just past the balanced ``{...}`` opening at ``text[start]`` (JSON-string aware).

    Only the braces, quotes and backslashes are visited; None when it is never closed.
    """
    depth, in_str, skip = 0, False, -1
    for m in _BRACE_RE.finditer(text, start):
        pos, ch = m.start(), m.group(0)
        if pos < skip:
            continue
        if in_str:
            if ch == "\\":
                skip = pos + 2
            elif ch == '"':
                in_str = False
        elif ch == '"':
            in_str = True
        elif ch == "{":
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                return pos + 1
    return None


def _objects(text: str) -> Iterator[tuple[Any, str | None]]:
    """Successive outermost ``{...}`` of ``text`` as (decoded value, None) or (None, reason).

    Each is decoded in place by the C JSON scanner (duplicate keys refused); only one that fails
    is walked brace by brace to find where the next candidate may start.
    """
    pos = text.find("{")
    while pos >= 0:
        try:
            value, end = _DECODER.raw_decode(text, pos)
            yield value, None
        except (ValueError, RecursionError) as exc:  # _DuplicateKey is a ValueError
            end = _object_end(text, pos)
            if end is None:
                yield None, f"no complete JSON object: the '{{' at character {pos} is never closed"
                return
            if isinstance(exc, _DuplicateKey):
                yield None, f"key {exc.args[0]!r} appears twice in one object"
            else:
                hint = " (the prompt's <probability> placeholder was echoed)" \
                    if "<probability>" in text[pos:end] else ""
                yield None, f"not valid JSON: {exc}{hint}"
        pos = text.find("{", end)


@lru_cache(maxsize=4096)
def _label_key(key: str) -> str:
    return " ".join(re.split(r"[\s_\-]+", key.strip(" \t*_`").lower()))


def _probability(value: Any) -> float | None:
    """A probability as a float: JSON numbers, or numeric strings like "0.7"; None otherwise."""
    if isinstance(value, bool):
        return None
    if isinstance(value, (int, float)):
        return float(value)
    if isinstance(value, str):
        try:
            return float(value.strip())
        except ValueError:
            return None
    return None


def _read_category(cat: str, value: Any, problems: list[str]) -> dict[str, float] | None:
    """One category's option probabilities in canonical order; reasons go to ``problems``."""
    label, options = LABELS[cat], PROB_OPTIONS[cat]
    if not isinstance(value, dict):
        problems.append(f"{label}: expected an object of option probabilities, got {type(value).__name__}")
        return None
    got: dict[str, float] = {}
    seen: set[str] = set()
    before = len(problems)
    for okey, ovalue in value.items():
        opt = okey if okey in options else _option_name(okey.strip(" \t*_`"))
        if opt not in options:
            problems.append(f"{label}: {okey!r} is not one of its options ({', '.join(options)})")
            continue
        if opt in seen:
            problems.append(f"{label}: option {opt} given twice")
            continue
        seen.add(opt)
        p = _probability(ovalue)
        if p is None:
            problems.append(f"{label}: {opt} must be a number, got {json.dumps(ovalue)[:40]}")
        elif not (math.isfinite(p) and 0.0 <= p <= 1.0):
            problems.append(f"{label}: {opt} = {p} is not a probability in [0, 1]")
        else:
            got[opt] = p
    absent = [o for o in options if o not in seen]
    if absent:
        problems.append(f"{label}: missing option(s) {', '.join(absent)}")
    if len(problems) > before:
        return None
    total = math.fsum(got.values())
    if abs(total - 1.0) > PROB_SUM_TOLERANCE + 1e-9:
        problems.append(f"{label}: probabilities sum to {total:.4g}, not 1 (tolerance {PROB_SUM_TOLERANCE})")
        return None
    return {o: got[o] for o in options}


def _read_probs(obj: Mapping[str, Any]) -> tuple[dict[str, dict[str, float]] | None, list[str]]:
    """Per-category probabilities from a decoded object, or the list of what is wrong."""
    by_cat: dict[str, tuple[str, Any]] = {}
    problems: list[str] = []
    for key, value in obj.items():
        cat = _LABEL_TO_CAT.get(_label_key(key))
        if cat is None:
            continue  # extra top-level keys carry no command; ignored
        if cat in by_cat:
            problems.append(f"{LABELS[cat]}: given twice ({by_cat[cat][0]!r} and {key!r})")
            continue
        by_cat[cat] = (key, value)
    missing = [LABELS[c] for c in CATEGORIES if c not in by_cat]
    if missing:
        problems.append(f"missing categories: {', '.join(missing)}")
    probs = {cat: _read_category(cat, by_cat[cat][1], problems) for cat in CATEGORIES if cat in by_cat}
    return (probs if not problems else None), problems


def parse_command_probs(text: Any) -> ProbsResult:
    """Validate an answer to the paper's "Probability-based Command Prompt".

    The answer must contain a JSON object (code fences or text around it are fine; the first
    outermost balanced ``{...}`` that decodes and names a category is used, up to
    :data:`_MAX_OBJECTS` tried). It must hold all four categories, under any of their labels
    (e.g. "Primary Direction Control", "Lane Management"; any case), each an object with a
    probability for every option of :data:`schemas.PROB_OPTIONS` (speed includes STOP). Values
    are JSON numbers or numeric strings ("0.7", unambiguous), finite and in [0, 1]; each
    category sums to 1 within :data:`PROB_SUM_TOLERANCE`. Duplicate keys are refused. Other
    top-level keys are ignored.
    """
    bad = _not_text(text)
    if bad:
        return ProbsResult(ok=False, error=bad)
    first_error: str | None = None
    for obj, why in islice(_objects(text), _MAX_OBJECTS):
        if why is None and isinstance(obj, dict) and any(_label_key(k) in _LABEL_TO_CAT for k in obj):
            probs, problems = _read_probs(obj)
            if problems:
                return ProbsResult(ok=False, error=_join(problems))
            choices = probs_to_choices(probs)
            return ProbsResult(ok=True, probs=probs, choices=choices, onehot=_frozen_onehot(choices))
        if first_error is None:
            first_error = why or "JSON object names none of the command categories"
    if first_error is None:
        return ProbsResult(ok=False, error="no JSON object found (expected {\"Emergency Control\": {...}, ...})")
    return ProbsResult(ok=False, error=first_error)
