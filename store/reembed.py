"""``realad embed``: a new store with the same rows, every strategy embedded by another text encoder.

The VLM's answers are the expensive part of a store; the embedding is the cheap part and the one
planner authors vary (which encoder feeds the strategy adapter best?). :func:`reembed` copies the
current rows of a store (one per key and annotation set, as the ``annotations`` view has them:
answers, raw attempts, seeds, commands, errors, run ids and timestamps unchanged) into a new store
and replaces what the encoder decides:

- ``strategy_embedding``: the new encoder's vector of ``strategy_text`` wherever the source row has
  an embedding (valid strategies), null where it has none;
- ``encoder_id`` and the store's embedding size: the new encoder's;
- ``annotation_set``: a new id per source set, ``schemas.set_identity`` of the source set's
  identity with the new encoder and ``reembed:<source set id>`` as its model key, so it is
  deterministic (a rerun resumes into the same set) and never equal to a set annotate writes.

Provenance: the run record ``NEW_STORE/runs/<run_id>.json`` (``"kind": "embed"``) names the source
store, its encoder, and the map of new set ids to source set ids (``store.runs.embedding_origins``
reads it; ``realad stats`` and ``realad show`` print it). Resume: rows are written as atomic
shards (``StoreWriter``) of ``rows_per_shard`` rows; a rerun with the same arguments writes only
the keys each new set still lacks (``store.pending``), so a killed run loses at most one shard.
Shadowed rows of the source (older answers superseded by newer ones) are not carried; reference
commands the source holds (``store.references``) are copied when the new store has none.
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from schemas import annotation_schema, set_identity
from store.atomic import atomic_write_bytes
from store.encoder import EncoderError, encoder_id_for, load_encoder
from store.errors import StoreError
from store.manifest import read_manifest
from store.outputs import is_store_folder, store_holding
from store.progress import Progress, format_eta
from store.reader import Store, open_store, pending
from store.references import add_reference, reference_path
from store.runs import EMBED_KIND, RUNS_DIR, embedding_origins, new_run_id
from store.writer import StoreWriter

#: Rows per shard of the new store (a killed run loses at most this many rows' work).
ROWS_PER_SHARD = 8192
_TODO_TABLE = "_realad_embed_todo"


class ReembedError(StoreError):
    """A re-embedding that cannot start: same store as the source, another encoder in the target, ..."""


@dataclass
class EmbedSummary:
    run_id: str
    source: str
    out: str
    encoder_id: str = ""
    embedding_dim: int = 0
    annotation_sets: dict[str, str] = field(default_factory=dict)  # new set id -> source set id
    rows_total: int = 0  # current rows of the chosen source sets
    skipped_done: int = 0  # already in the new store (resume)
    rows_written: int = 0
    texts_embedded: int = 0
    shards: int = 0
    elapsed_s: float = 0.0
    rows_per_s: float = 0.0

    def to_text(self) -> str:
        sets = ", ".join(f"{old} -> {new}" for new, old in self.annotation_sets.items())
        return (f"embed run {self.run_id}: {self.source} -> {self.out} with {self.encoder_id} ({self.embedding_dim}-d)\n"
                f"annotation sets {sets}\n"
                f"rows {self.rows_total}, already stored {self.skipped_done}, written now {self.rows_written} "
                f"({self.texts_embedded} strategies embedded) in {self.elapsed_s:.1f} s "
                f"({self.rows_per_s:.1f} rows/s), {self.shards} shard(s)")


class _EmbedProgress(Progress):
    """annotate's progress line, worded for re-embedding."""

    def line(self, stats: dict) -> str:
        elapsed = time.monotonic() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("inf")
        pct = 100.0 * self.done / self.total if self.total else 100.0
        return (f"embed {self.done}/{self.total} rows ({pct:5.1f}%) | {rate:7.1f} rows/s | "
                f"strategies embedded {stats.get('texts', 0)} | shards {stats.get('shards', 0)} | ETA {format_eta(eta)}")


def new_set_identity(info: dict[str, Any], source_set: str, encoder_id: str) -> dict[str, str]:
    """The set columns (with the new ``annotation_set`` id) of ``source_set`` re-embedded by ``encoder_id``."""
    return set_identity(model_id=info["model_id"], model_key=f"reembed:{source_set}", backend=info["backend"],
                        command_mode=info["command_mode"], strategy_prompt_id=info["strategy_prompt_id"],
                        strategy_prompt_sha256=info["strategy_prompt_sha256"],
                        command_prompt_id=info["command_prompt_id"],
                        command_prompt_sha256=info["command_prompt_sha256"], encoder_id=encoder_id)


