"""Confine a store's DuckDB connection to reading the store's own shards.

``realad query`` runs SQL the user typed, and DuckDB can read and write any file the user can
(``COPY ... TO``, ``read_csv``, ``ATTACH``), fetch URLs and install extensions from the network.
A query must not be able to change the store it reads (``EXPLAIN ANALYZE COPY (SELECT 42) TO
'STORE/shards/x.parquet' (USE_TMP_FILE false)`` once rewrote a shard, because DuckDB treats every
path on ``allowed_paths`` as writable), so a store connection is confined, in three layers:

1. **No local file at all.** DuckDB reads the shards through :class:`ShardFiles`, a read-only
   file system of our own (``realadstore:///abs/path/shard.parquet``) that opens exactly the
   listed shards, only for reading, and refuses everything else (writing, listing other files,
   deleting, renaming). The settings then turn the rest off, in this order (the last locks them):
   ``allowed_paths`` = those ``realadstore://`` names, ``enable_external_access=false`` (no other
   path, no URL, no ATTACH, no INSTALL), ``disabled_filesystems='LocalFileSystem'`` (DuckDB cannot
   open, create or list any local file, whatever the text), extension autoinstall / autoload off,
   ``allow_extension_repositories='forbidden'``, then ``lock_configuration=true``. The
   connection has no temporary directory (``temp_directory=''``): DuckDB would otherwise allow
   ``.tmp/`` of the working directory, and a query larger than memory fails with DuckDB's own
   out-of-memory error instead of spilling.
2. **Only statements that read.** :func:`check_statements` asks DuckDB's own parser what each
   statement of a text is and runs only SELECT (which covers ``FROM ...``, ``VALUES``,
   ``DESCRIBE``, ``SUMMARIZE`` and ``SHOW``), PIVOT / UNPIVOT and EXPLAIN [ANALYZE] of one of
   those (the statement inside EXPLAIN is parsed and checked the same way); everything else is
   refused in one line, kinds a later DuckDB adds (or that this DuckDB's Python API cannot name,
   such as ``UPDATE EXTENSIONS``) included.
3. Python UDFs (``create_function``, e.g. ``embed()``) and registered Arrow tables still work.

``allow_files=True`` (``realad query --allow-files``) gives the SQL the user's own file access
(local files, COPY, ATTACH, CREATE, ...; the shards are still read through :class:`ShardFiles`);
extensions still never install, load or autoload (INSTALL, LOAD and UPDATE EXTENSIONS are refused
in every mode: no network at run time), the connection still has no temporary directory, and the
configuration is still locked.

Interface, for anything that opens a DuckDB connection over a store::

    con, names = connect(shard_paths)                     # create the views over ``names``
    confine(con, names, allow_files=False)                # once the views exist
    check_statements(sql, allow_files=False)              # before each query
"""
from __future__ import annotations

import datetime as _dt
import os
import threading
from collections.abc import Sequence
from typing import Any

import duckdb
import fsspec

from store.errors import StoreError

#: The protocol under which a confined connection sees its shards (``realadstore:///abs/path``).
PROTOCOL = "realadstore"

#: What a confined query may be: DuckDB statement kinds that only read.
READING = "SELECT (with FROM, VALUES, DESCRIBE, SUMMARIZE, SHOW), PIVOT, UNPIVOT and EXPLAIN of one of those"

#: Statement kinds refused even with ``allow_files`` (extensions never install or load).
EXTENSION_STATEMENTS: frozenset[str] = frozenset({"LOAD", "EXTENSION", "UPDATE_EXTENSIONS"})

HOW_TO_LIFT = "pass --allow-files (open_store(..., allow_files=True)) to give the query your own file access"


class ConfinementError(StoreError):
    """A store query tried something outside what a confined connection allows."""


