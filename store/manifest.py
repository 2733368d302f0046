"""The store's manifest: the one list of committed shards, and the lock that guards its updates.

Layout of a store folder, every path named by a constant here (README.md and docs/store.md draw the same tree)::

    STORE/
      manifest.json                  MANIFEST_NAME: the manifest (replaced atomically; readers trust
                                     only its file list)
      .lock                          LOCK_NAME: fcntl lock file; writers hold it exclusively while
                                     updating the manifest
      shards/                        SHARD_DIR
        *.parquet                    the shards (the source of truth; DuckDB reads these)
        *.emb.f32                    per shard, its embeddings as raw float32: a derived read cache
                                     for lookups (``store.sidecar``), named in the entry's "sidecar"
        .compact.lock                COMPACT_LOCK_NAME: held by ``realad store compact``
      runs/<run_id>.json             RUNS_DIR: one record per ``realad annotate`` / ``realad embed``
                                     run (:class:`store.runs.RunRecord`)
      reference/reference.parquet    REFERENCE_FILE: reference commands (``realad store add-reference``)
      reviews/reviews.parquet        REVIEWS_FILE: human verdicts (``realad store add-reviews``)
      features/<feature_set>/        FEATURES_DIR: the memory buffer's feature sets (``store.memory``),
        manifest.json                  each with its own manifest ("format": FEATURES_FORMAT)
        part-*.parquet

Versions (docs/store.md, "Versions"): ``manifest_version`` (:data:`MANIFEST_VERSION`) is
the layout of ``manifest.json``, ``schema_version`` (``schemas.SCHEMA_VERSION``) the row columns.
A newer one than this code knows is refused ("upgrade realad-annotate"); an older schema is
refused with the command that rewrites the store (:data:`UPGRADE_COMMAND`). Both manifests carry
one tag style: ``"format": <name>`` plus an integer ``"manifest_version"``.

Readers never glob the folder: a shard exists for them once the manifest lists it, and it is listed
only after it and its sidecar were written whole. Stray files (temp files, foreign Parquet, unlisted
sidecars) are ignored. A shard entry: ``file``, ``rows``, ``size`` (bytes), ``sets`` (rows per
annotation set), ``run_id``, ``chunk``, ``created_at`` and ``sidecar`` (``file``, ``column``,
``dtype``, ``shape``, ``size``, ``sample_blake2b``, ``checksum``; absent in stores written before
sidecars, whose lookups decode the Parquet column). Every entry's fields are type-checked on read:
a hand-edited entry with, say, ``"sets": {"id": "24"}`` is refused in one line naming the manifest,
the entry and the field.

``retired`` lists files that compaction took out of the manifest and is about to delete (file
name, size, inode, mtime): if it is killed while deleting, the next compaction or ``realad store
verify --fix`` finishes the job, deleting a file only while it is still the very file that was
retired (same inode, size and mtime) and no entry lists that name again.

The lock: ``STORE/.lock`` may be deleted by a person or a cleanup job at any time, and a writer
arriving then would lock a new inode while another still holds the old one. :func:`locked`
therefore also flocks the store folder itself, and re-takes the file lock until the path still
names the inode it locked (see :func:`flocked`).
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import fcntl
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from schemas import SCHEMA_VERSION
from store.atomic import atomic_write_bytes
from store.errors import FeatureError, NotAStoreError, StoreError, StoreMismatchError

MANIFEST_NAME = "manifest.json"
LOCK_NAME = ".lock"
SHARD_DIR = "shards"
COMPACT_LOCK_NAME = ".compact.lock"
RUNS_DIR = "runs"
REFERENCE_FILE = "reference/reference.parquet"
REVIEWS_FILE = "reviews/reviews.parquet"
FEATURES_DIR = "features"
FORMAT = "realad-store"
#: ``format`` of a feature set's manifest (``features/<feature_set>/manifest.json``).
FEATURES_FORMAT = "realad-features"
#: Version of a feature set manifest's layout.
FEATURES_MANIFEST_VERSION = 1
#: The tag a feature manifest had in realad-annotate 0.1, before it took the store manifest's style
#: (:meth:`FeatureManifest.from_json` still reads it, as manifest_version 1).
OLD_FEATURES_FORMAT = "realad.features/1"
#: Version of the manifest's own layout (independent of the row schema version).
MANIFEST_VERSION = 1
#: What rewrites a store of an older schema version (:func:`store.upgrade.upgrade`).
UPGRADE_COMMAND = "realad store upgrade STORE"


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
    #: Files compaction unlisted and is deleting (see the module docstring); usually empty.
    retired: list[dict[str, Any]] = field(default_factory=list)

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
            **({"retired": self.retired} if self.retired else {}),
        }

    @classmethod
    def from_json(cls, data: Any, where: str, *, allow_older: bool = False) -> Manifest:
        """Parse and check a manifest document; ``where`` names the file in errors. ``allow_older``
        lets an older schema version through (only :mod:`store.upgrade` reads those)."""
        if not isinstance(data, dict) or data.get("format") != FORMAT:
            raise StoreError(f"{where}: not a realad store manifest (no \"format\": \"{FORMAT}\")")
        try:
            mver = int(data["manifest_version"])
            sver = int(data["schema_version"])
            dim = int(data["embedding_dim"])
            enc = str(data["encoder_id"])
            shards = list(data["shards"])
            sets = dict(data.get("annotation_sets", {}))
            retired = [r for r in data.get("retired", []) if isinstance(r, dict) and isinstance(r.get("file"), str)]
        except (KeyError, TypeError, ValueError) as exc:
            raise StoreError(f"{where}: malformed manifest ({type(exc).__name__}: {exc})") from exc
        if mver > MANIFEST_VERSION or sver > SCHEMA_VERSION:
            raise StoreMismatchError(
                f"{where}: written by a newer version (manifest_version {mver}, schema_version {sver}); "
                f"this reader supports manifest_version <= {MANIFEST_VERSION}, schema_version <= {SCHEMA_VERSION}. "
                "Upgrade realad-annotate to read it.")
        if sver < SCHEMA_VERSION and not allow_older:
            raise StoreMismatchError(
                f"{where}: written with schema_version {sver}, older than this version's {SCHEMA_VERSION}; "
                f"rewrite it with `{UPGRADE_COMMAND.replace('STORE', str(Path(where).parent))}`")
        for i, s in enumerate(shards):
            _check_entry(s, i, where)
        for sid, info in sets.items():
            if not isinstance(info, dict):
                raise StoreError(f"{where}: annotation_sets entry {sid!r} is malformed: must be an object of the set's "
                                 f"identity (model_id, backend, ...), got {_short(info)}")
        return cls(embedding_dim=dim, encoder_id=enc, schema_version=sver, created_at=str(data.get("created_at", "")),
                   shards=shards, annotation_sets=sets, retired=retired)


@dataclass
class FeatureManifest:
    """The typed form of a feature set's manifest, ``features/<feature_set>/manifest.json``
    (:mod:`store.memory`): its vectors' size, its parts in write order (file, rows) and their rows.
    Fields a manifest has beyond these are kept in ``extra`` and written back."""

    feature_set: str
    dim: int
    parts: list[dict[str, Any]] = field(default_factory=list)  # {"file": name, "rows": n}, in write order
    rows: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"format": FEATURES_FORMAT, "manifest_version": FEATURES_MANIFEST_VERSION, "feature_set": self.feature_set,
                "dim": self.dim, "parts": self.parts, "rows": self.rows, **self.extra}

    @classmethod
    def from_json(cls, data: Any, where: str) -> FeatureManifest:
        """Parse and check a feature manifest; ``where`` names the file in errors. The one place a
        0.1 manifest (:data:`OLD_FEATURES_FORMAT`) is read."""
        if isinstance(data, dict) and data.get("format") == OLD_FEATURES_FORMAT:
            data = dict(data, format=FEATURES_FORMAT, manifest_version=1)
        if not isinstance(data, dict) or data.get("format") != FEATURES_FORMAT:
            got = data.get("format") if isinstance(data, dict) else data
            raise FeatureError(f"{where}: unknown format {got!r}, expected {FEATURES_FORMAT!r}")
        version = data.get("manifest_version")
        if not isinstance(version, int) or version > FEATURES_MANIFEST_VERSION:
            raise FeatureError(f"{where}: manifest_version {version!r}: written by a newer version of realad-annotate "
                               f"(this one reads <= {FEATURES_MANIFEST_VERSION}); upgrade it to read this feature set")
        parts = data.get("parts")
        if (not _is_count(data.get("dim")) or not isinstance(parts, list) or not _is_count(data.get("rows"))
                or not all(isinstance(p, dict) and isinstance(p.get("file"), str) and _is_count(p.get("rows"))
                           for p in parts)):
            raise FeatureError(f"{where}: malformed feature manifest (dim, rows and parts [{{file, rows}}] are required)")
        known = {"format", "manifest_version", "feature_set", "dim", "parts", "rows"}
        return cls(feature_set=str(data.get("feature_set", "")), dim=int(data["dim"]), parts=[dict(p) for p in parts],
                   rows=int(data["rows"]), extra={k: v for k, v in data.items() if k not in known})


def _short(value: Any, width: int = 80) -> str:
    text = repr(value)
    return text if len(text) <= width else text[:width - 3] + "..."


def _is_count(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _check_entry(s: Any, i: int, where: str) -> None:
    """Refuse a shard entry whose fields have the wrong types, in one line naming entry and field."""
    if not isinstance(s, dict):
        raise StoreError(f"{where}: shard entry {i} is malformed: must be an object, got {_short(s)}")
    if not isinstance(s.get("file"), str) or not s["file"]:
        raise StoreError(f"{where}: shard entry {i} is malformed: field 'file' must be a file name, got {_short(s.get('file'))}")
    name = f"shard entry {i} ({s['file']}) is malformed"
    if not _is_count(s.get("rows")):
        raise StoreError(f"{where}: {name}: field 'rows' must be a row count (integer >= 0), got {_short(s.get('rows'))}")
    for key in ("size", "chunk"):
        if key in s and not _is_count(s[key]):
            raise StoreError(f"{where}: {name}: field {key!r} must be an integer >= 0, got {_short(s[key])}")
    for key in ("run_id", "created_at"):
        if key in s and not isinstance(s[key], str):
            raise StoreError(f"{where}: {name}: field {key!r} must be a string, got {_short(s[key])}")
    if "run_ids" in s and not (isinstance(s["run_ids"], list) and all(isinstance(r, str) for r in s["run_ids"])):
        raise StoreError(f"{where}: {name}: field 'run_ids' must be a list of run ids, got {_short(s['run_ids'])}")
    if "sets" in s:
        sets = s["sets"]
        if not (isinstance(sets, dict) and all(isinstance(k, str) and _is_count(v) for k, v in sets.items())):
            raise StoreError(f"{where}: {name}: field 'sets' must map annotation set ids to row counts "
                             f"(integers >= 0), got {_short(sets)}")
        if sum(sets.values()) != s["rows"]:
            raise StoreError(f"{where}: {name}: field 'sets' counts {sum(sets.values())} rows, field 'rows' says {s['rows']}")
    # "sidecar" is checked where it is used (store.sidecar.check_sidecar): a bad record only
    # makes lookups decode the Parquet, it never makes the shard unreadable


def not_a_folder(root: str | os.PathLike) -> str:
    """Why ``root`` (which is not a folder) cannot be a store, in one line."""
    root = Path(root)
    if root.exists():
        return f"{root} is a file, expected a store folder" if root.is_file() else \
            f"{root} is not a folder (a special file?), expected a store folder"
    return f"{root}: no such store (folder does not exist)"


def read_feature_manifest(folder: str | os.PathLike) -> FeatureManifest | None:
    """The manifest of the feature set in ``folder`` (``features/<feature_set>``), or None when it has
    none yet; :class:`store.errors.FeatureError` for a manifest that cannot be read as one."""
    path = Path(folder) / MANIFEST_NAME
    if not path.exists():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise FeatureError(f"{path}: not valid JSON ({exc})") from exc
    return FeatureManifest.from_json(data, str(path))


def manifest_path(root: str | os.PathLike) -> Path:
    return Path(root) / MANIFEST_NAME


def read_manifest(root: str | os.PathLike, *, allow_older: bool = False) -> Manifest | None:
    """The store's manifest, or None when the store has none yet (folder missing or never written).

    Raises :class:`StoreError` naming the file when it is unreadable, not JSON, or malformed, and
    :class:`StoreMismatchError` for another schema version (an older one only unless ``allow_older``).
    """
    path = manifest_path(root)
    if os.path.exists(root) and not os.path.isdir(root):
        raise NotAStoreError(not_a_folder(root))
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
    return Manifest.from_json(data, str(path), allow_older=allow_older)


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
    with flocked(Path(root), LOCK_NAME):
        yield


def _flock(fd: int, blocking: bool) -> bool:
    """flock ``fd`` exclusively; False when ``blocking`` is off and another process holds it."""
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if blocking else fcntl.LOCK_NB))
        return True
    except BlockingIOError:
        return False


def _lock_folder(folder: Path, blocking: bool) -> tuple[int | None, bool]:
    """flock the folder itself (its inode lives as long as the folder: no file deletion undoes it).

    Returns (descriptor or None where the filesystem cannot flock a folder, e.g. NFS, which
    emulates flock with write locks that need a file opened for writing; got it).
    """
    try:
        fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return None, True
    try:
        return fd, _flock(fd, blocking)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EBADF, errno.EINVAL, errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP):
            return None, True
        raise


def _lock_file(path: Path, blocking: bool) -> int | None:
    """flock ``path`` (created if needed), re-taken until the path still names the locked inode
    (a file deleted or replaced meanwhile guards nothing); the descriptor, None when busy."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            if not _flock(fd, blocking):
                os.close(fd)
                return None
            held = os.fstat(fd)
            try:
                now = os.stat(path)
                same = (held.st_dev, held.st_ino) == (now.st_dev, now.st_ino)
            except FileNotFoundError:
                same = False
        except BaseException:
            os.close(fd)  # closing the descriptor drops the lock
            raise
        if same:
            return fd
        os.close(fd)


