"""Torch datasets that feed stored annotations to a planner's dataloader.

:class:`AnnotationDataset` serves the annotations of a list of frame keys; :class:`WithAnnotations`
adds them to the items of an existing planner dataset (VAD / UniAD on nuScenes, Bench2DriveZoo).

Worker safety, and why the arrays are loaded up front: DuckDB connections are not fork-safe (a
worker that uses one inherited from its parent hangs), and a per-item query through
DuckDB costs milliseconds where a planner wants microseconds. So the constructor opens the store in
the calling process, looks up all the keys once into numpy arrays, and closes the store before any
worker exists. The dataset then holds only numpy arrays: with ``fork`` the workers share those pages
copy-on-write (keys and texts are Arrow string arrays, not lists of Python objects, so reading them
does not write reference counts into shared pages); with ``spawn`` the dataset pickles as plain
arrays. A planner's keys are small: 28k nuScenes frames x 384-d float32 is 43 MB. The creating process id is recorded in
:attr:`AnnotationDataset.loaded_in_pid`.

Items are dicts of tensors that :func:`torch.utils.data.default_collate` stacks:

=====================  ===========  ==========================================================
field                  dtype/shape  meaning
=====================  ===========  ==========================================================
key                    str          the frame key
present                bool ()      the store holds an annotation for the key (``missing="mask"``)
strategy_embedding     float32 (D)  strategy text embedding; zeros when invalid or absent
command_onehot         float32 (12) one-hot in ``schemas.ONEHOT_SLOTS`` order; zeros when invalid/absent
command_index          int64 (4)    option index per category (``schemas.OPTIONS``); -1 when invalid/absent
strategy_valid         bool ()      the strategy answer passed validation (False when absent)
command_valid          bool ()      the command answer passed validation (False when absent)
command_probs          float32 (13) (on request) probabilities, ``schemas.PROB_SLOTS``; zeros if none
strategy_text          str          (on request) strategy text; "" when none
=====================  ===========  ==========================================================
"""
from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import torch
from torch.utils.data import Dataset

from store.errors import BadArgumentError, FieldExistsError, MissingKeysError
from store.reader import DEFAULT_LOOKUP_COLUMNS, MISSING_POLICIES, open_store

DEFAULT_COLUMNS = DEFAULT_LOOKUP_COLUMNS  # what items carry unless asked otherwise: the store's default
#: Fields a dataset can serve -> the numpy dtype items carry (one-hots as float32 network inputs,
#: indices as int64 cross-entropy targets; the values are the store's).
FIELDS: dict[str, Any] = {
    "strategy_embedding": np.float32,
    "command_onehot": np.float32,
    "command_index": np.int64,
    "strategy_valid": np.bool_,
    "command_valid": np.bool_,
    "command_probs": np.float32,
    "strategy_text": str,
}


def _check_policy(missing: str) -> None:
    if missing not in MISSING_POLICIES:
        raise BadArgumentError(f"missing must be one of {MISSING_POLICIES}, got {missing!r}")


def load_annotation_arrays(store_path: str | os.PathLike, keys: Sequence[str], *, annotation_set: str | None = None,
                           missing: str = "error", columns: Sequence[str] = DEFAULT_COLUMNS,
                           where: str | None = None) -> dict[str, Any]:
    """Look ``keys`` up in the store once and return the dataset's fields as arrays (row i = key i):
    numpy arrays, and a ``pyarrow.LargeStringArray`` for ``strategy_text`` ("" where none).

    Always includes ``present``. Under ``missing="error"`` absent keys raise the store's
    :class:`store.MissingKeysError` (naming how many, the first few and the store) before any item is served.
    ``where`` (a DuckDB predicate over the ``annotations`` view) runs here, once: keys whose row fails
    it count as absent (see :meth:`store.Store.lookup`).
    """
    _check_policy(missing)
    unknown = [c for c in columns if c not in FIELDS]
    if unknown:
        raise BadArgumentError(f"unknown annotation field(s) {unknown}; available: {list(FIELDS)}")
    with open_store(store_path) as store:
        looked = store.lookup(list(keys), columns=list(columns), missing=missing, annotation_set=annotation_set,
                              where=where)
    # the store's decoded Parquet pages would otherwise stay resident in Arrow's memory pool
    # (measured here with mimalloc: 4.5x the arrays' size instead of 1.3x)
    pa.default_memory_pool().release_unused()
    out: dict[str, Any] = {"present": looked["present"]}
    for name in columns:
        if name == "strategy_text":
            # one Arrow string array (offsets + bytes): no Python object per key for forked workers
            # to copy pages of, and no padding to the longest text as a numpy str array would have
            out[name] = pc.fill_null(looked[name], "")
        else:
            out[name] = np.ascontiguousarray(looked[name], dtype=FIELDS[name])
    return out


