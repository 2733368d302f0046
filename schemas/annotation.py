"""The Arrow schema of one stored annotation row.

One row = one frame annotated by one *annotation set* (model, strategy prompt, command prompt,
command mode, text encoder). :data:`COLUMNS` is the single definition of every column: its Arrow
type, whether it may be null, and what it means. The column table of docs/store.md is checked against it.

Types are chosen for readers: repeated strings are dictionary-encoded, one-hots are int8
fixed-size lists, embeddings are float32 fixed-size lists (Parquet stores them as plain lists;
the store's DuckDB view casts them back to ``FLOAT[D]``).
"""
from __future__ import annotations

import datetime as _dt
import hashlib
import json
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import pyarrow as pa

from schemas.commands import CATEGORIES, ONEHOT_SIZE, OPTIONS, PROB_SIZE
from schemas.errors import SchemaError

#: Bump when a column is added, removed or changes meaning. Readers refuse newer versions; a store of
#: an older one is refused with the command that rewrites it (``realad store upgrade``, store.upgrade).
#: History: 1, the first layout; 2 adds ``image_policy`` (part of the set identity: the blind baseline)
#: and ``strategy_finish`` / ``command_finish`` (why each attempt's generation ended).
SCHEMA_VERSION = 2

META_SCHEMA_VERSION = b"realad.schema_version"
META_EMBEDDING_DIM = b"realad.embedding_dim"
META_ENCODER_ID = b"realad.encoder_id"

_DICT = pa.dictionary(pa.int32(), pa.string())
_SMALL_DICT = pa.dictionary(pa.int8(), pa.string())


@dataclass(frozen=True)
class Column:
    name: str
    type: Callable[[int], pa.DataType]  # embedding_dim -> type
    nullable: bool
    doc: str


def _t(t: pa.DataType) -> Callable[[int], pa.DataType]:
    return lambda dim: t


