"""Benchmark: the feature store at planner scale, each figure against a bare baseline in the same run.

    python bench/store.py [--quick]        (or: python -m bench.store [--quick])

Synthetic annotation rows (nuScenes-like 32-hex keys, ~250-character strategies, unit-norm float32
embeddings): 2,000,000 rows x 384-d, or 100,000 with ``--quick``. Each phase runs in a fresh
subprocess so its resident memory is its own.

1. write: ``StoreWriter.write`` of 100k-row chunks vs ``pyarrow.parquet.write_table`` of the same
   chunks (defaults), and vs ``write_table`` with the writer's own Parquet options (so the cost of
   the encoding and of the writer's bookkeeping can be told apart). Target >= 0.8x the bare rate.
   The writer's time includes its embedding sidecars and every fsync (their share is reported).
2. open: ``open_store`` + first ``lookup`` of 256 keys (the point a dataloader can serve); seconds
   and the RSS increase vs the size of the arrays a lookup serves. Targets < 10 s, < 1.5x. The
   first lookup checks every sidecar block's checksum (xxh3_64) on the bytes it loads; reported
   beside it: reading every block as the reader does, checked vs raw, and zlib.crc32 over the same
   bytes (the alternative the checksum was chosen against).
3. lookup: random batches of 256 keys, ``Store.lookup`` (default columns) vs numpy fancy indexing of
   contiguous copies of the same stored arrays (each column lookup returns) with precomputed rows.
   Targets >= 0.5x and >= 500,000 samples/s.
4. dataset: ``AnnotationDataset`` over 28,000 of the stored keys (nuScenes trainval's size), built
   with and without ``where="command_valid AND strategy_attempts = 1"`` (the predicate runs once in
   DuckDB over the whole store), and the per-item cost (``ds[i]``) of both. Target: per-item cost
   unchanged (the predicate only decides which rows are present).
5. nearest: ``MemoryBuffer.nearest`` top-1 over 1,000,000 x 256 features (100k with ``--quick``),
   one query and a batch of 64, vs a bare numpy matmul + argmax on the same normalised matrix and
   vs faiss ``IndexFlatIP`` when faiss is installed. Target <= 1.2x the bare time. Approximate
   indexes (IVF; HNSW in quick mode, its build is slow on 2 cores) report recall@1 vs exact.
6. sql: ``Store.sql`` (the confined connection: shards read through ``store.confine.ShardFiles``,
   each statement checked by DuckDB's parser) vs the same SQL over the same views on a bare DuckDB
   connection reading the shards natively (``store.views.create_views`` on plain paths): a count,
   a GROUP BY, a text filter, one key, and a top-5 by cosine. Target: <= 1.3x the bare time (the
   bytes a query reads pass through Python once: what a connection that can open no local file
   costs; most on the top-5, which reads every embedding).
   ``--phase sql --work DIR`` runs it alone on an existing store ``DIR/store``.
"""
from __future__ import annotations

import argparse
import json
import mmap
import os
import shutil
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

if __name__ == "__main__" and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
    sys.path.pop(0)  # run as `python bench/store.py`: this file must not shadow the `store` package

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from schemas import ALL_COMBINATIONS, CATEGORIES, OPTIONS, annotation_schema, format_command, onehot
from store import StoreWriter, open_store, sidecar
from store.dataloader import AnnotationDataset
from store.memory import MemoryBuffer, add_features
from store.reader import DEFAULT_LOOKUP_COLUMNS
from store.vectors import normalise_rows
from store.writer import parquet_options

ENCODER = "sentence-transformers/all-MiniLM-L6-v2"
CHUNK = 100_000
BATCH = 256
_KEY_MUL, _KEY_MASK = 0x9E3779B97F4A7C15F39CC0605CEDC835, 2**128 - 1  # key i = 32 hex digits of i * odd constant
FEATURE_DIM = 256
_WORDS = ("slow down yield pedestrian crossing ahead keep lane maintain safe distance from the vehicle in front "
          "prepare to stop at the red light turn left at the intersection watch the cyclist on the right").split()


