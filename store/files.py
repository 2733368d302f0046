"""Reading a file someone else may have put in place: what it is, and its bytes within a bound.

:func:`file_kind` names what a path is when it is no regular file (a FIFO, a folder, a device),
for messages; :func:`read_small_file` reads a file that must be a regular file of bounded size (a
run record given to ``--from-run``): a FIFO would block the reader forever, a link to ``/dev/zero``
would fill its memory, so both are refused before a byte is read, and reading stops one byte past
the bound whatever the file claims (``/proc`` files say they are empty).
"""
from __future__ import annotations

import os
import stat
from collections.abc import Callable

_FILE_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
               (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def file_kind(mode: int) -> str | None:
    """What a non-regular file is (``"a FIFO"``, ``"a folder"``, ...) from its ``st_mode``; None for a regular file."""
    if stat.S_ISREG(mode):
        return None
    return next((name for test, name in _FILE_KINDS if test(mode)), "not a regular file")


def read_small_file(path: str | os.PathLike, max_bytes: int, error: Callable[[str], Exception]) -> bytes:
    """The bytes of the regular file ``path`` (symlinks followed), at most ``max_bytes`` of them;
    ``error(reason)`` is raised for anything else (``"a FIFO, not a regular file"``, ``"more than N
    bytes"``). FileNotFoundError and other OSErrors of opening pass through."""
    # O_NONBLOCK: opening a FIFO for reading does not wait for a writer (it is refused just after)
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        st = os.fstat(fd)
        kind = file_kind(st.st_mode)
        if kind:
            raise error(f"{kind}, not a regular file")
        if st.st_size > max_bytes:
            raise error(f"{st.st_size} bytes, more than {max_bytes} bytes")
        f = os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
    with f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise error(f"more than {max_bytes} bytes")
    return data


__all__ = ["file_kind", "read_small_file"]