def _write_record(out: Path, summary: EmbedSummary, status: str, config: dict, source: dict, encoder: dict | None) -> None:
    folder = out / RUNS_DIR
    folder.mkdir(parents=True, exist_ok=True)
    record = {"kind": EMBED_KIND, "status": status, "config": config, "source": source,
              "annotation_sets": summary.annotation_sets, "encoder": encoder, "summary": asdict(summary),
              "updated_at": _dt.datetime.now(_dt.timezone.utc).isoformat()}
    atomic_write_bytes(folder / f"{summary.run_id}.json", json.dumps(record, indent=2, default=str).encode())


def _rebuild(batch: pa.Table, vectors: np.ndarray | None, has_vec: np.ndarray, identity: dict[str, str],
             schema: pa.Schema) -> pa.Table:
    """Source rows as rows of the new store: new embedding, encoder id and set id, the rest as stored."""
    n, dim = batch.num_rows, schema.field("strategy_embedding").type.list_size
    flat = np.zeros((n, dim), dtype=np.float32)
    if vectors is not None:
        flat[has_vec] = vectors
    emb = pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1), pa.float32()), dim,
                                            mask=None if has_vec.all() else pa.array(~has_vec))
    cols = []
    for f in schema:
        if f.name == "strategy_embedding":
            col = emb
        elif f.name in ("encoder_id", "annotation_set"):
            col = pa.array([identity[f.name]] * n, pa.string())
        else:
            col = batch.column(f.name)
        cols.append(col.cast(f.type) if col.type != f.type else col)
    return pa.Table.from_arrays(cols, schema=schema)


def _copy_reference(src: Path, out: Path) -> None:
    """The source's reference commands (they are keyed by frame, not by encoder) into the new store."""
    import pyarrow.parquet as pq

    if reference_path(src).is_file() and not reference_path(out).is_file():
        add_reference(out, pq.read_table(reference_path(src)))


def _refuse_foreign_target(src_root: Path, out_root: Path, out: str | os.PathLike) -> None:
    """``--out`` must be a new folder outside every store, or a store this command made from this
    source (to resume it): never a folder inside the source (``SRC/shards/nested``) or another
    store, nor an unrelated annotation store (its rows would be mixed with ours)."""
    src, target = src_root.resolve(), Path(os.path.realpath(out_root))
    if src in target.parents:
        raise ReembedError(f"--out {out} is inside the source store {src_root}; name a folder outside it")
    holder = store_holding(target.parent)
    if holder is not None:
        raise ReembedError(f"--out {out} is inside the store folder {holder}; name a folder outside any store")
    if is_store_folder(target):
        origins = {o.get("store") for o in embedding_origins(target).values()}
        if origins != {str(src)}:
            made = (f"`realad embed` made it from {', '.join(sorted(map(str, origins)))}" if origins
                    else "`realad embed` did not make it")
            raise ReembedError(f"--out {out} is another store ({made}), not a re-embedding of {src_root}: "
                               "name a new folder (or the one an earlier `realad embed` of this store wrote, to resume it)")