@contextlib.contextmanager
def flocked(root: Path, name: str, *, anchor: Path | None = None, blocking: bool = True) -> Iterator[bool]:
    """Hold an exclusive lock named ``root/name`` for the block (yields True; with
    ``blocking=False`` yields False at once instead of waiting when another process holds it).

    Two flocks, taken in this order: on the folder ``anchor`` (default ``root``) itself, whose
    inode no file deletion can replace, and on the file ``root/name``, re-taken after locking
    until the path still names the locked inode (``os.fstat`` vs ``os.stat``). A lock file can be
    deleted by a person or a cleanup job at any time, and a second writer then locks a new inode
    while the first still holds the old one: the folder lock keeps them exclusive all the same.
    Where a filesystem cannot flock folders (NFS), the file lock alone guards, as it always did.
    One lock name per anchor folder: another lock in the same folder needs another anchor.
    """
    if os.path.exists(root) and not os.path.isdir(root):
        raise NotAStoreError(not_a_folder(root))
    anchor = root if anchor is None else anchor
    for folder in (root, anchor):
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:  # a parent that is a file, no permission, a read-only filesystem
            raise StoreError(f"{folder}: cannot create the folder ({exc.strerror or exc})") from None
    dfd, got = _lock_folder(anchor, blocking)
    if not got:
        os.close(dfd)
        yield False
        return
    try:
        fd = _lock_file(root / name, blocking)
        if fd is None:
            yield False
            return
        try:
            yield True
        finally:
            os.close(fd)  # drops its flock
    finally:
        if dfd is not None:
            os.close(dfd)
