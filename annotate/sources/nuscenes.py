"""``nuscenes`` source: the CAM_FRONT key frame of every nuScenes sample, keyed by the sample token.

Reads the v1.0 JSON tables directly (no devkit at run time; ``tests/annotate/test_nuscenes_devkit.py`` checks this
reader against the official devkit). The front frame of a sample is the ``sample_data`` record with
``is_key_frame`` true whose ``calibrated_sensor -> sensor.channel`` is ``CAM_FRONT``; walking
``sample_data.next`` would step into sweeps, so samples are walked through ``sample.next`` instead.

``sample_data.json`` of v1.0-trainval holds about 2.6M records: it is loaded once and reduced in a single
pass to a ``sample_token -> record`` index of the CAM_FRONT key frames, then dropped.
"""
from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator, Sequence
from functools import lru_cache
from pathlib import Path
from typing import Any

from annotate.sources.base import Frame, Source, SourceError

CHANNEL = "CAM_FRONT"
DEFAULT_VERSION = "v1.0-mini"
SPLITS_FILE = Path(__file__).with_name("nuscenes_splits.json")


@lru_cache(maxsize=1)
def official_splits() -> dict[str, list[str]]:
    """The official scene splits (train, val, test, mini_train, mini_val, train_detect, train_track)."""
    with open(SPLITS_FILE, encoding="utf-8") as f:
        return json.load(f)["splits"]