def rss_mb() -> tuple[float, float]:
    """(current, peak) resident set size of this process in MB, from /proc/self/status."""
    vals = {}
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(("VmRSS:", "VmHWM:")):
                vals[line.split(":")[0]] = int(line.split()[1]) / 1024
    return vals["VmRSS"], vals["VmHWM"]


def synthetic_table(start: int, n: int, dim: int, seed: int = 0) -> pa.Table:
    """Rows ``start .. start+n`` of the annotation schema, built column-wise (2% invalid)."""
    rng = np.random.default_rng(seed + start)
    schema = annotation_schema(dim, ENCODER)
    keys = pa.array(frame_keys(start, n))
    invalid = rng.random(n) < 0.02
    valid_arr = pa.array(~invalid)
    texts = pa.array([" ".join(rng.choice(_WORDS, 40)).capitalize() + "." for _ in range(64)])
    strategy = texts.take(pa.array(rng.integers(0, 64, n)))
    combo = rng.integers(0, len(ALL_COMBINATIONS), n)
    combos = ALL_COMBINATIONS
    emb = rng.standard_normal((n, dim), dtype=np.float32)
    emb /= np.linalg.norm(emb, axis=1, keepdims=True)
    onehots = np.stack([onehot(c) for c in combos])[combo]
    commands = pa.array([format_command(c) for c in combos]).take(pa.array(combo))
    none = pa.nulls(n)
    ones = pa.array(np.ones(n, dtype=np.int16))
    step = pa.array(np.arange(n + 1, dtype=np.int32))
    mask = pa.array(invalid)

    def dict_col(field, values, idx=None):
        idx = np.zeros(n, dtype=field.type.index_type.to_pandas_dtype()) if idx is None else idx
        return pa.DictionaryArray.from_arrays(pa.array(idx, type=field.type.index_type), pa.array(values))

    def fixed(mat, width):
        return pa.FixedSizeListArray.from_arrays(pa.array(mat.reshape(-1)), width, mask=mask)

    cols = {
        "key": keys, "source": ["nuscenes"], "image_path": pc.binary_join_element_wise("/data/nuscenes/samples/CAM_FRONT/", keys, ".jpg", ""),
        "meta": none, "annotation_set": ["0123456789abcdef"], "model_id": ["openbmb/MiniCPM-Llama3-V-2_5"],
        "backend": ["minicpm-v2.5"], "command_mode": ["free"], "strategy_prompt_id": ["paper_strategy"],
        "strategy_prompt_sha256": ["s" * 64], "command_prompt_id": ["paper_command"], "command_prompt_sha256": ["c" * 64],
        "encoder_id": [ENCODER], "strategy_text": pc.if_else(valid_arr, strategy, pa.nulls(n, pa.string())),
        "strategy_valid": valid_arr, "strategy_error": pc.if_else(valid_arr, pa.nulls(n, pa.string()), pa.scalar("empty answer")),
        "strategy_embedding": fixed(emb, dim),
        "command_valid": valid_arr, "command_error": pc.if_else(valid_arr, pa.nulls(n, pa.string()), pa.scalar("no Direction Control line")),
        "command_onehot": fixed(onehots, 12), "command_probs": none,
        "strategy_attempts": ones, "command_attempts": ones,
        "strategy_raw": pa.ListArray.from_arrays(step, pc.if_else(valid_arr, strategy, pa.scalar(""))),
        "command_raw": pa.ListArray.from_arrays(step, commands),
        "strategy_seeds": pa.ListArray.from_arrays(step, pa.nulls(n, pa.int64())),
        "command_seeds": pa.ListArray.from_arrays(step, pa.nulls(n, pa.int64())),
        "strategy_finish": pa.ListArray.from_arrays(step, pa.nulls(n, pa.string())),
        "command_finish": pa.ListArray.from_arrays(step, pa.nulls(n, pa.string())), "image_policy": ["frame"],
        "error": none, "run_id": ["bench"], "created_at": pa.array(np.full(n, 1_760_000_000_000_000 + start), pa.timestamp("us", tz="UTC")),
    }
    for cat in CATEGORIES:
        idx = np.array([OPTIONS[cat].index(c[cat]) for c in combos], dtype=np.int8)[combo]
        cols[cat] = dict_col(schema.field(cat), list(OPTIONS[cat]), idx)
    arrays = []
    for field in schema:
        v = cols[field.name]
        if isinstance(v, list):
            v = dict_col(field, v)
        elif pa.types.is_dictionary(field.type) and not isinstance(v, pa.DictionaryArray):
            v = v.cast(field.type)
        elif v.type != field.type:
            v = v.cast(field.type)
        if field.name in CATEGORIES:
            v = pc.if_else(valid_arr, v, pa.nulls(n, field.type)) if invalid.any() else v
        arrays.append(v)
    return pa.Table.from_arrays(arrays, schema=schema)


