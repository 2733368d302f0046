"""The lexicon's fast path (annotate.quality.lexicon.read_commands_many: each distinct sentence and
clause read once, clauses without a cue word skipped) gives exactly the plain reading of each text,
on the hand-labelled sentences and on generated strategies."""
from __future__ import annotations

import random

import duckdb
import pyarrow as pa
from quality_sentences import DEV, HELDOUT

from annotate.quality import lexicon
from annotate.quality.contradictions import text_readings
from annotate.quality.lexicon import COMMAND_CUES, body, clauses, read_commands, read_commands_many
from bench.evaluate import distinct_strategies

LABELLED = [s for s, _ in DEV + HELDOUT]
OPENING = "When driving in the current scenario, the driving decision-making thinking process is: "
PREFIXES = ("", "If the light turns red, ", "Do not ", "Prepare to ", "The car ahead is ", "We ", "No need to ",
            "Once clear, ", "Then ", "Be ready to ", "Avoid ", "Instead of braking, ")


def generated(n: int = 400, seed: int = 0) -> list[str | None]:
    """Strategies of 1-5 labelled sentences, some with a prefix, cut or joined oddly, with the opening or not."""
    rng = random.Random(seed)
    out: list[str | None] = [None, "", "   ", OPENING, "...", "Speed up; slow down! turn left? keep lane."]
    for _ in range(n):
        parts = []
        for s in rng.sample(LABELLED, rng.randint(1, 5)):
            if rng.random() < 0.3:
                s = rng.choice(PREFIXES) + s[0].lower() + s[1:]
            if rng.random() < 0.2:
                s = s[:rng.randint(1, len(s))]
            parts.append(s)
        text = rng.choice((" ", "  ", ", and ", "; ", " so ", "\n")).join(parts)
        out.append((OPENING if rng.random() < 0.5 else "") + (text.upper() if rng.random() < 0.05 else text))
    return out


def test_fast_path_reads_every_text_as_the_plain_one():
    texts = LABELLED + generated() + distinct_strategies(0, 300).to_pylist() + LABELLED  # repeats share the caches
    index, readings = read_commands_many(texts)
    assert len(index) == len(texts)
    for text, i in zip(texts, index):
        assert readings[i] == read_commands(text), text
    assert len(readings) < len(set(texts))  # texts that read the same share one reading


def test_every_cue_match_starts_with_a_cue_word():
    """What lets the fast path skip a clause with no cue word: every cue found starts where one does."""
    seen = 0
    for text in LABELLED + generated(seed=1) + distinct_strategies(10_000, 300).to_pylist():
        for clause, _ in clauses(body(text)):
            for cue in COMMAND_CUES:
                for m in cue.regex.finditer(clause):
                    seen += 1
                    assert lexicon._CUE_START_RE.match(clause, m.start()), (cue.name, clause)
    assert seen > 1000


def test_caches_are_bounded(monkeypatch):
    monkeypatch.setattr(lexicon, "_CACHE_MAX", 4)
    texts = generated(60, seed=2)
    index, readings = read_commands_many(texts)
    assert [readings[i] for i in index] == [read_commands(t) for t in texts]


def test_bench_distinct_strategies_differ_frame_by_frame():
    """bench.evaluate --distinct-texts: a text of its own per frame, 30-50 words after the opening."""
    texts = distinct_strategies(123_456, 20_000).to_pylist()
    assert len(set(texts)) == len(texts)
    words = [len(body(t).split()) for t in texts]
    assert min(words) >= 30 and max(words) <= 50


def test_sentences_split_in_duckdb_read_as_the_plain_path():
    """contradictions' text_readings: DuckDB splits printable-ASCII texts into sentences, Python the others."""
    odd = ["Turn\tleft.\nSlow down!", "WHEN DRIVING IN THE CURRENT SCENARIO, x: Brake hard.", "  when driving in the "
           "current scenario : keep the lane;  then  turn right ?", "Turn left. ", "İf you turn left, slow down.",
           "Keep lane\u00a0and brake.", "Stop.  .  ;Speed up", "when driving in the current scenario2: turn left",
           "Turn left\u3002Slow down.", "."]
    texts = LABELLED + generated(seed=3) + distinct_strategies(77, 300).to_pylist() + odd
    con = duckdb.connect()
    con.register("texts_in", pa.table({"text_id": list(range(len(texts))), "t": pa.array(texts, pa.string())}))
    con.execute("CREATE TEMP TABLE texts AS SELECT * FROM texts_in")
    by_text, readings = text_readings(con, "texts")
    got = dict(zip(by_text.column("text_id").to_pylist(), by_text.column("rd").to_pylist()))
    assert sorted(got) == list(range(len(texts)))
    for i, text in enumerate(texts):
        assert readings[got[i]] == read_commands(text), text