class ShardFiles(fsspec.AbstractFileSystem):
    """A read-only file system holding exactly the given shard files (absolute paths).

    DuckDB reads a confined store's shards through it (``con.register_filesystem``). Opening any
    other path, or any path for writing, raises ``PermissionError``; the write operations of
    :class:`fsspec.AbstractFileSystem` (rm, mv, mkdir, ...) are not implemented by the base class.
    """

    protocol = PROTOCOL
    cachable = False  # each store its own instance with its own files

    def __init__(self, paths: Sequence[str]) -> None:
        super().__init__()
        self.files = frozenset(os.path.abspath(p) for p in paths)

    @classmethod
    def name_of(cls, path: str) -> str:
        """The name a query reads ``path`` by."""
        return f"{PROTOCOL}://{os.path.abspath(path)}"

    def _listed(self, path: str) -> str:
        p = os.path.abspath(self._strip_protocol(path) or "/")
        if p not in self.files:
            raise PermissionError(f"{path}: not a shard of this store (a confined query reads only the store's shards)")
        return p

    def _open(self, path: str, mode: str = "rb", **kwargs: Any) -> Any:
        p = self._listed(path)
        if mode != "rb":
            raise PermissionError(f"{path}: a store's shards are read-only to queries (mode {mode!r})")
        return _SharedReadFile(p)

    def info(self, path: str, **kwargs: Any) -> dict[str, Any]:
        p = self._listed(path)
        st = os.stat(p)
        return {"name": p, "size": st.st_size, "type": "file", "mtime": st.st_mtime}

    def ls(self, path: str, detail: bool = True, **kwargs: Any) -> list[Any]:
        info = self.info(path)
        return [info] if detail else [info["name"]]

    def modified(self, path: str) -> _dt.datetime:
        return _dt.datetime.fromtimestamp(self.info(path)["mtime"], tz=_dt.timezone.utc)


class _SharedReadFile:
    """A read-only file DuckDB's threads share: DuckDB calls ``seek`` then ``read`` on one handle
    from several threads at once, so each thread keeps its own position and reads with ``pread``
    (a shared offset gave short reads and wrong bytes under load)."""

    def __init__(self, path: str) -> None:
        self.name = path
        self._fd = os.open(path, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))
        self._size = os.fstat(self._fd).st_size
        self._pos = threading.local()
        self.closed = False

    def _at(self) -> int:
        return getattr(self._pos, "at", 0)

    def seek(self, offset: int, whence: int = 0) -> int:
        self._pos.at = offset if whence == 0 else self._at() + offset if whence == 1 else self._size + offset
        return self._pos.at

    def tell(self) -> int:
        return self._at()

    def read(self, n: int = -1) -> bytes:
        at = self._at()
        n = self._size - at if n is None or n < 0 else n
        parts, got = [], 0
        while got < n:
            chunk = os.pread(self._fd, n - got, at + got)
            if not chunk:
                break
            parts.append(chunk)
            got += len(chunk)
        self._pos.at = at + got
        return parts[0] if len(parts) == 1 else b"".join(parts)

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def writable(self) -> bool:
        return False

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            os.close(self._fd)

    def __enter__(self) -> _SharedReadFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


def connect(shard_paths: Sequence[str]) -> tuple[duckdb.DuckDBPyConnection, list[str]]:
    """A new in-memory connection that reads ``shard_paths`` through :class:`ShardFiles`, and the
    names (``realadstore://...``, same order) the views must read them by. Extensions never
    autoinstall or autoload and there is no temporary directory from the start; call
    :func:`confine` once the views exist."""
    con = duckdb.connect(":memory:", config={"autoinstall_known_extensions": False,
                                             "autoload_known_extensions": False, "temp_directory": ""})
    con.register_filesystem(ShardFiles(shard_paths))
    con.execute("SET parquet_metadata_cache = true")  # listed shards never change: read each footer once
    return con, [ShardFiles.name_of(p) for p in shard_paths]


def confine(con: duckdb.DuckDBPyConnection, read_names: Sequence[str], *, allow_files: bool = False) -> None:
    """Limit ``con`` (from :func:`connect`) to reading ``read_names``; see the module docstring.

    With ``allow_files`` external access and local files stay on, but extensions still never
    install, autoload or download and the configuration is locked.
    """
    if not allow_files:
        listing = "[" + ", ".join(_sql_str(str(p)) for p in read_names) + "]"
        con.execute(f"SET allowed_paths = {listing}")  # before external access goes off (order matters)
        con.execute("SET enable_external_access = false")
        con.execute("SET disabled_filesystems = 'LocalFileSystem'")  # after: it checks files itself
    con.execute("SET autoinstall_known_extensions = false")
    con.execute("SET autoload_known_extensions = false")
    con.execute("SET allow_extension_repositories = 'forbidden'")
    con.execute("SET lock_configuration = true")


def _short(text: str) -> str:
    text = " ".join(text.split())
    return text if len(text) <= 60 else text[:57] + "..."


