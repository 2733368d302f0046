"""A store's run records, read side: ``STORE/runs/<run_id>.json``.

``realad annotate`` writes one per run (its configuration, the encoder it loaded with its folder,
its summary); ``realad embed`` writes one with ``"kind": "embed"`` naming the store and annotation
sets its rows came from. Readers use them for two things:

- :func:`encoder_folders`: where the encoder with a given id was loaded from, so ``embed()`` in
  SQL and ``Store.search`` can load the store's own encoder without being told;
- :func:`embedding_origins`: for each annotation set written by ``realad embed``, the source store,
  the source set and the run, shown by ``realad stats`` and ``realad show``.

A record that cannot be parsed is ignored here (it is a log, not the store's truth: the manifest is).
"""
from __future__ import annotations

import datetime as _dt
import json
import os
import uuid
from collections.abc import Iterator
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from store.atomic import atomic_write_bytes
from store.errors import StoreError
from store.files import read_small_file
from store.manifest import RUNS_DIR

#: ``kind`` of a record written by ``realad embed`` (annotate's records carry no kind).
EMBED_KIND = "embed"
#: Config field names of realad-annotate 0.1 -> today's (:meth:`RunRecord.from_json` renames them).
LEGACY_CONFIG_NAMES = {"shard": "part"}
#: Bytes a run record may have to be read (a long run's list of source problems fits).
MAX_RECORD_BYTES = 64 << 20


def new_run_id() -> str:
    """A fresh run id: the UTC time to the second and 6 random hex digits (``20261218T101500-3fa2c1``)."""
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]


class RunRecordError(StoreError, ValueError):
    """A file that is no run record: not a regular file, too large, not JSON, not an object."""


@dataclass
class RunRecord:
    """The typed form of ``STORE/runs/<run_id>.json`` (what :class:`store.manifest.Manifest` is to
    ``manifest.json``). Fields a record has beyond these (the ray executor's ``cluster`` and
    ``workers``, a stopped run's ``error``, ``realad embed``'s ``source`` and ``annotation_sets``)
    are kept in ``extra`` and written back at the top level.

    Attributes:
        run_id: The run's id (the file name's stem).
        status: running (also a run that crashed) | finished | stopped.
        config: The run's whole configuration (``AnnotateConfig`` as JSON; ``--from-run`` replays it).
            Never a secret: an API key's variable name at most.
        summary: The run's ``RunSummary`` so far.
        kind: None for ``realad annotate``; ``"embed"`` for ``realad embed``.
        encoder: The text encoder's id, folder and dimension.
        backend: The backend's resolved settings (device, dtype, served model and servers, ...).
        replayed_from: The run this one replays (``--from-run``), else None.
        overrides: The config fields a replay changed (flags given beside ``--from-run``).
        updated_at: When the record was last written (UTC, ISO 8601).
        extra: Every other top-level field.
    """

    run_id: str
    status: str
    config: dict[str, Any] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    kind: str | None = None
    encoder: dict[str, Any] | None = None
    backend: dict[str, Any] | None = None
    replayed_from: str | None = None
    overrides: list[str] | None = None
    updated_at: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"status": self.status, "config": self.config, "summary": self.summary}
        for name in ("kind", "encoder", "backend", "replayed_from", "overrides"):
            if getattr(self, name) is not None:
                out[name] = getattr(self, name)
        return {**out, **self.extra, "updated_at": self.updated_at or _dt.datetime.now(_dt.timezone.utc).isoformat()}

    @classmethod
    def from_json(cls, run_id: str, data: dict[str, Any]) -> RunRecord:
        """The record of ``data`` (a run record file's JSON object), typed: the dict fields are dicts
        (empty where the file has anything else) and records of realad-annotate 0.1 read as today's
        (their config's ``"shard": [i, n]`` is ``"part"``). The one place old records are read."""
        known = {f.name for f in fields(cls)} - {"run_id", "extra"}
        kw = {k: v for k, v in data.items() if k in known and k != "status"}
        for name in ("config", "summary"):
            kw[name] = dict(kw[name]) if isinstance(kw.get(name), dict) else {}
        for name in ("encoder", "backend"):
            if name in kw and not isinstance(kw[name], dict):
                kw[name] = None
        config = kw["config"]
        for old, new in LEGACY_CONFIG_NAMES.items():  # 0.1 records
            if old in config:
                value = config.pop(old)
                config.setdefault(new, value)
        return cls(run_id=run_id, status=str(data.get("status", "")), **kw,
                   extra={k: v for k, v in data.items() if k not in known})

    def write(self, root: str | os.PathLike) -> Path:
        """Write (or replace, atomically) ``root/runs/<run_id>.json``."""
        folder = Path(root) / RUNS_DIR
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{self.run_id}.json"
        atomic_write_bytes(path, json.dumps(self.to_json(), indent=2, default=str).encode())
        return path


