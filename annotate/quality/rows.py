"""The rows every quality figure reads: one pass over a store, kept in a DuckDB temp table.

The ``annotations`` view's newest-wins window is what costs on a large store (its sort carries
every column asked for through it), so it is asked for one thing only: where the shadowed rows
are (``shard``, ``shard_row``; few, usually none). The rows table is then one window-free scan of
``annotations_all`` without those rows: the same current rows, at a fraction of the cost (measured
here on 2M rows: 4.4 s of CPU against 8.7 s through the window).
:class:`QualityRows` materialises, for the evaluated sets, the columns of :data:`ROW_COLUMNS` (plus the reference's, when ``realad eval`` joins one), and each
figure family (health, contradictions, flicker, grounding) is then a GROUP BY or a window over
that table; its text work is done once per *distinct* strategy (``text_id``, a 64-bit hash of the
text), which is what a collapsed store has few of. ``close()`` drops it (``contextlib.closing``).

Columns (:data:`ROW_COLUMNS`): ``annotation_set``, ``key``, ``source``, ``text_id`` (a 64-bit hash
of the strategy text: the texts themselves are in :meth:`QualityRows.texts`), ``has_text``,
``strategy_valid``,
``command_valid``, the four categories (null where the command is invalid), ``scene`` and
``ord`` (the frame's place in time: a 64-bit hash of nuScenes ``meta.scene_token`` or Bench2Drive
``meta.clip``, and ``meta.timestamp`` or ``meta.frame_idx``; null for sources without an order),
``strategy_finish`` / ``command_finish`` (the last attempt's finish reason: ``stop``, ``length``
or null where the backend did not say), ``strategy_cut`` (attempts of the strategy that
``max_new_tokens`` cut) and ``shard`` / ``shard_row`` (where the row is stored: what
:meth:`store.Store.embeddings_at` reads a few rows' embeddings by).
"""
from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from schemas import CATEGORIES
from store import Store

_COUNTER = itertools.count()

ROW_COLUMNS: tuple[str, ...] = ("annotation_set", "key", "source", "text_id", "has_text", "strategy_valid",
                                "command_valid", *CATEGORIES, "scene", "ord", "strategy_finish", "command_finish",
                                "strategy_cut", "shard", "shard_row")


def row_select(alias: str = "a") -> str:
    """The SELECT list of :data:`ROW_COLUMNS` over rows of ``annotations_all`` aliased ``alias``, whose
    meta was read once into ``{alias}._m`` (:data:`META_PATHS`)."""
    a = alias
    cats = ", ".join(f"CASE WHEN {a}.command_valid THEN {a}.{c}::VARCHAR END AS {c}" for c in CATEGORIES)
    scene = f"coalesce({a}._m[1], {a}._m[2])"
    return (f"{a}.annotation_set::VARCHAR AS annotation_set, {a}.key, {a}.source::VARCHAR AS source, "
            f"(hash({a}.strategy_text) >> 1)::BIGINT AS text_id, {a}.strategy_text IS NOT NULL AS has_text, "
            f"{a}.strategy_valid, {a}.command_valid, {cats}, "
            f"CASE WHEN {scene} IS NOT NULL THEN (hash({scene}) >> 1)::BIGINT END AS scene, "
            f"TRY_CAST(coalesce({a}._m[3], {a}._m[4]) AS BIGINT) AS ord, {a}.strategy_finish[-1] AS strategy_finish, "
            f"{a}.command_finish[-1] AS command_finish, "
            f"len(list_filter({a}.strategy_finish, lambda f: f = 'length')) AS strategy_cut, {a}.shard, {a}.shard_row")


def storage_order(table: pa.Table, *also: np.ndarray) -> np.ndarray:
    """Row order of ``table`` (with ``shard`` and ``shard_row`` columns) by where the rows are stored, then
    by ``also`` (integer keys): a fixed order sorted on integers, not on a million key strings."""
    if table.num_rows == 0:
        return np.zeros(0, dtype=np.int64)
    shard = pc.dictionary_encode(table.column("shard")).combine_chunks()
    rank = pc.rank(shard.dictionary, sort_keys="ascending").to_numpy()[shard.indices.to_numpy()]
    return np.lexsort((*reversed(also), table.column("shard_row").to_numpy(), rank))