def _tokens(sql: str) -> list[tuple[int, str, str]]:
    """``(offset, text, kind)`` of each token of ``sql`` by DuckDB's own tokenizer, comments left out."""
    toks = duckdb.tokenize(sql)
    ends = [o for o, _ in toks[1:]] + [len(sql)]
    return [(o, sql[o:e].strip(), t.name) for (o, t), e in zip(toks, ends) if t.name != "comment"]


def _parse(sql: str) -> list[tuple[str, str]]:
    """``(kind, text)`` of each statement of ``sql``. A kind DuckDB's Python API cannot name
    (``UPDATE EXTENSIONS`` in duckdb 2.0.1) is refused here, naming the text's first words."""
    try:
        return [(st.type.name, st.query) for st in duckdb.extract_statements(sql)]
    except ValueError:  # "29 is not a valid StatementType"
        words = " ".join(t for _, t, _ in _tokens(sql)[:2]).upper()
        kind = "UPDATE_EXTENSIONS" if words == "UPDATE EXTENSIONS" else words or "unknown"
        raise ConfinementError(f"refused {kind} statement ({_short(sql)!r}): a kind of statement store queries never "
                               f"run (they may run {READING}; extensions never install, update or load)") from None


def _is_query(text: str) -> bool:
    """Whether a statement DuckDB calls MULTI (a PIVOT whose values are looked up first) is a query:
    it parses as a subquery. ``COPY (PIVOT ...) TO``, ``INSERT INTO t PIVOT ...`` or ``CREATE TABLE
    t AS PIVOT ...`` do not (the newlines keep a trailing ``--`` comment from eating the ``)``)."""
    try:
        return [k for k, _ in _parse(f"SELECT * FROM (\n{text}\n)")] in (["SELECT"], ["MULTI"])
    except (duckdb.Error, StoreError):
        return False


def _explained(text: str) -> str | None:
    """The statement inside ``EXPLAIN [ANALYZE | (options)] <statement>``, or None if not found."""
    toks = _tokens(text)
    if not toks or toks[0][1].upper() != "EXPLAIN":
        return None
    i = 1
    if i < len(toks) and toks[i][1].upper() in ("ANALYZE", "ANALYSE"):
        i += 1
    elif i < len(toks) and toks[i][1] == "(":
        depth = 0
        while i < len(toks):
            depth += toks[i][1].count("(") - toks[i][1].count(")") if toks[i][2] == "operator" else 0
            i += 1
            if depth == 0:
                break
    return text[toks[i][0]:] if i < len(toks) else None


def _refusal(kind: str, text: str) -> ConfinementError:
    if kind in EXTENSION_STATEMENTS:
        return ConfinementError(f"refused {kind} statement ({_short(text)!r}): extensions never install, update or "
                                "load in store queries (no network at run time), --allow-files or not")
    return ConfinementError(f"refused {kind} statement ({_short(text)!r}): store queries may only read the store's "
                            f"shards and never write files; they run {READING}. {HOW_TO_LIFT}")


def _check(kind: str, text: str, allow_files: bool) -> None:
    if kind in EXTENSION_STATEMENTS:
        raise _refusal(kind, text)
    if allow_files:
        return
    if kind == "SELECT" or (kind == "MULTI" and _is_query(text)):
        return
    if kind in ("EXPLAIN", "MULTI"):
        inner = _explained(text)
        if inner is not None:
            statements = _parse(inner)
            if len(statements) == 1:
                inner_kind, inner_text = statements[0]
                try:
                    _check(inner_kind, inner_text, allow_files)
                    return
                except ConfinementError:
                    kind = f"EXPLAIN of a {inner_kind}"
    if kind == "MULTI":  # a PIVOT inside COPY, INSERT, CREATE, ...: name the outer statement
        kind = f"{(_tokens(text)[:1] or [(0, 'MULTI', '')])[0][1].upper()} (with a PIVOT inside)"
    raise _refusal(kind, text)


def check_statements(sql: str, *, allow_files: bool = False) -> None:
    """Raise :class:`ConfinementError` naming the first statement of ``sql`` a store connection
    does not run (see the module docstring): with ``allow_files`` only extension statements.

    DuckDB's own parser decides; a text it cannot parse raises :class:`StoreError` with DuckDB's
    syntax error (what running it would say), never runs.
    """
    try:
        statements = _parse(sql)
    except duckdb.Error as exc:
        raise StoreError(f"query failed: {exc}") from None
    for kind, text in statements:
        _check(kind, text, allow_files)