def frame_keys(start: int, n: int) -> list[str]:
    """nuScenes-like sample tokens (32 hex digits) of rows ``start .. start+n``."""
    return [f"{(i * _KEY_MUL) & _KEY_MASK:032x}" for i in range(start, start + n)]


def timed(fn, repeat: int = 1) -> float:
    """Best wall time of ``repeat`` calls."""
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def timed_pair(ours, base, repeat: int = 5) -> tuple[float, float]:
    """Best wall times of two functions called alternately ``repeat`` times each: on a shared
    machine the load changes by the second, so a ratio is only fair between interleaved runs."""
    t_ours, t_base = float("inf"), float("inf")
    for _ in range(repeat):
        t_base = min(t_base, timed(base))
        t_ours = min(t_ours, timed(ours))
    return t_ours, t_base


# -- phases (each in its own process) ---------------------------------------------------------------


def phase_write(work: Path, rows: int, dim: int) -> dict:
    chunks = [synthetic_table(s, min(CHUNK, rows - s), dim) for s in range(0, rows, CHUNK)]
    nbytes = sum(c.nbytes for c in chunks)
    opts = parquet_options(chunks[0].schema, 65536)
    t_bare = t_opts = t_ours = float("inf")
    t_fsync = [0.0]
    real_fsync = os.fsync

    def timed_fsync(fd: int) -> None:
        t = time.perf_counter()
        real_fsync(fd)
        t_fsync[0] += time.perf_counter() - t

    sizes = {}
    for r in range(3):  # interleaved; the first StoreWriter store is kept for the next phases
        out = [work / f"bare{r}", work / f"opts{r}", work / ("store" if r == 0 else f"store{r}")]
        for d in out[:2]:
            d.mkdir()
        t_bare = min(t_bare, timed(lambda: [pq.write_table(c, out[0] / f"{i}.parquet") for i, c in enumerate(chunks)]))
        t_opts = min(t_opts, timed(lambda: [pq.write_table(c, out[1] / f"{i}.parquet", **opts) for i, c in enumerate(chunks)]))
        writer = StoreWriter(out[2], embedding_dim=dim, encoder_id=ENCODER, run_id="bench")
        t_fsync[0] = 0.0
        os.fsync = timed_fsync
        try:
            t = timed(lambda: [writer.write(c) for c in chunks])
        finally:
            os.fsync = real_fsync
        if t < t_ours:
            t_ours, fsync_share = t, t_fsync[0]
        sizes = {k: sum(p.stat().st_size for p in d.rglob("*.parquet")) / 2**20 for k, d in zip(("bare", "opts"), out)}
        for d in out if r else out[:2]:
            shutil.rmtree(d)
    shard_dir = work / "store" / "shards"
    size = sum(p.stat().st_size for p in shard_dir.glob("*.parquet"))
    side = sum(p.stat().st_size for p in shard_dir.glob("*.emb.f32"))
    return {"rows": rows, "table_mb": nbytes / 2**20, "store_mb": size / 2**20, "sidecar_mb": side / 2**20,
            "bare_mb": sizes["bare"], "t_bare": t_bare, "t_bare_opts": t_opts, "t_ours": t_ours, "t_fsync": fsync_share}


