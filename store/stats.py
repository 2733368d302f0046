"""What a store holds, as plain data: the figures of ``realad stats`` (and of ``realad report``).

One DuckDB pass per statistic over the whole store (the newest-wins window is materialised once),
so it costs seconds on millions of rows and nothing is sampled.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

from schemas import CATEGORIES, OPTIONS
from store.errors import StoreError
from store.manifest import SHARD_DIR
from store.orphans import find_orphans
from store.reader import Store


def store_stats(st: Store, *, top: int = 10) -> dict[str, Any]:
    """What a store holds, as plain data (the `realad stats` output); ``top`` failure reasons per set."""
    if isinstance(top, bool) or not isinstance(top, int) or top < 0:
        raise StoreError(f"--top (top=) must be a whole number of failure reasons to list, 0 or more, not {top!r}")
    one = lambda q, p=None: st.sql(q, p).to_pylist()  # noqa: E731
    # the newest-wins window is computed once, not once per statistic
    st.execute("CREATE OR REPLACE TEMP TABLE stats_rows AS SELECT key, annotation_set, shadowed, strategy_valid, "
           "command_valid, error, strategy_error, command_error, strategy_attempts, command_attempts, "
           f"{', '.join(CATEGORIES)} FROM annotations_all")
    st.execute("CREATE OR REPLACE TEMP VIEW stats_current AS SELECT * FROM stats_rows WHERE NOT shadowed")
    totals = one("SELECT count(*) AS rows, count(*) FILTER (WHERE shadowed) AS shadowed, "
                 "count(DISTINCT key) AS keys FROM stats_rows")[0]
    sets = []
    for info in st.annotation_sets():
        p = {"s": info["id"]}
        rates = one("SELECT count(*) AS rows, avg(strategy_valid::INT) AS strategy_valid, avg(command_valid::INT) AS command_valid, "
                    "avg((strategy_valid AND command_valid)::INT) AS both_valid, count(error) AS errors, "
                    "avg((strategy_attempts = 1)::INT) AS strategy_first_try, avg((command_attempts = 1)::INT) AS command_first_try "
                    "FROM stats_current WHERE annotation_set = $s", p)[0]
        attempts = {}
        for col, prompt in (("strategy_attempts", info.get("strategy_prompt_id")), ("command_attempts", info.get("command_prompt_id"))):
            hist = one(f"SELECT {col} AS n, count(*) AS c FROM stats_current WHERE annotation_set = $s GROUP BY 1 ORDER BY 1", p)
            attempts[col] = {"prompt": prompt, "histogram": {str(h["n"]): h["c"] for h in hist}}
        commands = {}
        for cat in CATEGORIES:
            dist = {h["v"] if h["v"] is not None else "(invalid)": h["c"] for h in
                    one(f"SELECT {cat} AS v, count(*) AS c FROM stats_current WHERE annotation_set = $s GROUP BY 1", p)}
            commands[cat] = {opt: dist.pop(opt, 0) for opt in OPTIONS[cat]} | dist
        failures = one(
            "SELECT kind, message, count(*) AS count FROM ("
            " SELECT 'error' AS kind, error AS message FROM stats_current WHERE annotation_set = $s AND error IS NOT NULL"
            " UNION ALL SELECT 'strategy', strategy_error FROM stats_current WHERE annotation_set = $s AND strategy_error IS NOT NULL"
            " UNION ALL SELECT 'command', command_error FROM stats_current WHERE annotation_set = $s AND command_error IS NOT NULL"
            f") GROUP BY 1, 2 ORDER BY count DESC, kind, message LIMIT {int(top)}", p)
        info = {**info, "stored_rows": info.pop("rows")}  # shadowed rows included; "rows" below are current
        sets.append({**info, **rates, "attempts": attempts, "commands": commands, "failures": failures})
    stray = sorted(Path(o.file).name for o in find_orphans(Path(st.root), st.manifest) if o.file.startswith(f"{SHARD_DIR}/"))
    shard_bytes = sum(s.path.stat().st_size for s in st.shards if s.path.exists())
    return {"store": str(st.root), "embedding_dim": st.embedding_dim, "encoder_id": st.encoder_id,
            "schema_version": st.manifest.schema_version, **totals, "annotation_sets": sets,
            "shards": {"count": len(st.shards), "bytes": shard_bytes, "unlisted_files": stray},
            "skipped": list(st.skipped)}
