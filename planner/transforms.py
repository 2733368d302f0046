"""``LoadRealADAnnotations``: an mmdet3d pipeline step that adds a frame's stored annotations.

VAD (hustvl/VAD, mmdet 2.x), Bench2DriveZoo (its in-tree mmcv) and mmcv 2.x / mmdet3d 1.x
pipelines are lists of callables over one ``results`` dict per frame. This step looks the frame
up in a realad store by its join key and adds (``prefix`` = ``"realad_"``):

=================================  ============  ==================================================
results key                        dtype/shape   meaning
=================================  ============  ==================================================
``realad_strategy_embedding``      float32 (D,)  strategy text embedding; zeros when invalid/absent
``realad_command_onehot``          float32 (12,) one-hot, ``schemas.ONEHOT_SLOTS`` order; zeros if none
``realad_command_index``           int64 (4,)    option index per category (``schemas.OPTIONS``); -1 if none
``realad_present``                 bool ()       the store holds an annotation for the frame
=================================  ============  ==================================================

(:data:`RESULT_KEYS`; more with ``columns=``, any field of :data:`store.dataloader.FIELDS`, e.g.
``strategy_valid``.) Values are numpy arrays, 0-d for flags, so that mmdet's ``to_tensor`` and
``DataContainer(..., stack=True, pad_dims=None)`` take them as they are (``docs/planner.md``).

Join keys: ``key="nuscenes"`` reads ``results["sample_idx"]`` (VAD's ``get_data_info`` sets it to
``info["token"]``, the nuScenes sample token); ``key="bench2drive"`` builds
``f'{results["folder"]}_{results["frame_idx"]}'`` (Bench2DriveZoo's ``folder`` is ``v1/<clip>``);
a callable ``key(results) -> str`` covers the rest (a module-level function, so that it pickles for
``spawn`` workers; e.g. mmdet3d 1.x keeps the token in ``results["token"]``).

Processes: the constructor opens the store once in the calling process, to fail there and then on a
wrong path, an ambiguous ``annotation_set`` or a ``where`` DuckDB cannot run, pins the set's id so
that every worker reads the same set, and closes it. Each process then opens the store on its first
call (DuckDB is not fork-safe, and :class:`store.Store` reopens its connection in a forked child);
its first lookup loads the set's columns into numpy (about rows x D x 4 bytes, per ``spawn``
worker; shared copy-on-write by ``fork`` workers when the parent looked a frame up first), and every
later one is a gather. Pickling (``spawn``) carries the settings only.

Caching: VAD runs the pipeline once per frame of its ``queue_length=4`` temporal queue, so a frame
is looked up about 4 times per epoch; the last ``cache_size`` frames' values are kept per process
and served as copies (later steps may change arrays in place).

Missing frames: ``missing="error"`` raises :class:`store.errors.MissingKeysError` (a
:class:`schemas.errors.RealadError` and a ``KeyError``) naming the frame's key, the results field it
came from and the store; ``missing="mask"`` serves zeros, -1 indices and ``realad_present`` False.
``where`` (a DuckDB predicate over the ``annotations`` view, e.g. ``"command_valid AND
strategy_valid"``) makes frames whose annotation fails it count as absent.

Registration: importing this module registers the class, by its name, in every registry that can be
imported here (:data:`REGISTRIES`): ``mmdet.datasets.builder.PIPELINES`` (mmdet 2.x, VAD),
``mmcv.datasets.builder.PIPELINES`` (Bench2DriveZoo's vendored mmcv) and
``mmengine.registry.TRANSFORMS`` (mmcv 2.x, whose ``mmcv.transforms.TRANSFORMS`` it is, and the
mmdet3d 1.x registries below it). With none of them it is a plain class.
"""
from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from planner.errors import PlannerError
from schemas.errors import RealadError
from store.dataloader import FIELDS, bench2drive_key
from store.errors import MissingKeysError
from store.reader import MISSING_POLICIES, Store, open_store

#: The annotation fields added unless ``columns=`` says otherwise (``present`` is always added).
DEFAULT_COLUMNS: tuple[str, ...] = ("strategy_embedding", "command_onehot", "command_index")
#: The results keys the step adds with the default ``prefix`` and ``columns``.
RESULT_KEYS: tuple[str, ...] = tuple(f"realad_{c}" for c in (*DEFAULT_COLUMNS, "present"))