class NuScenesSource(Source):
    """One frame per sample of ``ROOT/<version>/``, in scene-name order, samples in ``sample.next`` order.

    Options:
      version: table folder under the root (``v1.0-mini`` default, ``v1.0-trainval``, ``v1.0-test``, ...).
      split: which scenes to list. One of the official split names (:func:`official_splits`: ``train``,
        ``val``, ``test``, ``mini_train``, ``mini_val``, ``train_detect``, ``train_track``; the scenes of
        that split present in the version), or the path of a text file with one scene name per line
        (blank lines and ``#`` comments ignored), or a comma-separated list of scene names. Names in a
        file or list that the version does not have are an error (likely a typo).
    meta: scene_name, scene_token, timestamp (of the sample), sample_data_token, is_key_frame.
    """

    name = "nuscenes"

    def __init__(self, root: str | os.PathLike, *, version: str = DEFAULT_VERSION,
                 split: str | None = None) -> None:
        super().__init__(root)
        self._require_dir("a nuScenes root holding v1.0-*/ tables and samples/")
        self.version = version
        self.table_dir = self.root / version
        if not (self.table_dir / "sample.json").is_file():
            found = find_versions(self.root)
            raise SourceError(f"{self.table_dir}: no nuScenes tables for version {version!r}; versions found "
                              f"under {self.root}: {', '.join(found) if found else 'none'}")
        self.split = split

    def load_table(self, table: str, object_hook: Callable[[dict], Any] | None = None) -> list[Any]:
        """The records of one table, each a JSON object; ``object_hook`` may replace records by None while
        parsing (see json.load). Anything else than a list of objects is a SourceError naming the record."""
        path = self.table_path(table)
        try:
            with open(path, encoding="utf-8") as f:
                records = json.load(f, object_hook=object_hook)
        except FileNotFoundError:
            raise SourceError(f"{path}: table missing") from None
        except json.JSONDecodeError as exc:
            raise SourceError(f"{path}: not valid JSON ({exc})") from None
        except UnicodeDecodeError as exc:
            raise SourceError(f"{path}: not UTF-8 text ({exc.reason} at offset {exc.start})") from None
        if not isinstance(records, list):
            raise SourceError(f"{path}: expected a JSON list of records, got {_json_type(records)}")
        for index, record in enumerate(records):
            if not isinstance(record, dict) and not (record is None and object_hook is not None):
                raise SourceError(f"{path}: record {index} is {_json_type(record)}, expected a JSON object")
        return records

    def table_path(self, table: str) -> Path:
        """``ROOT/<version>/<table>.json``."""
        return self.table_dir / f"{table}.json"

    def field(self, table: str, index: int, record: dict[str, Any], name: str, *, optional: bool = False) -> Any:
        """``record[name]`` of record ``index`` of ``table``: a string (or, when ``optional``, absent or null);
        else one SourceError naming the table, the record and the field."""
        value = record.get(name)
        if isinstance(value, str) or (optional and value is None):
            return value
        token = record.get("token")
        which = f"record {index}" + (f" (token {token})" if isinstance(token, str) and name != "token" else "")
        problem = "missing" if name not in record else f"is {_json_type(value)}, expected a string"
        raise SourceError(f"{self.table_path(table)}: {which}: field {name!r} {problem}")

    def key_frames(self, channels: Sequence[str] = (CHANNEL,)) -> dict[str, dict[str, dict[str, Any]]]:
        """``channel -> sample_token -> sample_data`` record of its key frame, in one pass over the table."""
        sensors = {self.field("sensor", i, s, "token"): s["channel"] for i, s in enumerate(self.load_table("sensor"))
                   if _is_in(s.get("channel"), channels)}
        channel_of = {self.field("calibrated_sensor", i, c, "token"): sensors[c["sensor_token"]]
                      for i, c in enumerate(self.load_table("calibrated_sensor")) if _is_in(c.get("sensor_token"), sensors)}

        def key_frame_or_none(record: dict) -> dict | None:
            # Dropping other records while parsing keeps peak memory near the size of what is kept
            # (about 1 record in 80 per channel for v1.0-trainval) instead of the whole table.
            keep = record.get("is_key_frame") and _is_in(record.get("calibrated_sensor_token"), channel_of)
            return record if keep else None

        index: dict[str, dict[str, dict[str, Any]]] = {channel: {} for channel in channels}
        for i, record in enumerate(self.load_table("sample_data", key_frame_or_none)):
            if record is not None:
                self.field("sample_data", i, record, "token")
                self.field("sample_data", i, record, "filename")
                channel = channel_of[record["calibrated_sensor_token"]]
                sample_token = self.field("sample_data", i, record, "sample_token")
                if sample_token in index[channel]:
                    self._problem(self.table_dir / "sample_data.json",
                                  f"sample {sample_token} has several {channel} key frames; using "
                                  f"{index[channel][sample_token]['token']}, ignoring {record['token']}")
                    continue
                index[channel][sample_token] = record
        return index

    def _selected_scenes(self, scenes: list[dict[str, Any]]) -> list[dict[str, Any]]:
        """The scenes of the ``split`` option (all when None), sorted by name."""
        scenes = sorted(scenes, key=lambda s: s["name"])
        if self.split is None:
            return scenes
        names = {s["name"] for s in scenes}
        if self.split in official_splits():
            wanted = set(official_splits()[self.split])
            chosen = [s for s in scenes if s["name"] in wanted]
            if not chosen:
                raise SourceError(f"split {self.split!r} selects none of the {len(scenes)} scenes of {self.version}"
                                  f" under {self.root} (mini versions use mini_train / mini_val)")
            return chosen
        wanted_list = _split_names(self.split)
        unknown = [n for n in wanted_list if n not in names]
        if unknown:
            shown = ", ".join(unknown[:10]) + (f" and {len(unknown) - 10} more" if len(unknown) > 10 else "")
            raise SourceError(f"split {self.split!r}: scene(s) not in {self.version} under {self.root}: {shown}")
        wanted = set(wanted_list)
        return [s for s in scenes if s["name"] in wanted]

    def walk(self, channels: Sequence[str] = (CHANNEL,)) -> Iterator[tuple[dict[str, Any], dict[str, Any],
                                                                          dict[str, dict[str, Any]]]]:
        """``(scene, sample, {channel: key-frame sample_data})`` for every sample of the selected scenes.

        Scenes in name order, samples in ``sample.next`` order; a channel without a key frame in a
        sample is absent from its dict. A broken chain (a loop, a sample missing from the table) is
        noted in ``problems`` and ends the scene there. ``realad reference`` walks CAM_FRONT and
        LIDAR_TOP together, so the table is read once.
        """
        scenes = self.load_table("scene")
        for i, scene in enumerate(scenes):
            self.field("scene", i, scene, "name")
            self.field("scene", i, scene, "token")
            self.field("scene", i, scene, "first_sample_token", optional=True)
        scenes = self._selected_scenes(scenes)
        samples = {}
        for i, sample in enumerate(self.load_table("sample")):
            samples[self.field("sample", i, sample, "token")] = sample
            self.field("sample", i, sample, "next", optional=True)
        index = self.key_frames(channels)
        sample_table = self.table_dir / "sample.json"
        for scene in scenes:
            token = scene.get("first_sample_token")
            visited = set()
            while token:
                if token in visited:
                    self._problem(sample_table, f"scene {scene['name']}: sample.next loops back to {token}; stopped")
                    break
                visited.add(token)
                sample = samples.get(token)
                if sample is None:
                    self._problem(sample_table, f"scene {scene['name']}: sample {token} not in the table; "
                                                f"rest of the scene skipped")
                    break
                yield scene, sample, {c: index[c][token] for c in channels if token in index[c]}
                token = sample.get("next")

    def frame_of(self, scene: dict[str, Any], sample: dict[str, Any], record: dict[str, Any] | None) -> Frame | None:
        """The frame of a sample given its CAM_FRONT key frame (None, and a problem noted, without one)."""
        if record is None:
            self._problem(self.table_dir / "sample.json",
                          f"sample {sample['token']} (scene {scene['name']}) has no {CHANNEL} key frame; skipped")
            return None
        meta = {"scene_name": scene["name"], "scene_token": scene["token"],
                "timestamp": sample.get("timestamp"), "sample_data_token": record["token"],
                "is_key_frame": bool(record["is_key_frame"])}
        return self._frame(sample["token"], self.root / record["filename"], meta)

    def _iter_frames(self) -> Iterator[Frame]:
        for scene, sample, records in self.walk((CHANNEL,)):
            frame = self.frame_of(scene, sample, records.get(CHANNEL))
            if frame is not None:
                yield frame