COLUMNS: tuple[Column, ...] = (
    # identity of the frame
    Column("key", _t(pa.string()), False,
           "Frame key the planner joins on: nuScenes sample token, Bench2Drive `v1/<clip>_<frame>`, or the source's own key."),
    Column("source", _t(_DICT), False, "Dataset source that produced the frame (`nuscenes`, `bench2drive`, `folder`, `manifest`)."),
    Column("image_path", _t(pa.string()), False, "Absolute path of the front-camera image that was annotated."),
    Column("meta", _t(pa.string()), True, "JSON object of what else the source knows about the frame (scene, timestamp, clip, ...)."),
    # identity of the annotation set
    Column("annotation_set", _t(_DICT), False,
           "Id of the annotation set: hash of the model's identity (folder name and config digest, or hub id), backend, both prompt sha256s, command_mode and encoder_id. One row per (key, annotation_set) on read."),
    Column("model_id", _t(_DICT), False, "The VLM: local path or hub id as given by the user."),
    Column("backend", _t(_DICT), False, "Backend that ran the VLM (`hf`, `minicpm-v2.5`, `qwen-vl-chat`, ...)."),
    Column("command_mode", _t(_SMALL_DICT), False, "`free` (one-hot prompt), `constrained` (decoding restricted to valid answers) or `probs` (probability prompt)."),
    Column("strategy_prompt_id", _t(_DICT), False, "Id of the strategy prompt (e.g. `paper_strategy`)."),
    Column("strategy_prompt_sha256", _t(_DICT), False, "sha256 of the exact strategy prompt text."),
    Column("command_prompt_id", _t(_DICT), False, "Id of the command prompt (e.g. `paper_command`)."),
    Column("command_prompt_sha256", _t(_DICT), False, "sha256 of the exact command prompt text."),
    Column("encoder_id", _t(_DICT), False, "Text encoder that embedded the strategy (e.g. `sentence-transformers/all-MiniLM-L6-v2`)."),
    Column("image_policy", _t(_SMALL_DICT), False,
           "What image the VLM was sent: `frame` (the frame) or `blank` (a mid-grey image of the frame's size: the blind baseline, `realad annotate --image-policy blank`). Since schema 2; `frame` in upgraded stores."),
    # strategy
    Column("strategy_text", _t(pa.string()), True, "Cleaned strategy text of the accepted (or last) answer; null when no answer was produced."),
    Column("strategy_valid", _t(pa.bool_()), False, "Whether the strategy answer passed `annotate.parse.parse_strategy`."),
    Column("strategy_error", _t(pa.string()), True, "Why the last strategy answer was invalid; null when valid."),
    Column("strategy_embedding", lambda dim: pa.list_(pa.float32(), dim), True,
           "Text-encoder embedding of `strategy_text` (float32[D], L2-normalised); null when the strategy is invalid."),
    # commands
    *(Column(cat, _t(_SMALL_DICT), True, f"Chosen {cat} command, one of {', '.join(OPTIONS[cat])}; null when invalid.")
      for cat in CATEGORIES),
    Column("command_valid", _t(pa.bool_()), False, "Whether the command answer passed validation (`parse_command`, or `parse_command_probs` in probs mode)."),
    Column("command_error", _t(pa.string()), True, "Why the last command answer was invalid; null when valid."),
    Column("command_onehot", _t(pa.list_(pa.int8(), ONEHOT_SIZE)), True,
           "int8[12] one-hot in `schemas.ONEHOT_SLOTS` order (direction, lane, speed, emergency); in probs mode the argmax (speed over its three one-hot options, STOP excluded); null when invalid."),
    Column("command_probs", _t(pa.list_(pa.float32(), PROB_SIZE)), True,
           "float32[13] probabilities in `schemas.PROB_SLOTS` order (speed has STOP); probs mode only."),
    # attempts and raw answers: nothing is lost
    Column("strategy_attempts", _t(pa.int16()), False, "Strategy answers generated for this frame (1 = valid first try)."),
    Column("command_attempts", _t(pa.int16()), False, "Command answers generated for this frame."),
    Column("strategy_raw", _t(pa.list_(pa.string())), False, "Every raw strategy answer, one per attempt, in order."),
    Column("command_raw", _t(pa.list_(pa.string())), False, "Every raw command answer, one per attempt, in order."),
    Column("strategy_seeds", _t(pa.list_(pa.int64())), False, "Seed of each strategy attempt; null entry = greedy decoding."),
    Column("command_seeds", _t(pa.list_(pa.int64())), False, "Seed of each command attempt; null entry = greedy decoding."),
    Column("strategy_finish", _t(pa.list_(pa.string())), False,
           "Why each strategy attempt's generation ended: `stop` (end of answer), `length` (cut by `max_new_tokens`), or null where the backend does not say. Since schema 2; nulls in upgraded stores."),
    Column("command_finish", _t(pa.list_(pa.string())), False, "Why each command attempt's generation ended, as `strategy_finish`."),
    # bookkeeping
    Column("error", _t(pa.string()), True, "Data or runtime error for the frame (unreadable image, missing file, backend failure); null when none."),
    Column("run_id", _t(_DICT), False, "Id of the `realad annotate` run that wrote the row."),
    Column("created_at", _t(pa.timestamp("us", tz="UTC")), False, "When the row was produced (UTC)."),
)

COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)


def annotation_schema(embedding_dim: int, encoder_id: str | None = None) -> pa.Schema:
    """The Arrow schema of an annotation row for embeddings of size ``embedding_dim``."""
    if not isinstance(embedding_dim, (int, np.integer)) or embedding_dim <= 0:
        raise SchemaError(f"embedding_dim must be a positive int, got {embedding_dim!r}")
    meta = {META_SCHEMA_VERSION: str(SCHEMA_VERSION).encode(), META_EMBEDDING_DIM: str(int(embedding_dim)).encode()}
    if encoder_id is not None:
        meta[META_ENCODER_ID] = encoder_id.encode()
    return pa.schema([pa.field(c.name, c.type(int(embedding_dim)), nullable=c.nullable) for c in COLUMNS], metadata=meta)


