"""The rows every quality figure reads: one pass over a store, kept in a DuckDB temp table.

The ``annotations`` view's newest-wins window is what costs on a large store (about 20 s for 2M
rows here), so it is paid once, and only for light columns: the long ones (the strategy text,
hashed; the meta JSON) are read in a window-free scan of the same rows and joined by where each
row is stored (``shard``, ``shard_row``), which keeps them out of the window's sort.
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


def row_select(alias: str = "a", heavy: str = "h") -> str:
    """The SELECT list of :data:`ROW_COLUMNS`: the light columns from the current rows aliased ``alias``,
    the heavy ones (:data:`HEAVY_SELECT`) from ``heavy``."""
    a, h = alias, heavy
    cats = ", ".join(f"CASE WHEN {a}.command_valid THEN {a}.{c}::VARCHAR END AS {c}" for c in CATEGORIES)
    scene = f"coalesce({h}._m[1], {h}._m[2])"
    return (f"{a}.annotation_set::VARCHAR AS annotation_set, {a}.key, {a}.source::VARCHAR AS source, "
            f"{h}.text_id, {h}.has_text, {a}.strategy_valid, {a}.command_valid, {cats}, "
            f"CASE WHEN {scene} IS NOT NULL THEN (hash({scene}) >> 1)::BIGINT END AS scene, "
            f"TRY_CAST(coalesce({h}._m[3], {h}._m[4]) AS BIGINT) AS ord, {h}.strategy_finish, {h}.command_finish, "
            f"{h}.strategy_cut, {a}.shard, {a}.shard_row")


#: What is read from every stored row without the newest-wins window (long texts and JSON would
#: otherwise travel through its sort): joined to the current rows by where they are stored.
HEAVY_SELECT = ("shard, shard_row, (hash(strategy_text) >> 1)::BIGINT AS text_id, strategy_text IS NOT NULL AS has_text, "
                "json_extract_string(meta, [{paths}]) AS _m, strategy_finish[-1] AS strategy_finish, "
                "command_finish[-1] AS command_finish, len(list_filter(strategy_finish, lambda f: f = 'length')) "
                "AS strategy_cut")


def storage_order(table: pa.Table, *also: np.ndarray) -> np.ndarray:
    """Row order of ``table`` (with ``shard`` and ``shard_row`` columns) by where the rows are stored, then
    by ``also`` (integer keys): a fixed order sorted on integers, not on a million key strings."""
    if table.num_rows == 0:
        return np.zeros(0, dtype=np.int64)
    shard = pc.dictionary_encode(table.column("shard")).combine_chunks()
    rank = pc.rank(shard.dictionary, sort_keys="ascending").to_numpy()[shard.indices.to_numpy()]
    return np.lexsort((*reversed(also), table.column("shard_row").to_numpy(), rank))


#: The columns of the current rows (through the newest-wins window) the rows table takes.
_LIGHT_COLUMNS = ("annotation_set", "key", "source", "strategy_valid", "command_valid", *CATEGORIES, "shard", "shard_row")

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
        light = ", ".join(_LIGHT_COLUMNS)
        heavy = HEAVY_SELECT.format(paths=paths)
        st.execute(f"CREATE OR REPLACE TEMP TABLE {self.table} AS SELECT {row_select()}"
                   f"{', ' + extra if extra else ''} FROM (SELECT {light} FROM annotations_all "
                   "WHERE NOT shadowed AND list_contains($ids, annotation_set)) AS a "
                   f"JOIN (SELECT {heavy} FROM annotations_all WHERE list_contains($ids, annotation_set)) AS h "
                   f"ON a.shard = h.shard AND a.shard_row = h.shard_row {joins}", {"ids": self.ids})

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
        for name in self._texts.values():
            self.st.execute(f"DROP TABLE IF EXISTS {name}")
        self.st.execute(f"DROP TABLE IF EXISTS {self.table}")


__all__ = ["ROW_COLUMNS", "QualityRows", "row_select", "storage_order"]