class ResultsKeyError(RealadError, KeyError):
    """A ``results`` dict lacks what the join key is built from, or the key is not a string."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def nuscenes_results_key(results: Mapping[str, Any]) -> str:
    """VAD / UniAD on nuScenes: ``results["sample_idx"]``, the sample token."""
    return results["sample_idx"]


#: Named join keys of ``results`` dicts.
RESULTS_KEYS: dict[str, Callable[[Mapping[str, Any]], str]] = {
    "nuscenes": nuscenes_results_key,
    "bench2drive": bench2drive_key,  # f"{folder}_{int(frame_idx)}", as Bench2DriveZoo names samples
}
_KEY_FIELDS = {"nuscenes": "results['sample_idx']", "bench2drive": "results['folder'], results['frame_idx']"}


class LoadRealADAnnotations:
    """Add the frame's stored annotations to an mmdet3d ``results`` dict (see the module doc).

    Args:
        store: the store folder (a path, as config dicts give it).
        key: ``"nuscenes"``, ``"bench2drive"`` or a callable ``key(results) -> str``.
        annotation_set: which set when the store holds several: an id, a unique prefix or a predicate
            over the sets' identity (:meth:`store.Store.resolve_set`); resolved once, here.
        where: a DuckDB predicate over the ``annotations`` view; frames failing it count as absent.
        missing: ``"error"`` (raise, naming the key) or ``"mask"`` (zeros and ``present`` False).
        columns: the annotation fields to add, from :data:`store.dataloader.FIELDS`.
        prefix: prepended to every field name in ``results``.
        cache_size: frames whose values each process keeps (0: none).
    """

    def __init__(self, store: str | os.PathLike, key: str | Callable[[Mapping[str, Any]], str] = "nuscenes", *,
                 annotation_set: str | None = None, where: str | None = None, missing: str = "error",
                 columns: Sequence[str] = DEFAULT_COLUMNS, prefix: str = "realad_", cache_size: int = 4096) -> None:
        if missing not in MISSING_POLICIES:
            raise PlannerError(f"LoadRealADAnnotations: missing must be one of {MISSING_POLICIES}, got {missing!r}")
        if isinstance(key, str):
            if key not in RESULTS_KEYS:
                raise PlannerError(f"LoadRealADAnnotations: key must be a callable or one of {sorted(RESULTS_KEYS)}, "
                                 f"got {key!r}")
        elif not callable(key):
            raise TypeError(f"LoadRealADAnnotations: key must be a callable or one of {sorted(RESULTS_KEYS)}, "
                            f"got {type(key).__name__}")
        columns = tuple(columns)
        unknown = [c for c in columns if c not in FIELDS]
        if unknown:
            raise PlannerError(f"LoadRealADAnnotations: unknown annotation field(s) {unknown}; available: {list(FIELDS)}")
        if cache_size < 0:
            raise PlannerError(f"LoadRealADAnnotations: cache_size must be >= 0, got {cache_size}")
        self.store_path = os.fspath(store)
        self.key = key
        self.where = where
        self.missing = missing
        self.columns = columns
        self.prefix = prefix
        self.cache_size = cache_size
        self.annotation_set = annotation_set
        with open_store(self.store_path) as st:  # fail here, in the process that builds the pipeline
            #: the set's id, pinned: every worker reads this set
            self.set_id = st.resolve_set(annotation_set)
            if where is not None and self.set_id is not None:
                st.selection(self.set_id, where)  # a predicate DuckDB cannot run raises PredicateError here
            self.embedding_dim = st.embedding_dim
        self._reset()

    def _reset(self) -> None:
        self._store: Store | None = None
        self._cache: OrderedDict[str, dict[str, Any]] = OrderedDict()
        #: lookups served from the cache / from the store, in this process (for tests and tuning)
        self.hits = self.misses = 0

    # -- pickling: settings only; each process opens the store itself --------------------------------
    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        for name in ("_store", "_cache", "hits", "misses"):
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._reset()

    def _open(self) -> Store:
        if self._store is None:
            self._store = open_store(self.store_path)
        return self._store

    def close(self) -> None:
        """Drop this process's store and cache (the next call opens it again)."""
        if self._store is not None:
            self._store.close()
        self._reset()

    # -- the step -----------------------------------------------------------------------------------
    def frame_key(self, results: Mapping[str, Any]) -> str:
        """The join key of ``results`` (:class:`ResultsKeyError` when it cannot be built)."""
        fn = RESULTS_KEYS[self.key] if isinstance(self.key, str) else self.key
        try:
            k = fn(results)
        except KeyError as exc:
            named = f"key={self.key!r}" if isinstance(self.key, str) else f"key={getattr(fn, '__name__', fn)!r}"
            reads = _KEY_FIELDS.get(self.key, "its fields") if isinstance(self.key, str) else "its fields"
            raise ResultsKeyError(
                f"LoadRealADAnnotations({named}) reads {reads}, and this results dict has no {exc.args[0]!r} "
                f"(it has {sorted(map(str, results))[:20]}); give the key that names the frame, e.g. "
                f"key=lambda r: r['token']") from None
        if not isinstance(k, str):
            hint = (" (mmdet3d 1.x numbers its samples there and keeps the token in results['token'])"
                    if self.key == "nuscenes" else "")
            raise ResultsKeyError(f"LoadRealADAnnotations: the frame key must be a str, got {k!r} "
                                  f"({type(k).__name__}){hint}")
        return k

    def lookup(self, key: str) -> dict[str, Any]:
        """The fields of frame ``key`` (names without prefix), as new arrays."""
        hit = self._cache.get(key)
        if hit is not None:
            self.hits += 1
            self._cache.move_to_end(key)
        else:
            self.misses += 1
            hit = self._load(key)
            if self.cache_size:
                self._cache[key] = hit
                if len(self._cache) > self.cache_size:
                    self._cache.popitem(last=False)
        return {name: (v.copy() if isinstance(v, np.ndarray) else v) for name, v in hit.items()}

    def _load(self, key: str) -> dict[str, Any]:
        try:
            looked = self._open().lookup([key], columns=list(self.columns), missing=self.missing,
                                         annotation_set=self.set_id, where=self.where)
        except MissingKeysError as exc:
            raise MissingKeysError(f"LoadRealADAnnotations: frame key {key!r} ({self._describe_key()}): {exc}",
                                   [key]) from None
        out: dict[str, Any] = {}
        for name in self.columns:
            if name == "strategy_text":
                out[name] = looked[name][0].as_py() or ""
            else:
                out[name] = np.ascontiguousarray(looked[name][0], dtype=FIELDS[name])
        out["present"] = np.array(bool(looked["present"][0]))
        return out

    def _describe_key(self) -> str:
        if isinstance(self.key, str):
            return f"from {_KEY_FIELDS[self.key]}"
        return f"from key={getattr(self.key, '__name__', self.key)!r}"

    def transform(self, results: dict[str, Any]) -> dict[str, Any]:
        """Add the frame's fields to ``results`` (in place) and return it."""
        for name, value in self.lookup(self.frame_key(results)).items():
            field = self.prefix + name
            if field in results:
                raise ResultsKeyError(f"LoadRealADAnnotations: results already has {field!r} (the step runs twice, "
                                      f"or another step wrote it); choose another prefix=")
            results[field] = value
        return results

    __call__ = transform  # mmdet 2.x / Bench2DriveZoo call steps; mmcv 2.x BaseTransform names it transform

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(store={self.store_path!r}, key={self.key!r}, annotation_set={self.set_id!r}, "
                f"where={self.where!r}, missing={self.missing!r})")