def _item(arrays: Mapping[str, Any], row: int) -> dict[str, Any]:
    """Row ``row`` of the arrays as a dict of tensors (copies: items may be changed in place)."""
    item: dict[str, Any] = {}
    for name, arr in arrays.items():
        if name == "strategy_text":
            item[name] = arr[row].as_py()
        else:
            item[name] = torch.from_numpy(np.array(arr[row]))
    return item


class AnnotationDataset(Dataset):
    """The stored annotations of ``keys``, one item per key, in order (see the module doc for fields).

    ``missing="error"`` refuses keys the store lacks (at construction, naming them);
    ``missing="mask"`` serves them with ``present=False`` and zero / -1 fields.
    ``annotation_set=None`` picks what ``Store.lookup`` picks when a key has several sets; it may be an
    id, a unique prefix, or a SQL predicate over the sets' identity that picks exactly one.
    ``where="..."`` selects which annotations to train on (e.g. ``"command_valid AND
    strategy_attempts = 1"``): DuckDB runs it once here, in the constructing process; keys whose
    annotation fails it are treated as absent (masked, or refused under ``missing="error"``). Items
    cost the same with or without it: the dataset holds the same arrays.
    """

    def __init__(self, store_path: str | os.PathLike, keys: Sequence[str], *, annotation_set: str | None = None,
                 missing: str = "error", columns: Sequence[str] = DEFAULT_COLUMNS, where: str | None = None) -> None:
        keys = list(keys)
        bad = [(i, k) for i, k in enumerate(keys) if not isinstance(k, str)]
        if bad:
            raise TypeError(f"keys must be str; key {bad[0][0]} is {bad[0][1]!r}")
        self.store_path = str(store_path)
        self.annotation_set = annotation_set
        self.missing = missing
        self.columns = tuple(columns)
        self.where = where
        self.arrays = load_annotation_arrays(store_path, keys, annotation_set=annotation_set, missing=missing,
                                             columns=self.columns, where=where)
        self.keys = pa.array(keys, pa.string())
        self.loaded_in_pid = os.getpid()
        self._row_of: dict[str, int] | None = None

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = _item(self.arrays, index)
        item["key"] = self.keys[index].as_py()
        return item

    def row_of(self, key: str) -> int | None:
        """Row of ``key`` in this dataset, or None (the key index is built on first use, per process)."""
        if self._row_of is None:
            self._row_of = {k: i for i, k in enumerate(self.keys.to_pylist())}
        return self._row_of.get(key)

    def absent_item(self, key: str) -> dict[str, Any]:
        """The item served for a key the dataset does not hold (``present=False``, zeros, -1 indices)."""
        item: dict[str, Any] = {}
        for name, arr in self.arrays.items():
            if name == "strategy_text":
                item[name] = ""
            else:
                item[name] = torch.from_numpy(np.full(arr.shape[1:], -1 if name == "command_index" else 0, dtype=arr.dtype))
        item["key"] = key
        return item

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["_row_of"] = None  # rebuilt in the worker
        return state


def nuscenes_key(info: Mapping[str, Any]) -> str:
    """Join key of a VAD / UniAD nuScenes info dict: the sample token."""
    return info["token"]


def bench2drive_key(info: Mapping[str, Any]) -> str:
    """Join key of a Bench2DriveZoo info dict: ``f"{folder}_{frame_idx}"`` (folder is ``v1/<clip>``)."""
    return f"{info['folder']}_{int(info['frame_idx'])}"


