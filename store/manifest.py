"""The store's manifest: the one list of committed shards, and the lock that guards its updates.

Layout of a store folder::

    STORE/manifest.json      the manifest (replaced atomically; readers trust only its file list)
    STORE/.lock              fcntl lock file; writers hold it exclusively while updating the manifest
    STORE/shards/*.parquet   the shards (the source of truth; DuckDB reads these)
    STORE/shards/*.emb.f32   per shard, its embeddings as raw float32: a derived read cache for
                             lookups (``store.sidecar``), named in the shard's entry under "sidecar"

Readers never glob the folder: a shard exists for them once the manifest lists it, and it is listed
only after it and its sidecar were written whole. Stray files (temp files, foreign Parquet, unlisted
sidecars) are ignored. A shard entry: ``file``, ``rows``, ``size`` (bytes), ``sets`` (rows per
annotation set), ``run_id``, ``chunk``, ``created_at`` and ``sidecar`` (``file``, ``column``,
``dtype``, ``shape``, ``size``, ``sample_blake2b``; absent in stores written before sidecars, whose
lookups decode the Parquet column).
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

from schemas import SCHEMA_VERSION
from store.atomic import atomic_write_bytes
from store.errors import StoreError, StoreMismatchError

MANIFEST_NAME = "manifest.json"
LOCK_NAME = ".lock"
SHARD_DIR = "shards"
FORMAT = "realad-store"
#: Version of the manifest's own layout (independent of the row schema version).
MANIFEST_VERSION = 1


def utc_now() -> str:
    """Current UTC time as ISO 8601 (the manifest's time format)."""
    return _dt.datetime.now(_dt.timezone.utc).isoformat()


@dataclass
class Manifest:
    """What the store holds: its fixed properties and its committed shards, in commit order.

    ``annotation_sets`` maps a set id to what identifies it (model, prompts, mode, encoder);
    each shard entry lists rows per set under ``sets`` so readers can skip shards without opening them.
    """

    embedding_dim: int
    encoder_id: str
    schema_version: int = SCHEMA_VERSION
    created_at: str = field(default_factory=utc_now)
    shards: list[dict[str, Any]] = field(default_factory=list)
    annotation_sets: dict[str, dict[str, Any]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "manifest_version": MANIFEST_VERSION,
            "schema_version": self.schema_version,
            "embedding_dim": self.embedding_dim,
            "encoder_id": self.encoder_id,
            "created_at": self.created_at,
            "annotation_sets": self.annotation_sets,
            "shards": self.shards,
        }

    @classmethod
    def from_json(cls, data: Any, where: str) -> "Manifest":
        """Parse and check a manifest document; ``where`` names the file in errors."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise StoreError(f"{where}: not a realad store manifest (no \"format\": \"{FORMAT}\")")
        try:
            mver = int(data["manifest_version"])
            sver = int(data["schema_version"])
            dim = int(data["embedding_dim"])
            enc = str(data["encoder_id"])
            shards = list(data["shards"])
            sets = dict(data.get("annotation_sets", {}))
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{where}: malformed manifest ({type(exc).__name__}: {exc})") from exc
        if mver > MANIFEST_VERSION or sver > SCHEMA_VERSION:
            raise StoreMismatchError(
                f"{where}: written by a newer version (manifest_version {mver}, schema_version {sver}); "
                f"this reader supports manifest_version <= {MANIFEST_VERSION}, schema_version <= {SCHEMA_VERSION}. "
                "Upgrade realad-annotate to read it.")
        for i, s in enumerate(shards):
            if not isinstance(s, dict) or not isinstance(s.get("file"), str) or not isinstance(s.get("rows"), int):
                raise StoreError(f"{where}: shard entry {i} is malformed: {s!r}")
        return cls(embedding_dim=dim, encoder_id=enc, schema_version=sver, created_at=str(data.get("created_at", "")),
                   shards=shards, annotation_sets=sets)


def manifest_path(root: str | os.PathLike) -> Path:
    return Path(root) / MANIFEST_NAME


def read_manifest(root: str | os.PathLike) -> Manifest | None:
    """The store's manifest, or None when the store has none yet (folder missing or never written).

    Raises :class:`StoreError` naming the file when it is unreadable, not JSON, or malformed.
    """
    path = manifest_path(root)
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise StoreError(f"{path}: cannot read manifest: {exc}") from exc
    try:
        data = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StoreError(f"{path}: corrupt manifest (not valid JSON: {exc})") from exc
    return Manifest.from_json(data, str(path))


def write_manifest(root: str | os.PathLike, manifest: Manifest) -> None:
    """Replace the manifest atomically. Call only while holding :func:`locked`."""
    blob = json.dumps(manifest.to_json(), indent=1, sort_keys=False).encode()
    atomic_write_bytes(manifest_path(root), blob + b"\n")


@contextlib.contextmanager
def locked(root: str | os.PathLike) -> Iterator[None]:
    """Hold the store's exclusive update lock (``STORE/.lock``, fcntl.flock) for the block.

    Every manifest update is read-modify-write under this lock, so concurrent writers (processes,
    or machines sharing a filesystem with working flock) never drop each other's entries.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    fd = os.open(root / LOCK_NAME, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)
