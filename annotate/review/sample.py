"""The frames a review page asks a person to judge: a seeded sample, stratified so rare cases are seen.

``realad report --review N`` draws ``N`` cards (annotation set, key) from the frames whose command
is valid (an invalid answer is already listed among the failures, with its raw text). The strata are
each set and, within it, how the frame stands against the motion reference (the one given to the
report, else the one the store keeps): ``disagrees`` (some command differs from a stated reference
value), ``agrees`` or ``no_reference``. The ``N`` cards are shared equally between the sets, then
between a set's strata; a stratum with fewer frames than its share gives the rest to the others
(so 5% of disagreeing frames still get a third of a set's cards, and are seen). Within a stratum
the draw is the report's seeded hash order (``ORDER BY hash(key || ':' || seed)``): the same store,
``N`` and seed give the same cards, and two sets share keys where they can. The cards are shown in
one seeded order across strata, so a reviewer does not judge every disagreement in a row.

Because rare strata are over-drawn, the share judged right on a page is of the sample, not of the
set: :func:`ReviewSample.strata` says how many frames each stratum holds and how many were drawn,
and ``realad eval --human`` gives its figures per stratum too.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import pyarrow as pa

from annotate.evaluate import check_reference, stored_reference
from schemas import CATEGORIES
from schemas.errors import RealadError
from store import Store
from store.references import reference_path

STRATA: tuple[str, ...] = ("disagrees", "agrees", "no_reference")
_REF = "_realad_review_reference"
_ROWS = "_realad_review_rows"


class ReviewSampleError(RealadError, ValueError):
    """A review sample that cannot be drawn as asked (a negative number of cards)."""


@dataclass(frozen=True)
class Card:
    """One frame of one set to review."""

    annotation_set: str
    key: str
    stratum: str  # one of STRATA


@dataclass
class ReviewSample:
    """The cards drawn, in the order the page shows them, and the strata they came from."""

    cards: list[Card]
    seed: int
    asked: int
    #: per set, per stratum: {"frames": held, "drawn": in the sample}
    strata: dict[str, dict[str, dict[str, int]]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "asked": self.asked, "drawn": len(self.cards), "strata": self.strata}


def allocate(sizes: Sequence[int], n: int) -> list[int]:
    """``n`` draws shared as equally as the ``sizes`` allow (none over its size; earlier ones get the
    remainder), e.g. ``allocate([2, 50, 50], 30) == [2, 14, 14]``."""
    take = [0] * len(sizes)
    left = min(n, sum(sizes))
    open_ = [i for i, s in enumerate(sizes) if s > 0]
    while left > 0 and open_:
        share, extra = divmod(left, len(open_))
        for j, i in enumerate(open_):
            add = min(sizes[i] - take[i], share + (1 if j < extra else 0))
            take[i] += add
            left -= add
        open_ = [i for i in open_ if take[i] < sizes[i]]
    return take


def _stratum_sql(with_reference: bool) -> str:
    if not with_reference:
        return "'no_reference'"
    stated = " OR ".join(f"r.{c} IS NOT NULL" for c in CATEGORIES)
    differs = " OR ".join(f"(r.{c} IS NOT NULL AND a.{c}::VARCHAR <> r.{c})" for c in CATEGORIES)
    return (f"CASE WHEN r.key IS NULL OR NOT ({stated}) THEN 'no_reference' WHEN {differs} THEN 'disagrees' "
            "ELSE 'agrees' END")


def draw_sample(st: Store, n: int, *, seed: int = 0, sets: Sequence[str] | None = None,
                reference: pa.Table | None = None) -> ReviewSample:
    """Up to ``n`` cards of ``sets`` (default: every set), stratified as the module says.

    ``reference``: a checked reference table (``key`` and the four categories); None: the one the
    store keeps, if any, else none (every frame is ``no_reference``).
    """
    if n < 0:
        raise ReviewSampleError(f"--review must be >= 0 cards, got {n}")
    chosen = list(dict.fromkeys(st.resolve_set(s) for s in sets)) if sets else [s["id"] for s in st.annotation_sets()]
    if reference is None and reference_path(st.root).is_file():
        reference = stored_reference(st)[0]
    con = st.connection()
    salt = f":{int(seed)}"
    if reference is not None:
        con.register(_REF, check_reference(reference))
    try:
        join = f"LEFT JOIN {_REF} r ON a.key = r.key" if reference is not None else ""
        st.execute(f"CREATE OR REPLACE TEMP TABLE {_ROWS} AS SELECT a.annotation_set::VARCHAR AS s, a.key, "
               f"{_stratum_sql(reference is not None)} AS stratum FROM annotations a {join} "
               "WHERE a.command_valid AND a.annotation_set IN (SELECT unnest($sets))", {"sets": chosen})
    finally:
        if reference is not None:
            con.unregister(_REF)
    try:
        counts = {(r["s"], r["stratum"]): r["n"] for r in
                  st.sql(f"SELECT s, stratum, count(*) AS n FROM {_ROWS} GROUP BY ALL").to_pylist()}
        per_set = allocate([sum(v for (s, _), v in counts.items() if s == sid) for sid in chosen], n)
        quota = {}
        for sid, k in zip(chosen, per_set):
            for stratum, q in zip(STRATA, allocate([counts.get((sid, x), 0) for x in STRATA], k)):
                quota[(sid, stratum)] = q
        quotas = pa.table({"s": [s for s, _ in quota], "stratum": [x for _, x in quota],
                           "q": list(quota.values())})
        con.register("_realad_review_quota", quotas)
        try:
            drawn = st.sql(
                f"WITH ranked AS (SELECT *, row_number() OVER (PARTITION BY s, stratum ORDER BY hash(key || $salt), "
                f"key) AS rn FROM {_ROWS}) SELECT ranked.s, key, ranked.stratum FROM ranked JOIN _realad_review_quota q "
                "ON ranked.s = q.s AND ranked.stratum = q.stratum WHERE rn <= q.q "
                "ORDER BY hash(key || $salt || ranked.s), key, ranked.s", {"salt": salt}).to_pylist()
        finally:
            con.unregister("_realad_review_quota")
    finally:
        st.execute(f"DROP TABLE IF EXISTS {_ROWS}")
    cards = [Card(r["s"], r["key"], r["stratum"]) for r in drawn]
    strata = {sid: {x: {"frames": counts.get((sid, x), 0), "drawn": quota.get((sid, x), 0)} for x in STRATA
                    if counts.get((sid, x), 0)} for sid in chosen}
    return ReviewSample(cards, int(seed), int(n), strata)