def reembed(source: str | os.PathLike, out: str | os.PathLike, encoder: str = "default", *, device: str = "cpu",
            batch_size: int = 64, annotation_set: str | None = None, rows_per_shard: int = ROWS_PER_SHARD,
            progress: bool = True, run_id: str | None = None, skip_bad: bool = False,
            text_encoder: Any = None, on_shard: Callable[[str], None] | None = None) -> EmbedSummary:
    """Write ``out``: the current rows of ``source`` (all its sets, or the one ``annotation_set``
    names: id, prefix or predicate) with strategies embedded by ``encoder``; see the module doc.

    ``text_encoder`` may be passed already loaded (benchmarks); ``on_shard`` is told each shard written.
    """
    if rows_per_shard < 1 or batch_size < 1:
        raise ReembedError("--rows-per-shard and --batch-size must be at least 1")
    t0 = time.monotonic()
    src_root, out_root = Path(source), Path(out)
    if out_root.exists() and src_root.exists() and out_root.resolve() == src_root.resolve():
        raise ReembedError(f"--out {out} is the source store itself; name a new folder")
    src: Store = open_store(src_root, skip_bad=skip_bad)
    _refuse_foreign_target(src_root, out_root, out)
    try:
        enc_id = text_encoder.id if text_encoder is not None else encoder_id_for(encoder)
    except EncoderError as exc:
        raise ReembedError(str(exc)) from exc
    target = read_manifest(out_root)
    if target is None and out_root.exists() and (not out_root.is_dir() or any(out_root.iterdir())):
        raise ReembedError(f"--out {out} exists and is not a store; name a new folder (or a store made by "
                           "`realad embed` to resume it)")
    if target is not None and target.encoder_id != enc_id:
        raise ReembedError(f"store {out} holds embeddings by {target.encoder_id!r}, not {enc_id!r}; "
                           "name a new folder for this encoder")
    if annotation_set is not None:
        chosen = [src.resolve_set(annotation_set)]
    else:
        chosen = [s["id"] for s in src.annotation_sets()]
    infos = {s["id"]: s for s in src.annotation_sets()}
    run_id = run_id or new_run_id()
    summary = EmbedSummary(run_id=run_id, source=str(src_root), out=str(out_root), encoder_id=enc_id)
    identities = {sid: new_set_identity(infos[sid], sid, enc_id) for sid in chosen}
    summary.annotation_sets = {identities[sid]["annotation_set"]: sid for sid in chosen}
    con = src.connection()
    todo: dict[str, list[str]] = {}
    for sid in chosen:
        keys = src.sql("SELECT key FROM annotations WHERE annotation_set = $s ORDER BY key", {"s": sid}).column("key")
        keys = keys.to_pylist()
        summary.rows_total += len(keys)
        todo[sid] = pending(out_root, keys, identities[sid]["annotation_set"]) if target is not None else keys
        summary.skipped_done += len(keys) - len(todo[sid])
    config = {"source": str(src_root.resolve()), "out": str(out_root.resolve()), "encoder": encoder,
              "device": device, "batch_size": batch_size, "annotation_set": annotation_set,
              "rows_per_shard": rows_per_shard}
    source_info = {"store": str(src_root.resolve()), "encoder_id": src.encoder_id, "embedding_dim": src.embedding_dim,
                   "manifest_created_at": src.manifest.created_at}
    remaining = sum(len(v) for v in todo.values())
    if remaining == 0:
        summary.embedding_dim = target.embedding_dim if target is not None else 0
        summary.elapsed_s = time.monotonic() - t0
        if target is not None:
            _copy_reference(src_root, out_root)
            _write_record(out_root, summary, "finished", config, source_info, None)
        return summary
    if text_encoder is None:
        try:
            text_encoder = load_encoder(encoder, device=device, batch_size=batch_size)
        except EncoderError as exc:
            raise ReembedError(str(exc)) from exc
    summary.embedding_dim = text_encoder.dim
    writer = StoreWriter(out_root, embedding_dim=text_encoder.dim, encoder_id=text_encoder.id, run_id=run_id)
    schema = annotation_schema(text_encoder.dim, text_encoder.id)
    _write_record(out_root, summary, "running", config, source_info, text_encoder.describe())
    bar = _EmbedProgress(remaining, enabled=progress)
    for sid in chosen:
        identity = identities[sid]
        keys = todo[sid]
        for start in range(0, len(keys), rows_per_shard):
            part = keys[start:start + rows_per_shard]
            con.register(_TODO_TABLE, pa.table({"key": pa.array(part, pa.string())}))
            try:
                batch = src.sql(f"SELECT a.* FROM annotations a JOIN {_TODO_TABLE} t ON a.key = t.key "
                                "WHERE a.annotation_set = $s ORDER BY a.key", {"s": sid})
            finally:
                con.unregister(_TODO_TABLE)
            has_vec = batch.column("strategy_embedding").is_valid().to_numpy(zero_copy_only=False)
            texts = batch.column("strategy_text").filter(pa.array(has_vec)).to_pylist()
            if any(t is None for t in texts):
                raise StoreError(f"{src_root}: a row with an embedding has no strategy_text (annotation set {sid})")
            vectors = text_encoder.encode(texts) if texts else None
            if vectors is not None and vectors.shape != (len(texts), text_encoder.dim):
                raise ReembedError(f"encoder {text_encoder.id} returned shape {vectors.shape}, "
                                   f"expected ({len(texts)}, {text_encoder.dim})")
            name = writer.write(_rebuild(batch, vectors, has_vec, identity, schema))
            summary.rows_written += batch.num_rows
            summary.texts_embedded += len(texts)
            summary.shards += 1
            if on_shard is not None and name:
                on_shard(name)
            bar.update(batch.num_rows, {"texts": summary.texts_embedded, "shards": summary.shards})
    bar.close()
    _copy_reference(src_root, out_root)
    summary.elapsed_s = time.monotonic() - t0
    summary.rows_per_s = summary.rows_written / summary.elapsed_s if summary.elapsed_s > 0 else 0.0
    _write_record(out_root, summary, "finished", config, source_info, text_encoder.describe())
    src.close()
    return summary


__all__ = ["ROWS_PER_SHARD", "EmbedSummary", "ReembedError", "new_set_identity", "reembed"]
