"""Replaying a run: ``realad annotate --from-run STORE/runs/<run_id>.json``.

A run record holds the run's whole :class:`annotate.engine.AnnotateConfig` (``"config"``). Replaying
builds that config again, so "rerun with the same arguments" after a crash, on another machine or
a month later is a file, not a retyped command line. Changes are given as overrides, one per
field: a top-level field (``"limit"``) or a key of one of the option dicts
(``"backend_options.device"``, ``"source_options.split"``, ``"executor_options.workers"``); an
override of ``None`` removes the key. The new run's record names the run it replays and the
overridden fields (``"replayed_from"``, ``"overrides"``).

What is not replayed: ``run_id`` (a replay is a new run), and how the run is shown (``progress``,
which the caller passes). Secrets never are: a record holds the *name* of the API key's variable
(``backend_options.api_key_env``), never the key, so the variable must be set where the replay runs.
Paths are replayed as recorded (as they were given); override ``root`` and ``store`` on a machine
where the data live elsewhere.

A record travels with its store, so a replay may run someone else's file. It is read as a regular
file of bounded size (:func:`store.runs.read_run_record`), every field with its type checked by the
config dataclasses before anything loads, and it may not choose which of this machine's files
become prompts (and so go to the servers it names): a prompt path must lie in the package's
``prompts/`` or in a ``--prompt-dir`` given with the replay (an override), and so must the record's
``prompt_dirs`` (:func:`check_replayed_prompts`). :func:`contacts` names the servers the replay will
send frames and prompts to, for the CLI to print before it starts.

Older records are read too (:meth:`store.runs.RunRecord.from_json` reads 0.1's ``"shard": [i, n]`` as
``part``).
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import prompts as prompt_registry
from annotate.config import AnnotateConfig, AnnotateError
from store.runs import EMBED_KIND, RunRecordError, read_run_record

#: Option dicts of AnnotateConfig whose keys an override may name as ``"<dict>.<key>"``.
OPTION_DICTS = ("source_options", "backend_options", "executor_options")
#: Fields a replay does not take from the record.
NOT_REPLAYED = ("run_id", "progress")


def read_run_config(path: str | os.PathLike) -> tuple[str, dict[str, Any]]:
    """(run id, AnnotateConfig keyword arguments) of the run record at ``path``, or AnnotateError."""
    p = Path(path)
    try:
        record = read_run_record(p)
    except FileNotFoundError:
        raise AnnotateError(f"--from-run {p}: no such run record (they are STORE/runs/<run_id>.json)") from None
    except RunRecordError as exc:
        raise AnnotateError(f"--from-run {p}: {exc}") from None
    except OSError as exc:
        raise AnnotateError(f"--from-run {p}: not a readable run record ({exc.strerror or exc})") from None
    if record.kind == EMBED_KIND:
        raise AnnotateError(f"--from-run {p}: a `realad embed` run, not an annotate run")
    if not record.config:
        raise AnnotateError(f"--from-run {p}: not a run record of realad annotate (no \"config\" object)")
    config = dict(record.config)
    known = {f.name for f in dataclasses.fields(AnnotateConfig)}
    unknown = sorted(set(config) - known)
    if unknown:
        raise AnnotateError(f"--from-run {p}: unknown config field(s) {', '.join(unknown)} "
                     "(written by another version of realad-annotate?)")
    for name in NOT_REPLAYED:
        config.pop(name, None)
    if isinstance(config.get("part"), list):
        config["part"] = tuple(config["part"])
    if isinstance(config.get("prompt_dirs"), list):
        config["prompt_dirs"] = tuple(config["prompt_dirs"])
    for name in OPTION_DICTS:  # absent or null: empty; anything but an object is refused by AnnotateConfig
        if config.get(name) is None:
            config[name] = {}
    return str(record.summary.get("run_id") or record.run_id), config


def apply_overrides(config: dict[str, Any], overrides: dict[str, Any]) -> list[str]:
    """Set each ``"field"`` or ``"<option dict>.<key>"`` of ``overrides`` in ``config`` (a None
    option value removes the key); returns the overridden names, sorted."""
    known = {f.name for f in dataclasses.fields(AnnotateConfig)}
    for name, value in overrides.items():
        head, _, key = name.partition(".")
        if key and head in OPTION_DICTS:
            opts = config.setdefault(head, {})
            if not isinstance(opts, dict):
                raise AnnotateError(f"cannot override {name!r}: the record's {head} is not an object ({{...}})")
            if value is None:
                opts.pop(key, None)
            else:
                opts[key] = value
        elif not key and head in known:
            config[head] = value
        else:
            raise AnnotateError(f"cannot override {name!r}: not a field of AnnotateConfig or a key of {', '.join(OPTION_DICTS)}")
    return sorted(overrides)


def replay_config(path: str | os.PathLike, overrides: dict[str, Any] | None = None, *, progress: bool = True):
    """The :class:`annotate.engine.AnnotateConfig` of the run recorded at ``path`` with
    ``overrides`` applied (see :func:`apply_overrides`), and the provenance the new run's record
    carries: ``{"replayed_from": run_id, "overrides": [...]}``. Checked as any config is."""
    run_id, config = read_run_config(path)
    names = apply_overrides(config, dict(overrides or {}))
    cfg = AnnotateConfig(**config, progress=progress)
    check_replayed_prompts(cfg, names, path)
    return cfg, {"replayed_from": run_id, "overrides": names}


def check_replayed_prompts(cfg, overridden: list[str], path: str | os.PathLike) -> None:
    """Refuse a replayed config whose prompts the record chose from outside the package's ``prompts/``
    and the ``--prompt-dir`` folders given with the replay: a prompt file path (``strategy_prompt``,
    ``command_prompt``) or a prompt folder (``prompt_dirs``) taken from the record, not from an
    override. Otherwise ``"strategy_prompt": "../../etc/passwd"`` would send that file to the record's
    server. Links are resolved before the check."""
    given = [Path(d) for d in cfg.prompt_dirs] if "prompt_dirs" in overridden else []
    allowed = [Path(os.path.realpath(d)) for d in (prompt_registry.PACKAGE_DIR, *given)]

    def inside(p: str | os.PathLike) -> bool:
        real = Path(os.path.realpath(p))
        return any(real == a or a in real.parents for a in allowed)

    rule = "a replay reads prompts only from the package's prompts/ and a --prompt-dir given on the command line"
    if "prompt_dirs" not in overridden:
        for folder in cfg.prompt_dirs:
            if not inside(folder):
                raise AnnotateError(f"--from-run {path}: the record's prompt_dirs holds {folder}; {rule} "
                             f"(give --prompt-dir {folder} to allow it)")
    for name in ("strategy_prompt", "command_prompt"):
        value = getattr(cfg, name)
        if name in overridden or value is None or not prompt_registry.names_a_file(value):
            continue
        if not inside(value):
            raise AnnotateError(f"--from-run {path}: the record's {name} is the file {value}; {rule} "
                         "(give --prompt-dir with the folder that holds it to allow it)")


def contacts(cfg, overridden: list[str]) -> str | None:
    """What a replay of ``cfg`` will connect to, for the CLI to say before it does (None: nothing):
    the servers that get its frames and prompts, and a Ray cluster's address."""
    parts = []
    servers = cfg.backend_options.get("servers") if cfg.backend == "openai" else None
    if servers:
        whose = "--server" if "backend_options.servers" in overridden else "the record's --server"
        parts.append(f"frames and prompts go to {', '.join(servers)} ({whose})")
    address = cfg.executor_options.get("address") if cfg.executor == "ray" else None
    if address:
        whose = "--ray-address" if "executor_options.address" in overridden else "the record's --ray-address"
        parts.append(f"the Ray cluster at {address} runs it ({whose})")
    return "; ".join(parts) or None