#: The columns of ``annotations_all`` the rows table is made of.
_SOURCE_COLUMNS = ("annotation_set", "key", "source", "strategy_text", "strategy_valid", "command_valid", *CATEGORIES,
                   "meta", "strategy_finish", "command_finish", "shard", "shard_row")

#: What ``meta`` says of a frame's place in time: nuScenes scene and timestamp, Bench2Drive clip and frame.
META_PATHS = ("$.scene_token", "$.clip", "$.timestamp", "$.frame_idx")


class QualityRows:
    """The evaluated sets' rows, materialised once (see the module docstring).

    ``table`` names the temp table; ``extra`` adds SELECT items (``realad eval`` adds the
    reference's columns through ``joins``, e.g. ``LEFT JOIN ref AS r ON a.key = r.key``).
    :meth:`texts` gives a set's distinct strategies (made once per set, shared by the sections).
    """

    def __init__(self, st: Store, ids: Sequence[str], *, extra: str = "", joins: str = "") -> None:
        self.st, self.ids = st, list(ids)
        self.table = f"_realad_quality_rows_{next(_COUNTER)}"
        self._texts: dict[str, str] = {}
        paths = ", ".join(f"'{p}'" for p in META_PATHS)
        self._shadowed = f"{self.table}_shadowed"
        every = set(self.ids) >= {s["id"] for s in st.annotation_sets()}  # no set filter: it costs a scan its pruning
        sets, params = ("TRUE", None) if every else ("list_contains($ids, annotation_set)", {"ids": self.ids})
        # the newest-wins window, for where the shadowed rows are (few, usually none): only this needs it
        st.execute(f"CREATE OR REPLACE TEMP TABLE {self._shadowed} AS SELECT shard, shard_row FROM annotations_all "
                   f"WHERE shadowed AND {sets}", params)
        cols = ", ".join(_SOURCE_COLUMNS)  # never `shadowed`: naming it would bring the window back
        st.execute(f"CREATE OR REPLACE TEMP TABLE {self.table} AS SELECT {row_select()}"
                   f"{', ' + extra if extra else ''} FROM (SELECT {cols}, json_extract_string(meta, [{paths}]) AS _m "
                   f"FROM annotations_all AS x WHERE {sets} AND NOT EXISTS "
                   f"(SELECT 1 FROM {self._shadowed} AS s WHERE s.shard = x.shard AND s.shard_row = x.shard_row)) AS a "
                   f"{joins}", params)

    def texts(self, set_id: str) -> str:
        """A temp table of the set's distinct strategies: ``text_id``, ``t`` (the text), ``n`` (frames),
        ``k`` (the smallest key that has it), ``valid``, and where that row is stored (``shard``, ``shard_row``)."""
        if set_id not in self._texts:
            name = f"{self.table}_texts_{len(self._texts)}"
            # the texts come from the shards without the newest-wins window (what any row of a text_id says
            # is that text), the counts from the current rows
            self.st.execute(
                f"CREATE OR REPLACE TEMP TABLE {name} AS SELECT c.*, w.t FROM (SELECT text_id, count(*) AS n, "
                "min(key) AS k, bool_or(strategy_valid) AS valid, arg_min(shard, key) AS shard, "
                f"arg_min(shard_row, key) AS shard_row FROM {self.table} WHERE annotation_set = $s GROUP BY text_id) AS c "
                "LEFT JOIN (SELECT (hash(strategy_text) >> 1)::BIGINT AS text_id, any_value(strategy_text) AS t "
                "FROM annotations_all WHERE annotation_set = $s GROUP BY 1) AS w USING (text_id)", {"s": set_id})
            self._texts[set_id] = name
        return self._texts[set_id]

    def close(self) -> None:
        for name in [*self._texts.values(), self._shadowed, self.table]:
            self.st.execute(f"DROP TABLE IF EXISTS {name}")


__all__ = ["ROW_COLUMNS", "QualityRows", "row_select", "storage_order"]