def phase_open(work: Path, rows: int, dim: int, batches: int) -> dict:
    keys = frame_keys(0, rows)
    rng = np.random.default_rng(1)
    queries = [[keys[j] for j in rng.integers(0, rows, BATCH)] for _ in range(batches)]
    rows_idx = [rng.integers(0, rows, BATCH) for _ in range(batches)]
    rss0, _ = rss_mb()
    t0 = time.perf_counter()
    st = open_store(work / "store")
    t_open = time.perf_counter() - t0
    first = st.lookup(queries[0])
    t_ready = time.perf_counter() - t0
    rss1, peak = rss_mb()
    arrays_mb = rows * (4 * dim + 12 + 2) / 2**20  # embedding, one-hot, two flags: what lookup serves
    assert first["present"].all() and not st.skipped, st.skipped  # every sidecar was used
    sid = st.resolve_set(None)
    # contiguous arrays (the embedding matrix already is; the small columns are copied out of the packed array)
    stored = {c: np.ascontiguousarray(st._arrays(sid).array(c, dim)) for c in DEFAULT_LOOKUP_COLUMNS}
    t_ours, t_np = timed_pair(lambda: [st.lookup(q) for q in queries],
                              lambda: [{c: a[r] for c, a in stored.items()} for r in rows_idx])
    # where lookup's time goes (for the report): the key index alone
    index = st._arrays(sid).index()
    t_find = timed(lambda: [index.find(q) for q in queries], repeat=3)
    # zlib.crc32 over the whole sidecars, one thread: what the check would cost with CRC-32 instead of xxh3_64
    sidecars = [s.sidecar.path for s in st.shards]
    side_bytes = sum(p.stat().st_size for p in sidecars)
    def crc_all() -> None:
        for p in sidecars:
            with open(p, "rb") as fh, mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                zlib.crc32(mm)

    t_crc = timed(crc_all, repeat=3)
    # what the check adds to loading: every block read as the reader reads it, checked vs raw
    blocks = [(s.sidecar, start, n) for s in st.shards for start, (n, _) in sorted(s.sidecar.blocks.items())]
    buf = np.empty((max(n for _, _, n in blocks), dim), dtype=np.float32)
    t_checked, t_raw = timed_pair(lambda: [sidecar.read_rows(side, a, buf[:n]) for side, a, n in blocks],
                                  lambda: [sidecar.read_rows(side.path, a, buf[:n]) for side, a, n in blocks], repeat=3)
    return {"t_open": t_open, "t_ready": t_ready, "rss_delta_mb": rss1 - rss0, "peak_mb": peak, "arrays_mb": arrays_mb,
            "samples": batches * BATCH, "t_lookup": t_ours, "t_numpy": t_np, "t_find": t_find,
            "t_crc": t_crc, "sidecar_gb": side_bytes / 1e9, "t_side_checked": t_checked, "t_side_raw": t_raw}


DATASET_KEYS = 28_000
WHERE = "command_valid AND strategy_attempts = 1"


def phase_dataset(work: Path, rows: int) -> dict:
    rng = np.random.default_rng(3)
    keys = [frame_keys(int(i), 1)[0] for i in rng.choice(rows, DATASET_KEYS, replace=False)]
    built: dict[str, AnnotationDataset] = {}

    def build(where):
        return lambda: built.__setitem__(where or "", AnnotationDataset(work / "store", keys, missing="mask", where=where))

    t_where, t_plain = timed_pair(build(WHERE), build(None), repeat=3)
    plain, chosen = built[""], built[WHERE]
    items = rng.integers(0, DATASET_KEYS, 5000).tolist()
    i_where, i_plain = timed_pair(lambda: [chosen[i] for i in items], lambda: [plain[i] for i in items], repeat=5)
    return {"keys": DATASET_KEYS, "t_plain": t_plain, "t_where": t_where, "item_plain": i_plain / len(items),
            "item_where": i_where / len(items), "selected": int(chosen.arrays["present"].sum())}