def schema_embedding_dim(schema: pa.Schema) -> int:
    """Embedding size recorded in a schema (metadata first, then the column's list size)."""
    md = schema.metadata or {}
    if META_EMBEDDING_DIM in md:
        return int(md[META_EMBEDDING_DIM])
    t = schema.field("strategy_embedding").type
    if pa.types.is_fixed_size_list(t):
        return t.list_size
    raise SchemaError("schema records no embedding size")


#: The columns that identify an annotation set (the store's manifest keeps them per set id).
SET_COLUMNS: tuple[str, ...] = (
    "model_id", "backend", "command_mode", "strategy_prompt_id", "strategy_prompt_sha256",
    "command_prompt_id", "command_prompt_sha256", "encoder_id", "image_policy",
)
#: ``image_policy`` values: the frame itself, or a mid-grey image of its size (the blind baseline).
IMAGE_POLICIES: tuple[str, ...] = ("frame", "blank")


def annotation_set_id(*, model_key: str, backend: str, strategy_prompt_sha256: str, command_prompt_sha256: str,
                      command_mode: str, encoder_id: str, image_policy: str = "frame") -> str:
    """Stable id of an annotation set; rows of one set are interchangeable answers for a key.

    ``model_key`` is the model's location-free identity (``annotate.identity.model_identity``), not
    the path as typed, so ``/models/x`` and ``/models/x/`` (or the same model mounted elsewhere)
    are one set and resume works across machines. ``image_policy`` enters the hash only when it is
    not ``frame``, so every set written before the policy existed keeps its id.
    """
    parts = [model_key, backend, strategy_prompt_sha256, command_prompt_sha256, command_mode, encoder_id]
    if image_policy != "frame":
        parts.append(image_policy)
    blob = json.dumps(parts)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def set_identity(*, model_id: str, model_key: str, backend: str, command_mode: str, strategy_prompt_id: str,
                 strategy_prompt_sha256: str, command_prompt_id: str, command_prompt_sha256: str,
                 encoder_id: str, image_policy: str = "frame") -> dict[str, str]:
    """The :data:`SET_COLUMNS` of a row plus its ``annotation_set`` id: what every writer puts in each row."""
    if image_policy not in IMAGE_POLICIES:
        raise ValueError(f"image_policy must be one of {', '.join(IMAGE_POLICIES)}, got {image_policy!r}")
    fields = dict(model_id=model_id, backend=backend, command_mode=command_mode,
                  strategy_prompt_id=strategy_prompt_id, strategy_prompt_sha256=strategy_prompt_sha256,
                  command_prompt_id=command_prompt_id, command_prompt_sha256=command_prompt_sha256,
                  encoder_id=encoder_id, image_policy=image_policy)
    fields["annotation_set"] = annotation_set_id(
        model_key=model_key, backend=backend, strategy_prompt_sha256=strategy_prompt_sha256,
        command_prompt_sha256=command_prompt_sha256, command_mode=command_mode, encoder_id=encoder_id,
        image_policy=image_policy)
    return fields


_DEFAULTS: dict[str, Any] = {
    "meta": None, "strategy_text": None, "strategy_error": None, "strategy_embedding": None,
    "direction": None, "lane": None, "speed": None, "emergency": None,
    "command_error": None, "command_onehot": None, "command_probs": None, "error": None,
    "strategy_attempts": 0, "command_attempts": 0,
    "strategy_raw": [], "command_raw": [], "strategy_seeds": [], "command_seeds": [],
    "strategy_finish": [], "command_finish": [], "image_policy": "frame",
    "strategy_valid": False, "command_valid": False,
}


