"""Strategy health: is the strategy text (what SRI feeds the planner) a real answer?

Per annotation set, over its current rows (one row per key), from the rows table of
:mod:`annotate.quality.rows`; the text work runs once per distinct strategy text:

- **empty or placeholder**: no text at all, a body (the text after the template's colon) with no
  word of two letters, a placeholder (:data:`PLACEHOLDERS`: "...", "n/a", "[strategy]", "your
  answer here", ...), or a copy of the prompt (a run of :data:`PROMPT_COPY_WORDS` consecutive words
  of the set's strategy prompt);
- **length**: words of the body per frame (min, 5th, 25th, 50th, 75th, 95th percentile, max,
  mean); outliers are frames outside the fences Q1 - 3 x IQR and Q3 + 3 x IQR, with the IQR taken
  as at least :data:`MIN_IQR_WORDS` words (so a store of one template does not call every other
  length an outlier);
- **loops** (degenerate repetition): bodies of at least :data:`LOOP_MIN_WORDS` words whose word
  4-grams repeat: 1 - distinct / total 4-grams >= :data:`LOOP_REPEAT_SHARE` (rep-4 of Welleck et
  al., 2020; ordinary prose stays under 0.1, a generation loop climbs toward 1), with the most
  repeated 4-gram and its count as the example;
- **truncated**: frames whose kept strategy answer (the last attempt) ended because it reached
  ``max_new_tokens`` (finish reason ``length``, recorded per attempt since schema version 2),
  frames with any attempt cut, and frames whose backend gave no finish reason (``unknown``);
- **template collapse**: distinct texts, the share of frames covered by the 10 most common
  strategies (each with its count and an example key), the share of frames whose exact text
  another frame has, and the share whose strategy has another frame's within cosine >=
  :data:`annotate.quality.neardup.THRESHOLD` (0.98) on the stored embeddings (identical texts
  included; distinct texts compared by :func:`annotate.quality.neardup.near_duplicates`, never an
  N x N matrix).

Flagged frames by key and reason (in storage order): ``empty``, ``placeholder``, ``prompt_copy``,
``loop``, ``short``, ``long``, ``truncated`` and ``near_duplicate``.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from annotate.quality.neardup import THRESHOLD, near_duplicates
from annotate.quality.rows import QualityRows, storage_order

PLACEHOLDERS: tuple[str, ...] = (
    "n/a", "na", "none", "null", "nil", "unknown", "todo", "tbd", "placeholder", "answer", "strategy", "your answer",
    "your answer here", "your strategy", "your strategy here", "thinking process", "same as above", "as above",
    "see above", "lorem ipsum", "no answer", "i don't know", "i do not know", "i cannot answer", "sorry",
)
PROMPT_COPY_WORDS = 8
MIN_IQR_WORDS = 2.0
FENCE_IQRS = 3.0
LOOP_MIN_WORDS = 12
LOOP_REPEAT_SHARE = 0.5
TOP_STRATEGIES = 10
EXAMPLES = 5
REASONS = ("empty", "placeholder", "prompt_copy", "loop", "short", "long", "truncated", "near_duplicate")

#: The body of a strategy in SQL: the text after the paper's template opening, lower-cased.
_BODY_SQL = ("trim(lower(regexp_replace(coalesce({t}, ''), "
             "'^\\s*when driving in the current scenario[^:\uff1a]*[:\uff1a]', '', 'i')))")


def _prompt_windows(prompt: str | None) -> list[str]:
    """Every run of PROMPT_COPY_WORDS consecutive words of ``prompt`` (lower-case, punctuation dropped)."""
    if not prompt:
        return []
    words = re.findall(r"[a-z0-9']+", prompt.lower())
    return sorted({" ".join(words[i:i + PROMPT_COPY_WORDS]) for i in range(len(words) - PROMPT_COPY_WORDS + 1)})


@dataclass
class Health:
    """The health figures of one annotation set (see the module docstring); ``flagged`` maps a
    reason to the keys it flags (an Arrow string array)."""

    frames: int
    empty: int
    placeholder: int
    prompt_copy: int
    length: dict[str, Any]
    loops: int
    truncated: dict[str, int]
    collapse: dict[str, Any]
    examples: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    flagged: dict[str, pa.Array] = field(default_factory=dict)  # empty when asked without frames
    counts: dict[str, int] = field(default_factory=dict)  # frames flagged per reason

    def share(self, n: int) -> float | None:
        return n / self.frames if self.frames else None

    def to_dict(self, keys: bool = True) -> dict[str, Any]:
        out = {"frames": self.frames,
               **{k: {"count": getattr(self, k), "share": self.share(getattr(self, k))}
                  for k in ("empty", "placeholder", "prompt_copy", "loops")},
               "length": self.length, "truncated": dict(self.truncated, share=self.share(self.truncated["final"])),
               "collapse": self.collapse, "examples": self.examples,
               "flagged_counts": {r: self.counts.get(r, 0) for r in REASONS}}
        if keys and self.flagged:
            out["flagged"] = {r: self.flagged[r].to_pylist() for r in REASONS if r in self.flagged}
        return out


def _weighted_percentiles(values: np.ndarray, weights: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """Percentiles (nearest rank) of ``values`` each counted ``weights`` times (``weights`` sum above 0)."""
    order = np.argsort(values, kind="stable")
    v, cum = values[order], np.cumsum(weights[order])
    total = cum[-1]
    return [float(v[min(len(v) - 1, int(np.searchsorted(cum, q / 100 * total, side="left")))]) for q in qs]


def health(rows: QualityRows, set_id: str, *, prompt: str | None = None, embeddings: bool = True,
           frames: bool = True) -> Health:
    """The health of ``set_id`` from the evaluated rows (:class:`annotate.quality.rows.QualityRows`);
    ``frames=False`` gives the counts and examples without listing every flagged key.

    ``prompt``: the set's strategy prompt text (for the prompt-copy check; None skips it).
    ``embeddings=False`` skips the near-duplicate search (exact duplicates are still counted).
    """
    st, rows_table, p = rows.st, rows.table, {"s": set_id}
    body = _BODY_SQL.format(t="t")
    windows = _prompt_windows(prompt)
    con = st.connection()
    copy_sql = "false"
    if windows:
        con.register("_realad_prompt_windows", pa.table({"win": windows}))
        copy_sql = (f"list_has_any(list_transform(range(1, len(w) - {PROMPT_COPY_WORDS - 2}), "
                    f"lambda i: array_to_string(w[i:i+{PROMPT_COPY_WORDS - 1}], ' ')), "
                    "(SELECT list(win) FROM _realad_prompt_windows))")
    placeholders = ", ".join("'" + x.replace("'", "''") + "'" for x in PLACEHOLDERS)
    try:
        texts = st.sql(f"""
            WITH b AS (SELECT *, {body} AS body FROM {rows.texts(set_id)}),
                 c AS (SELECT *, trim(regexp_replace(body, '[^a-z0-9'']+', ' ', 'g')) AS clean FROM b),
                 w AS (SELECT *, CASE WHEN clean = '' THEN [] ELSE string_split(clean, ' ') END AS w FROM c)
            SELECT text_id, t, n, k, valid, shard, shard_row, len(w) AS words,
                   t IS NULL OR NOT regexp_matches(body, '[a-z]{{2}}') AS empty,
                   trim(body, ' .…!?"''`*-_:()[]<>') IN ({placeholders}) OR regexp_full_match(body, '[\\[<(].{{0,40}}[\\]>)]')
                       AS placeholder,
                   {copy_sql} AS prompt_copy,
                   CASE WHEN len(w) >= {LOOP_MIN_WORDS} AND list_unique(w) <= {1 - LOOP_REPEAT_SHARE} * (len(w) - 3) + 4
                        THEN 1 - list_unique(list_transform(range(1, len(w) - 2),
                                                            lambda i: w[i] || ' ' || w[i+1] || ' ' || w[i+2] || ' ' || w[i+3]))
                                 / (len(w) - 3)
                        ELSE 0 END AS rep4
            FROM w ORDER BY k NULLS FIRST""")  # a fixed order: ties in the examples fall the same way every time
        # rep4 is computed only where it can reach LOOP_REPEAT_SHARE (0 elsewhere: it is read only for loops):
        # each distinct word but the last three opens a distinct 4-gram, so distinct words <= distinct 4-grams + 3
        cut = st.sql(f"SELECT count(*) FILTER (WHERE strategy_finish = 'length') AS final, "
                     f"count(*) FILTER (WHERE strategy_cut > 0) AS any_attempt, "
                     f"count(*) FILTER (WHERE strategy_finish IS NULL AND has_text) AS unknown "
                     f"FROM {rows_table} WHERE annotation_set = $s", p).to_pylist()[0]
    finally:
        if windows:
            con.unregister("_realad_prompt_windows")
    n = texts.column("n").to_numpy().astype(np.int64)
    n_frames = int(n.sum())
    words = texts.column("words").to_numpy().astype(np.float64)
    empty = texts.column("empty").to_numpy(zero_copy_only=False).astype(bool)
    placeholder = texts.column("placeholder").to_numpy(zero_copy_only=False).astype(bool) & ~empty
    copy = texts.column("prompt_copy").to_numpy(zero_copy_only=False).astype(bool) & ~empty & ~placeholder
    rep4 = texts.column("rep4").to_numpy().astype(np.float64)
    loop = rep4 >= LOOP_REPEAT_SHARE
    has_words = ~empty
    if n[has_words].sum():
        pcts = _weighted_percentiles(words[has_words], n[has_words], (0, 5, 25, 50, 75, 95, 100))
        q1, q3 = pcts[2], pcts[4]
        iqr = max(q3 - q1, MIN_IQR_WORDS)
        low, high = q1 - FENCE_IQRS * iqr, q3 + FENCE_IQRS * iqr
        mean = float((words[has_words] * n[has_words]).sum() / n[has_words].sum())
    else:  # no text at all: no length (None, not NaN: the figures are JSON)
        pcts, low, high, mean = [None] * 7, -np.inf, np.inf, None
    short = has_words & (words < low)
    long = has_words & (words > high)
    length = {"min": pcts[0], "p5": pcts[1], "p25": pcts[2], "median": pcts[3], "p75": pcts[4], "p95": pcts[5],
              "max": pcts[6], "mean": mean, "low_fence": low if pcts[0] is not None else None,
              "high_fence": high if pcts[0] is not None else None, "short": int(n[short].sum()),
              "long": int(n[long].sum())}

    # template collapse
    order = np.argsort(-n, kind="stable")
    t_col, k_col = texts.column("t").combine_chunks(), texts.column("k").combine_chunks()
    top = [{"text": t_col[int(i)].as_py(), "frames": int(n[i]), "example_key": k_col[int(i)].as_py()}
           for i in order[:TOP_STRATEGIES] if not empty[i]]
    repeated = n > 1
    near = np.zeros(len(n), dtype=bool)
    neighbours: list[dict[str, Any]] = []
    method = "exact duplicates only"
    valid = texts.column("valid").to_numpy(zero_copy_only=False).astype(bool) & has_words
    if embeddings and valid.sum() >= 2:
        idx = np.flatnonzero(valid)
        take = pa.array(idx)
        emb = st.embeddings_at(texts.column("shard").take(take).to_pylist(),
                               texts.column("shard_row").take(take).to_numpy())  # one row per distinct text
        ok = np.ones(len(emb), dtype=bool)  # zero rows (null embeddings) take no part; no (U, D) temporary
        for start in range(0, len(emb), 1 << 16):
            ok[start:start + (1 << 16)] = (emb[start:start + (1 << 16)] != 0).any(axis=1)
        idx = idx[ok]
        found = near_duplicates(emb if ok.all() else emb[ok], overwrite=True)  # one (U, D) array in memory, not three
        del emb
        near[idx[found.has]] = True
        method = found.method
        best = np.argsort(-found.similarity, kind="stable")[:EXAMPLES]
        neighbours = [{"key": k_col[int(idx[i])].as_py(), "text": t_col[int(idx[i])].as_py(),
                       "neighbour_key": k_col[int(idx[found.neighbour[i]])].as_py(),
                       "neighbour_text": t_col[int(idx[found.neighbour[i]])].as_py(),
                       "cosine": float(found.similarity[i])} for i in best if found.has[i]]
    dup = repeated & has_words
    near_any = (dup | near) & has_words
    collapse = {"distinct": int(has_words.sum()), "frames_with_text": int(n[has_words].sum()),
                "top10_share": (sum(x["frames"] for x in top) / n_frames) if n_frames else None,
                "top": top, "exact_duplicate_share": (int(n[dup].sum()) / n_frames) if n_frames else None,
                "near_duplicate_share": (int(n[near_any].sum()) / n_frames) if n_frames else None,
                "near_threshold": THRESHOLD, "method": method}

    # examples: the worst of each kind
    def ex(mask: np.ndarray, score: np.ndarray, extra=None) -> list[dict[str, Any]]:
        pick = np.flatnonzero(mask)
        pick = pick[np.argsort(-score[pick], kind="stable")][:EXAMPLES]
        return [{"key": k_col[int(i)].as_py(), "text": t_col[int(i)].as_py(), "frames": int(n[i]),
                 **(extra(int(i)) if extra else {})} for i in pick]

    examples = {
        "empty": ex(empty, n.astype(float)), "placeholder": ex(placeholder, n.astype(float)),
        "prompt_copy": ex(copy, n.astype(float)),
        "loop": ex(loop, rep4, lambda i: {"repeat_share": rep4[i], **_top_ngram(t_col[i].as_py())}),
        "short": ex(short, -words, lambda i: {"words": int(words[i])}),
        "long": ex(long, words, lambda i: {"words": int(words[i])}),
        "near_duplicate": neighbours,
    }

    # keys: one more scan of the rows table for the flagged texts and the cut answers
    text_flags = {"empty": empty, "placeholder": placeholder, "prompt_copy": copy, "loop": loop, "short": short,
                  "long": long, "near_duplicate": near_any}
    counts = {r: int(n[m].sum()) for r, m in text_flags.items()} | {"truncated": int(cut["final"])}
    flagged: dict[str, pa.Array] = {}
    if frames:
        ids = texts.column("text_id").combine_chunks()
        masks = {r: ids.filter(pa.array(m)) for r, m in text_flags.items() if m.any()}
        wanted = pa.concat_arrays(list(masks.values())) if masks else pa.array([], ids.type)
        con.register("_realad_flagged_texts", pa.table({"text_id": wanted}))
        try:
            hits = st.sql(f"SELECT key, text_id, strategy_finish = 'length' AS cut, shard, shard_row FROM {rows_table} "
                          f"WHERE annotation_set = $s AND (text_id IN (SELECT text_id FROM _realad_flagged_texts) "
                          "OR strategy_finish = 'length')", p)
            hits = hits.take(pa.array(storage_order(hits)))
        finally:
            con.unregister("_realad_flagged_texts")
        for reason, tid in masks.items():
            flagged[reason] = hits.column("key").filter(pc.is_in(hits.column("text_id"), value_set=tid)).combine_chunks()
        flagged["truncated"] = hits.column("key").filter(pc.fill_null(hits.column("cut"), False)).combine_chunks()
        cut_keys = flagged["truncated"][:EXAMPLES].to_pylist()
    else:
        cut_keys = st.sql(f"SELECT key FROM {rows_table} WHERE annotation_set = $s AND strategy_finish = 'length' "
                          f"ORDER BY shard, shard_row LIMIT {EXAMPLES}", p).column("key").to_pylist()
    truncated = {"final": int(cut["final"]), "any_attempt": int(cut["any_attempt"]), "unknown": int(cut["unknown"])}
    examples["truncated"] = [{"key": k} for k in cut_keys]
    return Health(n_frames, int(n[empty].sum()), int(n[placeholder].sum()), int(n[copy].sum()), length,
                  int(n[loop].sum()), truncated, collapse, examples, flagged, counts)


def _top_ngram(text: str | None, size: int = 4) -> dict[str, Any]:
    """The most repeated word ``size``-gram of a text and its count (for a loop's example)."""
    words = re.findall(r"[a-z0-9']+", (text or "").lower())
    counts: dict[str, int] = {}
    for i in range(len(words) - size + 1):
        g = " ".join(words[i:i + size])
        counts[g] = counts.get(g, 0) + 1
    if not counts:
        return {"ngram": None, "repeats": 0}
    g = max(counts, key=counts.get)
    return {"ngram": g, "repeats": counts[g]}


__all__ = ["Health", "LOOP_REPEAT_SHARE", "PLACEHOLDERS", "REASONS", "health"]