def phase_nearest(work: Path, n: int, quick: bool) -> dict:
    rng = np.random.default_rng(2)
    keys = frame_keys(0, n)
    centres = rng.standard_normal((1000, FEATURE_DIM), dtype=np.float32)
    feats = centres[rng.integers(0, 1000, n)] + 0.5 * rng.standard_normal((n, FEATURE_DIM), dtype=np.float32)
    t_add = timed(lambda: add_features(work / "store", keys, feats, feature_set="bench"))  # noqa: F821 - called before the del below
    queries = feats[rng.integers(0, n, 64)] + 0.3 * rng.standard_normal((64, FEATURE_DIM), dtype=np.float32)
    del feats
    t0 = time.perf_counter()
    buf = MemoryBuffer.open(work / "store", feature_set="bench")
    t_mopen = time.perf_counter() - t0
    m = buf.matrix  # the same normalised float32 matrix for the bare baseline
    qn = normalise_rows(queries)
    out = {"n": n, "t_add": t_add, "t_mopen": t_mopen}
    t1, b1 = timed_pair(lambda: [buf.nearest(q) for q in queries[:16]], lambda: [int(np.argmax(m @ q)) for q in qn[:16]])
    out["ours_1"], out["bare_1"] = t1 / 16, b1 / 16
    out["ours_64"], out["bare_64"] = timed_pair(lambda: buf.nearest(queries), lambda: np.argmax(qn @ m.T, axis=1))
    exact = buf.nearest(queries)
    assert (exact.rows[:, 0] == np.argmax(qn @ m.T, axis=1)).mean() > 0.99
    try:
        import faiss
    except ImportError:
        return out
    idx = faiss.IndexFlatIP(FEATURE_DIM)
    idx.add(m)
    out["faiss_1"] = timed(lambda: [idx.search(q[None], 1) for q in qn[:16]], repeat=5) / 16  # noqa: F821 - called before the del below
    out["faiss_64"] = timed(lambda: idx.search(qn, 1), repeat=5)  # noqa: F821 - called before the del below
    del idx
    kinds = {"faiss-ivf": {"nlist": int(np.sqrt(n)), "nprobe": 16}}
    if quick:
        kinds["faiss-hnsw"] = {"hnsw_m": 32, "ef_search": 64}
    for kind, opts in kinds.items():
        t0 = time.perf_counter()
        approx = MemoryBuffer(buf.keys, buf.matrix, buf.annotations, feature_set="bench", index=kind, index_options=opts)
        build = time.perf_counter() - t0
        out[kind] = {"build_s": build, "recall1": approx.recall(sample=256, k=1, noise=0.3),
                     "ms_64": 1000 * timed(lambda: approx.nearest(queries), repeat=3), "opts": opts}  # noqa: F821 - called before the del below
        del approx
    return out


# -- orchestration --------------------------------------------------------------------------------------


SQL_QUERIES = {
    "count": "SELECT count(*) AS n, avg(strategy_attempts) AS a FROM annotations",
    "group by speed": "SELECT speed, count(*) AS n FROM annotations GROUP BY speed ORDER BY n DESC",
    "text LIKE": "SELECT count(*) AS n FROM annotations WHERE strategy_text LIKE '%yield%'",
    "one key": "SELECT key, strategy_text FROM annotations WHERE key = $k",
    "top-5 cosine": "SELECT key FROM annotations ORDER BY array_cosine_similarity(strategy_embedding, $v::FLOAT[{dim}]) "
                    "DESC LIMIT 5",
}