def unicode_problem(text: str) -> str | None:
    """Why ``text`` cannot go into a string column (Arrow strings are UTF-8), or None when it can: a lone
    surrogate, which JSON's ``"\\ud800"`` and a file name that is not UTF-8 decode to in Python. A
    reader refuses such text when it reads it, naming where; the store's writer would fail on the
    whole shard, losing its good rows with it."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        return f"not valid Unicode (a lone surrogate, U+{ord(text[exc.start]):04X}, at character {exc.start + 1})"
    return None


def _fixed_list(values: list, dim: int, dtype, name: str) -> pa.Array:
    """Build a fixed-size list array from rows of vectors (or None), checking each row's size."""
    n = len(values)
    mask = np.array([v is None for v in values], dtype=bool)
    flat = np.zeros((n, dim), dtype=dtype)
    for i, v in enumerate(values):
        if v is None:
            continue
        arr = np.asarray(v, dtype=dtype).reshape(-1)
        if arr.shape[0] != dim:
            raise SchemaError(f"column {name!r}, row {i}: expected {dim} values, got {arr.shape[0]}")
        flat[i] = arr
    child = pa.array(flat.reshape(-1), type=pa.from_numpy_dtype(np.dtype(dtype)))
    return pa.FixedSizeListArray.from_arrays(child, dim, mask=pa.array(mask) if mask.any() else None)


def rows_to_table(rows: Iterable[Mapping[str, Any]], embedding_dim: int, encoder_id: str | None = None) -> pa.Table:
    """Build a table of the annotation schema from row dicts.

    Optional columns may be omitted (they default to null / empty / 0). Unknown keys, missing
    required keys and vectors of the wrong size raise ``ValueError`` naming the column and row.
    """
    rows = list(rows)
    schema = annotation_schema(embedding_dim, encoder_id)
    known = set(COLUMN_NAMES)
    for i, r in enumerate(rows):
        extra = set(r) - known
        if extra:
            raise SchemaError(f"row {i}: unknown column(s) {sorted(extra)}")
    arrays = []
    now = _dt.datetime.now(_dt.timezone.utc)
    for field in schema:
        name = field.name
        if name == "created_at":
            vals = [r.get(name) or now for r in rows]
        elif name in _DEFAULTS:
            d = _DEFAULTS[name]
            vals = [r.get(name, d if not isinstance(d, list) else []) for r in rows]
        else:
            missing = [i for i, r in enumerate(rows) if r.get(name) is None]
            if missing:
                raise SchemaError(f"column {name!r} is required; missing in row(s) {missing[:5]}")
            vals = [r[name] for r in rows]
        t = field.type
        if pa.types.is_fixed_size_list(t):
            arrays.append(_fixed_list(vals, t.list_size, t.value_type.to_pandas_dtype(), name))
        else:
            try:
                arrays.append(pa.array(vals, type=t))
            except (pa.ArrowInvalid, pa.ArrowTypeError, TypeError) as exc:
                raise SchemaError(f"column {name!r}: {exc}") from exc
    return pa.Table.from_arrays(arrays, schema=schema)


def _type_name(t: pa.DataType) -> str:
    if pa.types.is_dictionary(t):
        return f"string (dictionary, {t.index_type} indices)"
    if pa.types.is_fixed_size_list(t):
        return f"{t.value_type}[{t.list_size}]"
    if pa.types.is_list(t):
        return f"list<{t.value_type}>"
    return str(t)


def columns_markdown(embedding_dim_name: str = "D") -> str:
    """The table of columns of docs/store.md, rendered from :data:`COLUMNS` (a test keeps them equal)."""
    lines = ["| column | type | null | meaning |", "| --- | --- | --- | --- |"]
    for c in COLUMNS:
        t = c.type(384)
        name = _type_name(t).replace("[384]", f"[{embedding_dim_name}]")
        lines.append(f"| `{c.name}` | {name} | {'yes' if c.nullable else 'no'} | {c.doc} |")
    return "\n".join(lines)
