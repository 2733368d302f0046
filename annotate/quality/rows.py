"""The rows every quality figure reads: one pass over a store, kept in a DuckDB temp table.

The ``annotations`` view's newest-wins window is what costs on a large store (about 20 s for 2M
rows here), so it is paid once: :class:`QualityRows` materialises, for the evaluated sets, the
columns of :data:`ROW_COLUMNS` (plus the reference's, when ``realad eval`` joins one), and each
figure family (health, contradictions, flicker, grounding) is then a GROUP BY or a window over
that table; its text work is done once per *distinct* strategy (``text_id``, a 64-bit hash of the
text), which is what a collapsed store has few of. ``close()`` drops it (``contextlib.closing``).

Columns (:data:`ROW_COLUMNS`): ``annotation_set``, ``key``, ``source``, ``strategy_text``,
``text_id``, ``strategy_valid``,
``command_valid``, the four categories (null where the command is invalid), ``scene`` and
``ord`` (the frame's place in time: nuScenes ``meta.scene_token`` and ``meta.timestamp``,
Bench2Drive ``meta.clip`` and ``meta.frame_idx``; null for sources without an order),
``strategy_finish`` / ``command_finish`` (the last attempt's finish reason: ``stop``, ``length``
or null where the backend did not say), ``strategy_cut`` (attempts of the strategy that
``max_new_tokens`` cut) and ``shard`` / ``shard_row`` (where the row is stored: what
:meth:`store.Store.embeddings_at` reads a few rows' embeddings by).
"""
from __future__ import annotations

import itertools
from collections.abc import Sequence

from schemas import CATEGORIES
from store import Store

_COUNTER = itertools.count()

ROW_COLUMNS: tuple[str, ...] = ("annotation_set", "key", "source", "strategy_text", "text_id", "strategy_valid",
                                "command_valid", *CATEGORIES, "scene", "ord", "strategy_finish", "command_finish",
                                "strategy_cut", "shard", "shard_row")


def _has_columns(st: Store, *names: str) -> bool:
    cols = set(st.sql("SELECT column_name FROM (DESCRIBE annotations)").column("column_name").to_pylist())
    return all(n in cols for n in names)


def row_select(st: Store, alias: str = "a") -> str:
    """The SELECT list of :data:`ROW_COLUMNS` over the ``annotations`` view aliased ``alias``."""
    a = alias
    cats = ", ".join(f"CASE WHEN {a}.command_valid THEN {a}.{c}::VARCHAR END AS {c}" for c in CATEGORIES)
    if _has_columns(st, "strategy_finish", "command_finish"):
        finish = (f"{a}.strategy_finish[-1] AS strategy_finish, {a}.command_finish[-1] AS command_finish, "
                  f"len(list_filter({a}.strategy_finish, lambda f: f = 'length')) AS strategy_cut")
    else:  # a store written before finish reasons were recorded
        finish = "NULL::VARCHAR AS strategy_finish, NULL::VARCHAR AS command_finish, 0 AS strategy_cut"
    return (f"{a}.annotation_set::VARCHAR AS annotation_set, {a}.key, {a}.source::VARCHAR AS source, "
            f"{a}.strategy_text, (hash({a}.strategy_text) >> 1)::BIGINT AS text_id, {a}.strategy_valid, {a}.command_valid, {cats}, "
            f"coalesce(json_extract_string({a}.meta, '$.scene_token'), json_extract_string({a}.meta, '$.clip')) AS scene, "
            f"coalesce(TRY_CAST(json_extract({a}.meta, '$.timestamp') AS BIGINT), "
            f"TRY_CAST(json_extract({a}.meta, '$.frame_idx') AS BIGINT)) AS ord, {finish}")


class QualityRows:
    """The evaluated sets' rows, materialised once (see the module docstring).

    ``table`` names the temp table; ``extra`` adds SELECT items (``realad eval`` adds the
    reference's columns through ``joins``, e.g. ``LEFT JOIN ref AS r ON a.key = r.key``).
    """

    def __init__(self, st: Store, ids: Sequence[str], *, extra: str = "", joins: str = "") -> None:
        self.st, self.ids = st, list(ids)
        self.table = f"_realad_quality_rows_{next(_COUNTER)}"
        st.execute(f"CREATE OR REPLACE TEMP TABLE {self.table} AS SELECT {row_select(st)}, a.shard, a.shard_row"
               f"{', ' + extra if extra else ''} FROM annotations_all AS a {joins} "
               "WHERE NOT a.shadowed AND list_contains($ids, a.annotation_set)", {"ids": self.ids})

    def close(self) -> None:
        self.st.execute(f"DROP TABLE IF EXISTS {self.table}")


__all__ = ["ROW_COLUMNS", "QualityRows", "row_select"]