def phase_sql(work: Path, dim: int) -> dict:
    import duckdb

    from store.views import create_views

    st = open_store(work / "store")
    bare = duckdb.connect()
    create_views(bare, [str(s.path) for s in st.shards], [s.file for s in st.shards], dim)
    key = st.sql("SELECT min(key) AS k FROM annotations")["k"][0].as_py()
    vec = np.random.default_rng(4).standard_normal(dim).astype(np.float32).tolist()
    out = {}
    for name, q in SQL_QUERIES.items():
        q = q.format(dim=dim)
        params = {"k": key} if "$k" in q else {"v": vec} if "$v" in q else None
        ours, base = timed_pair(lambda: st.sql(q, params), lambda: bare.sql(q, params=params).to_arrow_table(), repeat=5)
        assert st.sql(q, params).to_pylist() == bare.sql(q, params=params).to_arrow_table().to_pylist(), name
        out[name] = (ours, base)
    return out


def run_phase(name: str, work: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--phase", name, "--work", str(work)] + (["--quick"] if args.quick else [])
    res = subprocess.run(cmd, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"phase {name} failed:\n{res.stderr[-4000:]}")
    return json.loads(res.stdout.strip().splitlines()[-1])


def verdict(ok: bool) -> str:
    return "PASS" if ok else "MISS"


def report_sql(sq: dict) -> list[str]:
    """Lines of phase 6 (sql), for the table."""
    return [f"{'sql ' + name + ', ms':<42}{1000 * ours:>16.1f}{1000 * base:>16.1f}{ours / base:>8.2f}x{'<= 1.3x':>14}  "
            f"{verdict(ours / base <= 1.3)}" for name, (ours, base) in sq.items()]


def report(w: dict, o: dict, nb: dict, dim: int, ds: dict, sq: dict) -> None:
    rows = w["rows"]
    lines = []

    def line(metric, ours, base, ratio, target, ok):
        lines.append(f"{metric:<42}{ours:>16}{base:>16}{ratio:>9}{target:>14}  {verdict(ok) if ok is not None else '':<4}")

    r_write = w["t_bare"] / w["t_ours"]
    line(f"write rows/s ({rows:,} x {dim}-d)", f"{rows / w['t_ours']:,.0f}", f"{rows / w['t_bare']:,.0f}", f"{r_write:.2f}x", ">= 0.8x", r_write >= 0.8)
    line("  vs write_table with writer's options", f"{rows / w['t_ours']:,.0f}", f"{rows / w['t_bare_opts']:,.0f}",
         f"{w['t_bare_opts'] / w['t_ours']:.2f}x", "(info)", None)
    line("open-to-ready (open + first lookup), s", f"{o['t_ready']:.2f}", "-", "-", "< 10 s", o["t_ready"] < 10)
    r_mem = o["rss_delta_mb"] / o["arrays_mb"]
    line("RSS increase / served arrays, MB", f"{o['rss_delta_mb']:,.0f}", f"{o['arrays_mb']:,.0f}", f"{r_mem:.2f}x", "< 1.5x", r_mem < 1.5)
    ours_sps, np_sps = o["samples"] / o["t_lookup"], o["samples"] / o["t_numpy"]
    line(f"lookup samples/s (batches of {BATCH})", f"{ours_sps:,.0f}", f"{np_sps:,.0f}", f"{ours_sps / np_sps:.2f}x",
         ">=0.5x,>=500k", ours_sps / np_sps >= 0.5 and ours_sps >= 500_000)
    line("  of which key index find(), samples/s", f"{o['samples'] / o['t_find']:,.0f}", "-", "-", "(info)", None)
    line(f"sidecar read ({o['sidecar_gb']:.2f} GB), xxh3-checked vs raw, s", f"{o['t_side_checked']:.2f}",
         f"{o['t_side_raw']:.2f}", f"{o['t_side_checked'] / o['t_side_raw']:.2f}x", "(info)", None)
    line("  zlib.crc32 of the same bytes instead, s", f"{o['t_crc']:.2f}", "-",
         f"{o['sidecar_gb'] / o['t_crc']:.1f}GB/s", "(info)", None)
    line(f"dataset of {ds['keys']:,} keys: build, s", f"{ds['t_where']:.2f}", f"{ds['t_plain']:.2f}",
         f"{ds['t_where'] / ds['t_plain']:.2f}x", "(info)", None)
    r_item = ds["item_where"] / ds["item_plain"]
    line("  per item ds[i] with where= vs without, us", f"{1e6 * ds['item_where']:.1f}", f"{1e6 * ds['item_plain']:.1f}",
         f"{r_item:.2f}x", "unchanged", r_item <= 1.15)
    n = nb["n"]
    for tag, label in (("1", "1 query"), ("64", "batch of 64")):
        r = nb[f"ours_{tag}"] / nb[f"bare_{tag}"]
        line(f"nearest top-1 {n:,}x{FEATURE_DIM}, {label}, ms", f"{1000 * nb[f'ours_{tag}']:.2f}", f"{1000 * nb[f'bare_{tag}']:.2f}",
             f"{r:.2f}x", "<= 1.2x", r <= 1.2)
        if f"faiss_{tag}" in nb:
            line(f"  vs faiss IndexFlatIP, {label}, ms", f"{1000 * nb[f'ours_{tag}']:.2f}", f"{1000 * nb[f'faiss_{tag}']:.2f}",
                 f"{nb[f'ours_{tag}'] / nb[f'faiss_{tag}']:.2f}x", "(info)", None)
    lines += report_sql(sq)
    print(f"{'metric':<42}{'ours':>16}{'baseline':>16}{'ratio':>9}{'target':>14}  result")
    print("\n".join(lines))
    print(f"\nwrite: table {w['table_mb']:,.0f} MB in memory -> shards {w['store_mb']:,.0f} MB + embedding sidecars "
          f"{w['sidecar_mb']:,.0f} MB on disk (bare write_table: {w['bare_mb']:,.0f} MB); bare {w['t_bare']:.2f} s, "
          f"bare+writer options {w['t_bare_opts']:.2f} s, StoreWriter {w['t_ours']:.2f} s of which fsync {w['t_fsync']:.2f} s")
    print(f"open: open_store {o['t_open']:.2f} s, ready {o['t_ready']:.2f} s, peak RSS {o['peak_mb']:,.0f} MB")
    print(f"dataset: where={WHERE!r} selected {ds['selected']:,} of {ds['keys']:,} keys; build with it "
          f"{ds['t_where']:.2f} s, without {ds['t_plain']:.2f} s (both open the store and load its arrays)")
    print(f"memory buffer: add_features {nb['t_add']:.2f} s, MemoryBuffer.open {nb['t_mopen']:.2f} s")
    for kind in ("faiss-ivf", "faiss-hnsw"):
        if kind in nb:
            k = nb[kind]
            print(f"{kind} {k['opts']}: build {k['build_s']:.1f} s, recall@1 vs exact {k['recall1']:.3f}, batch of 64 {k['ms_64']:.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="100k rows and 100k features instead of 2M and 1M")
    ap.add_argument("--phase", choices=["write", "open", "dataset", "nearest", "sql"], help=argparse.SUPPRESS)
    ap.add_argument("--work", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    rows, dim = (100_000, 384) if args.quick else (2_000_000, 384)
    if args.phase:
        if args.phase == "write":
            res = phase_write(args.work, rows, dim)
        elif args.phase == "open":
            res = phase_open(args.work, rows, dim, batches=200 if args.quick else 1000)
        elif args.phase == "dataset":
            res = phase_dataset(args.work, rows)
        elif args.phase == "sql":
            res = phase_sql(args.work, dim)
        else:
            res = phase_nearest(args.work, 100_000 if args.quick else 1_000_000, args.quick)
        print(json.dumps(res))
        return
    with tempfile.TemporaryDirectory(prefix="realad-bench-store-") as tmp:
        work = Path(tmp)
        print(f"{'quick' if args.quick else 'full'} mode: {rows:,} rows x {dim}-d, {os.cpu_count()} CPUs", flush=True)
        w = run_phase("write", work, args)
        o = run_phase("open", work, args)
        ds = run_phase("dataset", work, args)
        nb = run_phase("nearest", work, args)
        sq = run_phase("sql", work, args)
        report(w, o, nb, dim, ds, sq)


if __name__ == "__main__":
    main()
