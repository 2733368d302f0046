"""The store's own text encoder, for ``embed(text)`` in SQL and for :meth:`store.Store.search`.

A store's embeddings were made by one encoder (``manifest.encoder_id``); a query vector must come
from the same one, or cosine similarities mean nothing. The encoder is found, in this order:

1. the folder the user names (``open_store(..., encoder=FOLDER)``, ``--encoder FOLDER``), accepted
   only when its id is the store's;
2. the bundled default, when the store's encoder is ``sentence-transformers/all-MiniLM-L6-v2``;
3. the folders the store's run records say the encoder was loaded from (``store.runs``), where they
   still exist and still have that id.

Otherwise :class:`store.errors.EncoderUnavailableError` says which encoder is needed and how to
give it. Nothing loads until a query uses ``embed()`` or a search runs: ``embed`` is registered on
every connection of the store as a vectorised (Arrow) DuckDB function that loads the encoder on its
first call; each batch of texts is encoded once per distinct text, and a constant argument
(``embed('a pedestrian crosses')``) is folded by DuckDB into one call per query.
"""
from __future__ import annotations

import os
import re
import threading
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa

from store.encoder import DEFAULT, DEFAULT_ENCODER_ID, EncoderError, encoder_id_for, load_encoder
from store.errors import EncoderUnavailableError
from store.runs import encoder_folders

#: The SQL function's name.
FUNCTION = "embed"
_USES_EMBED = re.compile(rf"\b{FUNCTION}\s*\(", re.IGNORECASE)


def uses_embed(query: str) -> bool:
    """Whether a query text calls ``embed(...)`` (then the encoder is loaded before it runs)."""
    return bool(_USES_EMBED.search(query))


class StoreEncoder:
    """Finds and lazily loads a store's encoder; thread-safe (DuckDB may call from its threads)."""

    def __init__(self, root: str | os.PathLike, encoder_id: str, embedding_dim: int, *, spec: str | None = None,
                 device: str = "cpu") -> None:
        self.root = Path(root)
        self.encoder_id = encoder_id
        self.embedding_dim = int(embedding_dim)
        self.spec = spec
        self.device = device
        self._encoder: Any = None
        self._lock = threading.Lock()

    def _candidates(self) -> list[str]:
        if self.spec is not None:
            return [self.spec]
        out = [DEFAULT] if self.encoder_id == DEFAULT_ENCODER_ID else []
        return out + encoder_folders(self.root, self.encoder_id)

    def resolve(self) -> str:
        """The encoder spec to load (``default`` or a folder), checked against the store's id."""
        tried = []
        for spec in self._candidates():
            try:
                got = encoder_id_for(spec)
            except (EncoderError, OSError) as exc:
                tried.append(f"{spec} ({exc})")
                continue
            if got == self.encoder_id:
                return spec
            tried.append(f"{spec} (its id is {got})")
        if self.spec is not None:
            raise EncoderUnavailableError(
                f"encoder {tried[0]} cannot embed queries for store {self.root}: its embeddings were made by "
                f"{self.encoder_id!r}; give that encoder's folder")
        where = f"; tried {', '.join(tried)}" if tried else " and its run records name no folder for it"
        raise EncoderUnavailableError(
            f"the text encoder of store {self.root}, {self.encoder_id!r}, is not available locally{where}. "
            "Pass its folder (--encoder FOLDER, or open_store(..., encoder=FOLDER)) to use embed() or search")

    def get(self) -> Any:
        """The loaded :class:`store.encoder.TextEncoder` (loaded on first call)."""
        with self._lock:
            if self._encoder is None:
                spec = self.resolve()
                try:
                    enc = load_encoder(spec, device=self.device)
                except EncoderError as exc:
                    raise EncoderUnavailableError(f"cannot load the encoder of store {self.root}: {exc}") from exc
                if enc.dim != self.embedding_dim:
                    raise EncoderUnavailableError(f"encoder {spec} gives {enc.dim}-d vectors, store {self.root} "
                                                  f"holds {self.embedding_dim}-d ones")
                self._encoder = enc
            return self._encoder

    def encode(self, texts: list[str]) -> np.ndarray:
        """(N, D) float32 unit vectors of ``texts``."""
        return self.get().encode(texts)

    def udf(self, texts: pa.Array) -> pa.Array:
        """The DuckDB ``embed`` function over one vector of texts: nulls stay null, each distinct text is
        encoded once."""
        texts = texts.cast(pa.string())
        valid = texts.is_valid().to_numpy(zero_copy_only=False)
        values = texts.to_pylist()
        unique = sorted({v for v, ok in zip(values, valid) if ok})
        vecs = np.zeros((len(values), self.embedding_dim), dtype=np.float32)
        if unique:
            enc = self.encode(unique)
            pos = {t: i for i, t in enumerate(unique)}
            for i, (v, ok) in enumerate(zip(values, valid)):
                if ok:
                    vecs[i] = enc[pos[v]]
        mask = None if valid.all() else pa.array(~valid)
        return pa.FixedSizeListArray.from_arrays(pa.array(vecs.reshape(-1), pa.float32()), self.embedding_dim, mask=mask)

    def register(self, con: duckdb.DuckDBPyConnection) -> None:
        """Add ``embed(VARCHAR) -> FLOAT[D]`` to ``con`` (works on a confined connection too)."""
        from duckdb import sqltypes

        con.create_function(FUNCTION, self.udf, [sqltypes.VARCHAR], duckdb.sqltype(f"FLOAT[{self.embedding_dim}]"),
                            type="arrow", null_handling="special")