def keep_tokens(tokens: set[str]) -> Callable[[dict], Any]:
    """An ``object_hook`` for :meth:`NuScenesSource.load_table` that keeps only the records whose token
    is in ``tokens`` (nested objects, which have no token, are kept): a big table (``ego_pose``) is
    parsed without holding what is not needed."""
    def hook(record: dict):
        tok = record.get("token")
        return record if tok in tokens or "token" not in record else None
    return hook


def find_versions(root: Path) -> list[str]:
    """Names of the folders under ``root`` that hold nuScenes tables (a ``sample.json``), sorted."""
    if not root.is_dir():
        return []
    return sorted(p.name for p in root.iterdir() if (p / "sample.json").is_file())


def _split_names(split: str) -> Sequence[str]:
    """Scene names of a split given as a file (one per line) or a comma-separated list."""
    path = Path(split)
    if path.is_file():
        with open(path, encoding="utf-8") as f:
            lines = (line.split("#", 1)[0].strip() for line in f)
            names = [line for line in lines if line]
        if not names:
            raise SourceError(f"{path}: split file lists no scene")
        return names
    names = [n.strip() for n in split.split(",") if n.strip()]
    if not names or os.sep in split or split.endswith(".txt"):
        raise SourceError(f"split {split!r} is neither an official split ({', '.join(official_splits())}), "
                          f"an existing file, nor a comma-separated list of scene names")
    return names


def _is_in(value: Any, tokens: Any) -> bool:
    """``value in tokens`` for a field that may hold anything (a list is not hashable)."""
    return isinstance(value, str) and value in tokens


def _json_type(value: Any) -> str:
    """The JSON name of a parsed value's type, with an article (``"a string"``, ``"null"``, ...)."""
    if value is None:
        return "null"
    name = {str: "string", bool: "boolean", int: "number", float: "number", list: "list", dict: "object"}.get(
        type(value), type(value).__name__)
    return f"an {name}" if name[0] in "aeiou" else f"a {name}"