def _registries() -> list[Any]:
    """The pipeline registries importable here, VAD's, Bench2DriveZoo's and mmcv 2.x's."""
    found = []
    try:  # mmdet 2.x (VAD's projects/mmdet3d_plugin/datasets/pipelines register here)
        from mmdet.datasets.builder import PIPELINES as MMDET_PIPELINES
        found.append(MMDET_PIPELINES)
    except ImportError:
        pass
    try:  # Bench2DriveZoo's in-tree mmcv (mmcv/datasets/builder.py)
        from mmcv.datasets.builder import PIPELINES as B2D_PIPELINES
        found.append(B2D_PIPELINES)
    except ImportError:
        pass
    try:  # mmcv 2.x: mmcv.transforms.TRANSFORMS is this registry; mmdet3d 1.x's are its children
        from mmengine.registry import TRANSFORMS
        found.append(TRANSFORMS)
    except ImportError:
        pass
    unique: list[Any] = []
    for reg in found:
        if all(reg is not r for r in unique):
            unique.append(reg)
    return unique


def _register(cls: type) -> tuple[Any, ...]:
    regs = _registries()
    for reg in regs:
        held = reg.module_dict.get(cls.__name__)
        # a re-import of this module (importlib.reload) replaces its own class; any other holder of the name is kept
        same = held is not None and (held.__module__, held.__qualname__) == (cls.__module__, cls.__qualname__)
        reg.register_module(module=cls, force=same)
    return tuple(regs)


#: The registries ``LoadRealADAnnotations`` was registered in when this module was imported.
REGISTRIES: tuple[Any, ...] = _register(LoadRealADAnnotations)

__all__ = ["DEFAULT_COLUMNS", "LoadRealADAnnotations", "REGISTRIES", "RESULTS_KEYS", "RESULT_KEYS", "ResultsKeyError",
           "nuscenes_results_key"]
