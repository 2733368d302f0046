"""Arrow column chunks copied into numpy buffers, nulls as zeros (shared by the reader and the sidecar writer)."""
from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc


def fixed_list_values(chunk: pa.Array) -> np.ndarray:
    """A fixed-size list chunk's values as an (n, width) numpy view of its child's data buffer
    (zero-copy; the slots of null lists hold junk)."""
    n, width = len(chunk), chunk.type.list_size
    child = chunk.values
    data = np.frombuffer(child.buffers()[1], dtype=child.type.to_pandas_dtype())
    start = child.offset + chunk.offset * width
    return data[start:start + n * width].reshape(n, width)


def fill(out: np.ndarray, chunk: pa.Array, mask: np.ndarray | None = None) -> None:
    """Copy one Arrow column chunk (rows selected by ``mask``) into ``out``; nulls become zeros.

    Fixed-size lists are read from their child's data buffer as is (zero-copy until the one copy
    into ``out``, see :func:`fixed_list_values`); the slots of null lists are zeroed.
    """
    n = len(chunk)
    valid = np.ones(n, dtype=bool) if chunk.null_count == 0 else chunk.is_valid().to_numpy(zero_copy_only=False)
    if pa.types.is_fixed_size_list(chunk.type):
        vals = fixed_list_values(chunk)
    elif pa.types.is_list(chunk.type) or pa.types.is_large_list(chunk.type):
        width = out.shape[1]
        vals = np.zeros((n, width), dtype=out.dtype)
        vals[valid] = pc.list_flatten(chunk).to_numpy(zero_copy_only=False).reshape(-1, width)
    else:
        vals = chunk.to_numpy(zero_copy_only=False)
    if mask is not None:
        vals, valid = vals[mask], valid[mask]
    out[...] = vals
    if not valid.all():
        out[~valid] = 0