INFO_KEYS: dict[str, Callable[[Mapping[str, Any]], str]] = {"nuscenes": nuscenes_key, "bench2drive": bench2drive_key}


class WithAnnotations(Dataset):
    """Wrap a planner dataset whose items are dicts, adding ``prefix + field`` annotation entries.

    ``key_fn(index) -> key`` gives the frame key of every index; it runs for all indices at
    construction (so the annotations can be loaded before workers start) and is not kept, so a
    lambda is fine under ``spawn``. ``key_fn="nuscenes"`` / ``"bench2drive"`` read
    ``base.data_infos[index]`` the way VAD / Bench2DriveZoo do (see :func:`nuscenes_key`,
    :func:`bench2drive_key`).

    mmdet3d-style training datasets may return *another* sample than the index asked for
    (``_rand_another`` when a frame is filtered out). Pass ``item_key_fn(item) -> key`` to take the
    key from the returned item instead; it is kept, so under ``spawn`` it must be picklable (a
    module-level function).

    ``where=`` and ``annotation_set=`` select annotations as in :class:`AnnotationDataset`, e.g.
    ``WithAnnotations(ds, STORE, key_fn="nuscenes", where="command_valid AND strategy_attempts = 1",
    missing="mask")`` trains on first-try answers and masks the rest.
    """

    def __init__(self, base: Dataset, store_path: str | os.PathLike, key_fn: Callable[[int], str] | str, *,
                 item_key_fn: Callable[[Mapping[str, Any]], str] | None = None, annotation_set: str | None = None,
                 missing: str = "error", prefix: str = "realad_", columns: Sequence[str] = DEFAULT_COLUMNS,
                 where: str | None = None) -> None:
        if isinstance(key_fn, str):
            if key_fn not in INFO_KEYS:
                raise BadArgumentError(f"key_fn must be a callable or one of {sorted(INFO_KEYS)}, got {key_fn!r}")
            infos = getattr(base, "data_infos", None)
            if infos is None:
                raise TypeError(f"key_fn={key_fn!r} reads base.data_infos, which {type(base).__name__} lacks")
            of_info = INFO_KEYS[key_fn]
            keys = [of_info(infos[i]) for i in range(len(base))]
        else:
            keys = [key_fn(i) for i in range(len(base))]
        self.base = base
        self.prefix = prefix
        self.item_key_fn = item_key_fn
        self.annotations = AnnotationDataset(store_path, keys, annotation_set=annotation_set, missing=missing,
                                             columns=columns, where=where)

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, index: int) -> dict[str, Any]:
        item = self.base[index]
        if not isinstance(item, Mapping):
            raise TypeError(f"WithAnnotations needs dict items; {type(self.base).__name__}[{index}] is {type(item).__name__}")
        if self.item_key_fn is None:
            ann = self.annotations[index]
        else:
            key = self.item_key_fn(item)
            row = self.annotations.row_of(key)
            if row is not None:
                ann = self.annotations[row]
            elif self.annotations.missing == "mask":
                ann = self.annotations.absent_item(key)
            else:
                raise MissingKeysError(
                    f"item {index} of {type(self.base).__name__} has key {key!r}, which is not among the dataset's "
                    f"keys loaded from {self.annotations.store_path}", [key])
        out = dict(item)
        for name, value in ann.items():
            field = self.prefix + name
            if field in item:
                raise FieldExistsError(f"{type(self.base).__name__}[{index}] already has a field {field!r}; choose another prefix")
            out[field] = value
        return out


def collate(batch: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Collate dict items: tensors of one shape are stacked, every other field becomes a list.

    For planner items holding fields ``default_collate`` cannot stack (variable-size boxes, custom
    containers); plain annotation items also work with ``default_collate``.
    """
    if not batch:
        return {}
    out: dict[str, Any] = {}
    for name in batch[0]:
        values = [b[name] for b in batch]
        if all(isinstance(v, torch.Tensor) for v in values) and len({tuple(v.shape) for v in values}) == 1:
            out[name] = torch.stack(values)
        else:
            out[name] = values
    return out
