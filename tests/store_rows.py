"""Synthetic annotation rows for store tests (shared by the store's test modules).

Rows are built through ``schemas.rows_to_table`` with deterministic content derived from the key,
so a test can recompute what a lookup must return (:func:`expected_embedding`).
"""
from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from schemas import ALL_COMBINATIONS, CATEGORIES, format_command, onehot, rows_to_table, set_identity

ENCODER = "test/encoder"


def set_fields(model_id: str = "test/model", command_mode: str = "free", encoder_id: str = ENCODER) -> dict[str, Any]:
    """The columns that identify an annotation set, with its id."""
    return set_identity(model_id=model_id, model_key=model_id, backend="hf", command_mode=command_mode,
                        strategy_prompt_id="paper_strategy", strategy_prompt_sha256="s" * 64,
                        command_prompt_id="paper_command", command_prompt_sha256="c" * 64, encoder_id=encoder_id)


def _seed(key: str, salt: str) -> int:
    return int.from_bytes(hashlib.sha256(f"{salt}:{key}".encode()).digest()[:8], "little")


def expected_embedding(key: str, dim: int, salt: str = "") -> np.ndarray:
    """The unit-norm float32 embedding :func:`make_rows` gives ``key`` (with the same ``salt``)."""
    v = np.random.default_rng(_seed(key, salt)).standard_normal(dim).astype(np.float32)
    return v / np.linalg.norm(v)


def expected_choices(key: str, salt: str = "") -> dict[str, str]:
    """The command choices :func:`make_rows` gives ``key``."""
    return dict(ALL_COMBINATIONS[_seed(key, "cmd" + salt) % len(ALL_COMBINATIONS)])


def make_rows(keys: Sequence[str], dim: int, *, salt: str = "", invalid: Sequence[str] = (),
              created_at: dt.datetime | None = None, run_id: str = "test-run",
              encoder_id: str = ENCODER, **set_kw: Any) -> list[dict[str, Any]]:
    """One valid annotation row per key (keys in ``invalid`` get an invalid strategy and command)."""
    fields = set_fields(encoder_id=encoder_id, **set_kw)
    bad = set(invalid)
    rows = []
    for k in keys:
        choices = expected_choices(k, salt)
        row: dict[str, Any] = {"key": k, "source": "folder", "image_path": f"/data/{k}.jpg", **fields,
                               "run_id": run_id, "strategy_attempts": 1, "command_attempts": 1,
                               "strategy_seeds": [None], "command_seeds": [None]}
        if created_at is not None:
            row["created_at"] = created_at
        if k in bad:
            row.update(strategy_valid=False, strategy_error="empty answer",
                       command_valid=False, command_error="no Direction Control line",
                       strategy_attempts=2, command_attempts=2, strategy_seeds=[None, 7], command_seeds=[None, 8])
            row["strategy_raw"] = ["", " "]
            row["command_raw"] = ["???", "!!!"]
        else:
            text = f"Drive carefully near {k}{salt}."
            row.update(strategy_text=text, strategy_valid=True, strategy_raw=[text],
                       strategy_embedding=expected_embedding(k, dim, salt),
                       command_valid=True, command_raw=[format_command(choices)],
                       command_onehot=onehot(choices), **{c: choices[c] for c in CATEGORIES})
        rows.append(row)
    return rows


def make_table(keys: Sequence[str], dim: int, encoder_id: str = ENCODER, **kw: Any) -> pa.Table:
    """:func:`make_rows` as a table of the annotation schema."""
    return rows_to_table(make_rows(keys, dim, encoder_id=encoder_id, **kw), dim, encoder_id)


def write_small_store(root: Path, dim: int = 8) -> Path:
    """A store of 16 keys ``k0`` .. ``k15`` in two shards (10 + 6 rows), one annotation set."""
    from store import StoreWriter

    w = StoreWriter(root, embedding_dim=dim, encoder_id=ENCODER, run_id="r1")
    w.write(make_table([f"k{i}" for i in range(10)], dim))
    w.write(make_table([f"k{i}" for i in range(10, 16)], dim))
    return root
