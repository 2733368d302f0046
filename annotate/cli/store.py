"""``realad query | show | stats | export | store compact | store verify`` (registered by :mod:`annotate.cli.main`).

Every command takes ``--skip-bad`` (leave out bad shards, warn on stderr about each) and turns
store errors into one ``error: ...`` line on stderr and exit code 2, never a traceback.
"""
from __future__ import annotations

import json
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq
import typer

from annotate.cli.common import (
    SKIP_BAD,
    UsageError,
    cli_errors,
    emit,
    format_csv,
    format_table,
    open_for_command,
    plain,
)
from annotate.quality import add_health, health_by_set
from schemas import CATEGORIES, annotation_schema
from store.compaction import compact
from store.jsonout import dumps, plain_rows
from store.outputs import check_output, write_output
from store.reader import Store
from store.runs import origin_text, served_text
from store.stats import store_stats
from store.upgrade import upgrade
from store.verify import verify
from store.writer import parquet_options


def register(app: typer.Typer) -> None:
    """Add ``query``, ``show``, ``stats`` and ``export`` to the ``realad`` app."""

    @app.command("query")
    def query_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        sql: str = typer.Argument(..., help="SQL over the views `annotations` (newest per key and set) and `annotations_all`."),
        fmt: str = typer.Option("table", "--format", help="table | csv | json"),
        out: str | None = typer.Option(None, "--out", help="Write the result to this file instead of stdout."),
        encoder: str | None = typer.Option(None, "--encoder", help="Folder of the store's text encoder for embed(text) "
                                              "(needed only where the store's run records name none that exists here)."),
        allow_files: bool = typer.Option(False, "--allow-files", help="Give the SQL your own file access (COPY ... TO, "
                                         "read_csv, ATTACH); by default it may only read the store's shards."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Run SQL over a store (DuckDB); e.g. `realad query STORE "SELECT speed, count(*) FROM annotations GROUP BY 1"`.
        `embed('text')` is the store's own encoder's vector of a text. The SQL may read only the store's
        shards and writes no file (see --allow-files); --out is written by realad, never inside the store."""
        with cli_errors():
            if fmt not in ("table", "csv", "json"):
                raise UsageError(f"--format must be table, csv or json, not {fmt!r}")
            if out:
                check_output(out, "--out", [store])
            result = open_for_command(store, skip_bad, encoder=encoder, allow_files=allow_files).sql(sql)
            if fmt == "json":
                text = dumps(plain_rows(result), indent=1) + "\n"
            elif fmt == "csv":
                text = format_csv(result)
            else:
                text = format_table(result) + "\n"
            emit(text, out, [store])

    @app.command("show")
    def show_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        key: str = typer.Argument(..., help="Frame key (nuScenes sample token, Bench2Drive `v1/<clip>_<frame>`, ...)."),
        as_json: bool = typer.Option(False, "--json", help="Print the rows as JSON."),
        annotation_set: str | None = typer.Option(None, "--annotation-set", help="Only this annotation set (id or unique prefix)."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Everything stored for one frame, in every annotation set: answers of every attempt, seeds, errors (Store.get)."""
        with cli_errors():
            rows = open_for_command(store, skip_bad).get(key, annotation_set)
            if as_json:
                typer.echo(dumps([plain(r) for r in rows], indent=1))
            else:
                typer.echo("\n".join(_show_row(r, r.get("embedded_from"), r.get("served_by")) for r in rows))

    @app.command("stats")
    def stats_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        as_json: bool = typer.Option(False, "--json", help="Print the statistics as JSON."),
        top: int = typer.Option(10, "--top", help="How many of the most frequent failures to list."),
        with_health: bool = typer.Option(True, "--health/--no-health", help="Add each set's strategy health "
                                         "(empty, placeholder, looping, cut, collapsed strategies: docs/quality.md; "
                                         "one more pass over the store)."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Rows, keys, annotation sets, validity rates, attempts, command distribution, failures, shards,
        and the strategies' health."""
        with cli_errors():
            st = open_for_command(store, skip_bad)
            stats = store_stats(st, top=top)
            if with_health:
                add_health(stats, health_by_set(st), keys=False)  # figures and examples; eval --json lists every key
            typer.echo(json.dumps(stats, indent=1) if as_json else _format_stats(stats))

    @app.command("export")
    def export_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        fmt: str = typer.Option(..., "--format", help="jsonl | parquet"),
        out: str = typer.Option(..., "--out", help="Output file (written atomically)."),
        annotation_set: str | None = typer.Option(None, "--annotation-set", help="Only this annotation set (id or unique prefix)."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Export the current rows (newest per key and set) as JSON lines or one Parquet file."""
        with cli_errors():
            if fmt not in ("jsonl", "parquet"):
                raise UsageError(f"--format must be jsonl or parquet, not {fmt!r}")
            check_output(out, "--out", [store])
            st = open_for_command(store, skip_bad)
            where, params = "", None
            if annotation_set is not None:
                where, params = "WHERE annotation_set = $s", {"s": st.resolve_set(annotation_set)}
            reader = st.sql_reader(f"SELECT * FROM annotations {where} ORDER BY annotation_set, key", params)
            rows = export_rows(reader, out, fmt, st)
            typer.echo(f"exported {rows} rows to {out}", err=True)



def register_maintenance(store_app: typer.Typer) -> None:
    """Add ``compact``, ``verify`` and ``upgrade`` to the ``realad store`` group."""

    @store_app.command("upgrade")
    def upgrade_cmd(store: str = typer.Argument(..., help="Store folder.")) -> None:
        """Rewrite a store written by an older version in this version's schema (every row kept, set ids
        unchanged); a store already current is left as it is. Prints what was done as JSON."""
        with cli_errors():
            typer.echo(json.dumps(upgrade(store)))

    @store_app.command("compact")
    def compact_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        skip_bad: bool = SKIP_BAD,
    ) -> None:
        """Rewrite the store without shadowed rows (older answers for a key and set); merge small shards."""
        with cli_errors():
            result = compact(store, skip_bad=skip_bad)
            for item in result.pop("skipped", []):
                typer.echo(f"warning: skipped {item}", err=True)
            typer.echo(json.dumps(result))

    @store_app.command("verify")
    def verify_cmd(
        store: str = typer.Argument(..., help="Store folder."),
        fix: bool = typer.Option(False, "--fix", help="Rewrite bad or missing embedding sidecars from their Parquet "
                                 "and delete leftovers of killed compactions and writers."),
    ) -> None:
        """Read every listed shard whole and compare every sidecar to its Parquet; list unlisted files.

        One line per problem on stdout; exit 1 when a problem remains (after --fix: one it could not repair)."""
        with cli_errors():
            report = verify(store, fix=fix)
        for problem in report.problems:
            typer.echo(problem.line())
        for note in report.notes:
            typer.echo(f"note: {note}")
        left = sum(not p.fixed for p in report.problems)
        typer.echo(f"store {store}: {report.shards} shard(s), {report.rows} rows read; {len(report.problems)} problem(s)"
                   + (f", {len(report.problems) - left} fixed" if fix else "") + ("" if left else ", all good"))
        if left:
            raise typer.Exit(1)


def export_rows(reader: pa.RecordBatchReader, out: str, fmt: str, st: Store) -> int:
    """Stream ``reader`` into ``out`` (jsonl or Parquet of the annotation schema); rows written."""
    count = 0

    def fill(fh: Any) -> None:
        nonlocal count
        if fmt == "jsonl":
            for batch in reader:
                for r in plain_rows(batch):
                    fh.write((dumps(r) + "\n").encode())
                count += batch.num_rows
            return
        schema = annotation_schema(st.embedding_dim, st.encoder_id)
        opts = parquet_options(schema, 65536)
        row_group_size = opts.pop("row_group_size")
        with pq.ParquetWriter(fh, schema, **opts) as writer:
            for batch in reader:
                writer.write_batch(batch.select(schema.names).cast(schema), row_group_size=row_group_size)
                count += batch.num_rows

    write_output(out, fill, "--out", [str(st.root)])
    return count


def _seed_text(seed: Any) -> str:
    return "greedy" if seed is None else f"seed {seed}"


def _indent(text: str | None, prefix: str = "      ") -> str:
    if text is None:
        return prefix + "(none)"
    return "\n".join(prefix + line for line in (text.splitlines() or [""]))


def _show_row(r: dict[str, Any], origin: dict[str, Any] | None = None,
              served: dict[str, Any] | None = None) -> str:
    """One stored row of a frame, readable: set identity, strategy and command with every attempt;
    ``origin``: where `realad embed` took the row from (``store.runs.embedding_origins``); ``served``:
    the server(s) of its run when the model was served (``store.runs.served_by``)."""
    state = "shadowed by a newer row" if r["shadowed"] else "current"
    lines = [
        f"== annotation set {r['annotation_set']} ({state})",
        f"   model {r['model_id']} via {r['backend']}, command mode {r['command_mode']}, encoder {r['encoder_id']}, "
        f"image {r.get('image_policy') or 'frame'}",
        f"   prompts: strategy {r['strategy_prompt_id']} ({r['strategy_prompt_sha256'][:12]}), "
        f"command {r['command_prompt_id']} ({r['command_prompt_sha256'][:12]})",
        f"   run {r['run_id']}, created {plain(r['created_at'])}, {r['shard']} row {r['shard_row']}",
        f"   frame {r['key']} from {r['source']}: {r['image_path']}",
    ]
    if origin:
        lines.insert(2, "   " + origin_text(origin))
    if served:
        lines.insert(2, "   " + served_text(served))
    if r["meta"]:
        lines.append(f"   meta {r['meta']}")
    if r["error"]:
        lines.append(f"   ERROR {r['error']}")
    lines.append(f"-- strategy: {'valid' if r['strategy_valid'] else 'INVALID'}, {r['strategy_attempts']} attempt(s)")
    lines.append(_indent(r["strategy_text"], "   text: ") if r["strategy_text"] else "   text: (none)")
    if r["strategy_error"]:
        lines.append(f"   error: {r['strategy_error']}")
    for i, (raw, seed, end) in enumerate(_attempts(r, "strategy"), 1):
        lines += [f"   attempt {i} ({_seed_text(seed)}{end}):", _indent(raw)]
    lines.append(f"-- command: {'valid' if r['command_valid'] else 'INVALID'}, {r['command_attempts']} attempt(s)")
    lines.append("   " + ", ".join(f"{c}={r[c]}" for c in CATEGORIES))
    if r["command_onehot"] is not None:
        lines.append(f"   onehot {r['command_onehot']}")
    if r["command_probs"] is not None:
        lines.append("   probs " + ", ".join(f"{p:.3f}" for p in r["command_probs"]))
    if r["command_error"]:
        lines.append(f"   error: {r['command_error']}")
    for i, (raw, seed, end) in enumerate(_attempts(r, "command"), 1):
        lines += [f"   attempt {i} ({_seed_text(seed)}{end}):", _indent(raw)]
    return "\n".join(lines) + "\n"


def _attempts(r: dict[str, Any], kind: str) -> list[tuple[str, Any, str]]:
    """(raw answer, seed, ", ended: <finish reason>" or "") of each attempt of a row."""
    raws, seeds = r[f"{kind}_raw"], r[f"{kind}_seeds"] or []
    ends = r.get(f"{kind}_finish") or []
    return [(raw, seed, f", ended: {ends[i]}" if i < len(ends) and ends[i] else "")
            for i, (raw, seed) in enumerate(zip(raws, seeds))]


def _format_stats(s: dict[str, Any]) -> str:
    pct = lambda v: "n/a" if v is None else f"{100 * v:.1f}%"  # noqa: E731
    lines = [f"store {s['store']}: {s['rows']} rows ({s['shadowed']} shadowed), {s['keys']} keys, "
             f"embedding {s['embedding_dim']}-d by {s['encoder_id']}, schema v{s['schema_version']}",
             f"shards: {s['shards']['count']} ({s['shards']['bytes'] / 1e6:.1f} MB)"
             + (f", {len(s['shards']['unlisted_files'])} unlisted file(s) ignored (`realad store verify` says which)"
                if s["shards"]["unlisted_files"] else "")]
    for item in s["skipped"]:
        lines.append(f"skipped: {item}")
    for a in s["annotation_sets"]:
        policy = a.get("image_policy") or "frame"
        lines += ["", f"annotation set {a['id']}: model {a.get('model_id')} ({a.get('backend')}), mode {a.get('command_mode')}, "
                      f"prompts {a.get('strategy_prompt_id')} / {a.get('command_prompt_id')}"
                      + (f", image {policy} (the blind baseline)" if policy != "frame" else ""),
                  f"  {a['rows']} current rows; valid: strategy {pct(a['strategy_valid'])}, command {pct(a['command_valid'])}, "
                  f"both {pct(a['both_valid'])}; first try: strategy {pct(a['strategy_first_try'])}, "
                  f"command {pct(a['command_first_try'])}; frames with errors: {a['errors']}"]
        if a.get("embedded_from"):
            lines.append("  " + origin_text(a["embedded_from"]))
        for col, h in a["attempts"].items():
            hist = ", ".join(f"{n}: {c}" for n, c in h["histogram"].items())
            lines.append(f"  {col} ({h['prompt']}): {hist}")
        for cat, dist in a["commands"].items():
            lines.append(f"  {cat}: " + ", ".join(f"{k} {v}" for k, v in dist.items()))
        if a["failures"]:
            lines.append("  most frequent failures:")
            lines += [f"    {f['count']:>6}  {f['kind']}: {f['message']}" for f in a["failures"]]
        h = a.get("health")
        if h:
            c, t = h["collapse"], h["truncated"]
            lines.append(f"  strategy health: empty {h['empty']['count']}, placeholder {h['placeholder']['count']}, "
                         f"prompt copies {h['prompt_copy']['count']}, loops {h['loops']['count']}, cut by max_new_tokens "
                         f"{t['final']}; {c['distinct']} distinct strategies, the 10 most common cover "
                         f"{pct(c['top10_share'])}, near-duplicates {pct(c['near_duplicate_share'])} (docs/quality.md)")
    return "\n".join(lines)