def read_run_record(path: str | os.PathLike) -> RunRecord:
    """The record at ``path``: FileNotFoundError (and OSErrors of opening it) or :class:`RunRecordError`,
    whose message says why, for anything that is not a run record. A record may come from anyone (it
    travels with its store; ``--from-run`` reads it), so it is read as a regular file of at most
    :data:`MAX_RECORD_BYTES`: a FIFO, a link to ``/dev/zero``, a folder are refused before a byte is
    read, and JSON nested too deeply for the parser is refused too."""
    raw = read_small_file(path, MAX_RECORD_BYTES, RunRecordError)
    try:
        data = json.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise RunRecordError(f"not UTF-8 text (byte {exc.start}: {exc.reason})") from None
    except RecursionError:
        raise RunRecordError("its JSON is nested too deeply to be a run record") from None
    except ValueError as exc:
        raise RunRecordError(f"not JSON ({exc})") from None
    if not isinstance(data, dict):
        raise RunRecordError("a run record is a JSON object")
    return RunRecord.from_json(Path(path).stem, data)


def run_records(root: str | os.PathLike) -> Iterator[tuple[str, RunRecord]]:
    """(run id, record) of every readable run record, oldest file name first (read as
    :func:`read_run_record` reads one; what it refuses is skipped)."""
    folder = Path(root) / RUNS_DIR
    if not folder.is_dir():
        return
    for path in sorted(folder.glob("*.json")):
        try:
            yield path.stem, read_run_record(path)
        except (OSError, RunRecordError):
            continue


def encoder_folders(root: str | os.PathLike, encoder_id: str) -> list[str]:
    """Folders that run records say the encoder ``encoder_id`` was loaded from (newest run first)."""
    found: list[str] = []
    for _, record in reversed(list(run_records(root))):
        enc = record.encoder
        path = enc.get("path") if enc is not None and enc.get("id") == encoder_id else None
        if isinstance(path, str) and path not in found:
            found.append(path)
    return found


def embedding_origins(root: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Annotation set id -> where ``realad embed`` took its rows from: ``store``, ``annotation_set``
    and ``encoder_id`` of the source, this store's ``encoder_id``, ``run_id`` and ``status``."""
    out: dict[str, dict[str, Any]] = {}
    for run_id, record in run_records(root):
        if record.kind != EMBED_KIND:
            continue
        source = record.extra.get("source") or {}
        for new, old in (record.extra.get("annotation_sets") or {}).items():
            out[new] = {"store": source.get("store"), "annotation_set": old, "source_encoder_id": source.get("encoder_id"),
                        "encoder_id": (record.encoder or {}).get("id"), "run_id": run_id,
                        "status": record.status}
    return out


def origin_text(origin: dict[str, Any]) -> str:
    """One line saying where a re-embedded set came from (``realad stats`` and ``realad show``)."""
    state = "" if origin.get("status") == "finished" else " (not finished)"
    return (f"embeddings re-made by `realad embed` run {origin.get('run_id')}{state}: from store {origin.get('store')}, "
            f"annotation set {origin.get('annotation_set')} (encoder {origin.get('source_encoder_id')})")


def served_by(root: str | os.PathLike) -> dict[str, dict[str, Any]]:
    """Run id -> provenance of a run whose model was served (``realad annotate --backend openai``):
    ``served_model``, ``server_kind``, ``server_version`` and ``servers`` (URL -> kind, version and
    the requests it answered), from the run record's backend settings and summary."""
    out: dict[str, dict[str, Any]] = {}
    for run_id, record in run_records(root):
        backend = record.backend
        if backend is None or not backend.get("server_kind"):
            continue
        stats = (record.summary.get("backend_stats") or {}).get("servers") or {}
        servers = {url: dict(info if isinstance(info, dict) else {},
                             answered=(stats.get(url) or {}).get("answered"))
                   for url, info in (backend.get("servers") or {}).items()}
        out[run_id] = {"served_model": backend.get("served_model"), "server_kind": backend.get("server_kind"),
                       "server_version": backend.get("server_version"), "servers": servers,
                       "status": record.status}
    return out


def served_text(served: dict[str, Any]) -> str:
    """One line naming the server(s) that answered a run (``realad show``)."""
    version = served.get("server_version")
    kind = served.get("server_kind") + (f" {version}" if isinstance(version, str) else "")
    servers = ", ".join(f"{url} ({info.get('answered') if info.get('answered') is not None else '?'} requests)"
                        for url, info in (served.get("servers") or {}).items())
    return f"served model {served.get('served_model')} by {kind}: {servers}"
