"""Query results as strict JSON, for every type DuckDB can return (``realad query --format json``,
``realad export --format jsonl``, ``realad show --json``).

JSON has numbers, strings, booleans, null, arrays and objects only; this is how the rest maps
(docs/store.md, "What `query` may touch", lists it too):

=================================  ==========================================================
DuckDB / Arrow type                JSON
=================================  ==========================================================
BOOLEAN, integers, VARCHAR, ENUM   as they are (HUGEINT / UHUGEINT: exact integers)
FLOAT, DOUBLE                      numbers; **NaN, Infinity and -Infinity become null**
DECIMAL(p, s)                      a number: an exact integer when s = 0, else a double
                                   (``SELECT 1.5`` gives ``1.5``; CAST to VARCHAR for all digits)
DATE, TIME, TIMESTAMP[_TZ]         ISO 8601 strings (``"2026-03-01"``, ``"12:34:56"``,
                                   ``"2026-03-01T12:00:00+00:00"``)
INTERVAL                           ISO 8601 duration strings (``"P1M3DT4.5S"``, ``"PT0S"``)
BLOB, BIT                          base64 strings (RFC 4648, with padding)
UUID                               canonical strings
LIST, ARRAY                        arrays; STRUCT: objects; MAP: objects (keys as strings)
=================================  ==========================================================

The output never contains ``NaN`` or ``Infinity`` tokens (they are not JSON; ``json.dumps`` runs with
``allow_nan=False``). Columns whose type needs no change (strings, integers, booleans, lists of
them, float columns without a non-finite value) are taken over from Arrow as they are, so large
exports do not pay a Python call per value.
"""
from __future__ import annotations

import base64
import datetime as _dt
import decimal
import json
import math
import uuid
from collections.abc import Callable, Iterable
from typing import Any

import pyarrow as pa
import pyarrow.compute as pc

_MonthDayNano = type(pa.scalar((1, 2, 3), type=pa.month_day_nano_interval()).as_py())


def _iso_duration(months: int, days: int, nanoseconds: int) -> str:
    """ISO 8601 duration of an interval (months, days and nanoseconds kept apart, as SQL does)."""
    sign = "-" if (months, days, nanoseconds) < (0, 0, 0) and max(months, days, nanoseconds) <= 0 else ""
    if sign:
        months, days, nanoseconds = -months, -days, -nanoseconds
    date = (f"{months // 12}Y" if months // 12 else "") + (f"{months % 12}M" if months % 12 else "") + \
        (f"{days}D" if days else "")
    secs = ""
    if nanoseconds:
        whole, frac = divmod(abs(nanoseconds), 1_000_000_000)
        text = str(whole) + (f".{frac:09d}".rstrip("0") if frac else "")
        secs = f"T{'-' if nanoseconds < 0 else ''}{text}S"
    return sign + "P" + (date + secs if date or secs else "T0S")


def to_plain(value: Any) -> Any:
    """One value (as ``to_pylist`` gives it) as JSON-able Python, by the table in the module docstring."""
    if value is None or isinstance(value, (bool, int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, decimal.Decimal):
        if not value.is_finite():
            return None
        return int(value) if value.as_tuple().exponent >= 0 else float(value)
    if isinstance(value, (_dt.datetime, _dt.date, _dt.time)):  # pandas.Timestamp is a datetime
        return value.isoformat()
    if isinstance(value, _dt.timedelta):
        return _iso_duration(0, value.days, (value.seconds * 1_000_000 + value.microseconds) * 1000)
    if isinstance(value, _MonthDayNano):
        return _iso_duration(value.months, value.days, value.nanoseconds)
    if isinstance(value, (bytes, bytearray, memoryview)):
        return base64.b64encode(bytes(value)).decode("ascii")
    if isinstance(value, uuid.UUID):
        return str(value)
    if isinstance(value, dict):
        return {k if isinstance(k, str) else json.dumps(to_plain(k)).strip('"'): to_plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_plain(v) for v in value]
    return str(value)


def _leaves(t: pa.DataType) -> Iterable[pa.DataType]:
    if pa.types.is_dictionary(t):
        yield from _leaves(t.value_type)
    elif pa.types.is_list(t) or pa.types.is_large_list(t) or pa.types.is_fixed_size_list(t) or \
            getattr(pa.types, "is_list_view", lambda _: False)(t):
        yield from _leaves(t.value_type)
    elif pa.types.is_struct(t):
        for i in range(t.num_fields):
            yield from _leaves(t.field(i).type)
    else:
        yield t


def _as_is(t: pa.DataType) -> bool:
    return (pa.types.is_null(t) or pa.types.is_boolean(t) or pa.types.is_integer(t) or pa.types.is_string(t)
            or pa.types.is_large_string(t) or getattr(pa.types, "is_string_view", lambda _: False)(t))


def _flat_values(arr: pa.Array) -> pa.Array:
    """The leaf values of a (nested list of) float array."""
    while not pa.types.is_floating(arr.type):
        arr = pc.list_flatten(arr)
    return arr


def _converter(column: pa.ChunkedArray) -> Callable[[Any], Any] | None:
    """How to convert a column's ``to_pylist`` values (None: they are JSON-able as they are)."""
    t = column.type
    if pa.types.is_map(t) or pa.types.is_struct(t):
        return to_plain
    leaves = list(_leaves(t))
    if all(_as_is(leaf) for leaf in leaves):
        return None
    if all(_as_is(leaf) or pa.types.is_floating(leaf) for leaf in leaves) and not pa.types.is_dictionary(t):
        try:
            values = pa.chunked_array([_flat_values(c) for c in column.chunks], type=next(
                leaf for leaf in leaves if pa.types.is_floating(leaf)))
        except (pa.ArrowException, StopIteration):
            return to_plain
        if not pc.any(pc.invert(pc.is_finite(values))).as_py():
            return None
    return to_plain


def plain_rows(table: pa.Table | pa.RecordBatch) -> list[dict[str, Any]]:
    """The rows of ``table`` as JSON-able dicts (column order kept)."""
    if isinstance(table, pa.RecordBatch):
        table = pa.Table.from_batches([table])
    names = table.column_names
    columns = []
    for col in table.columns:
        values = col.to_pylist(maps_as_pydicts="lossy")
        conv = _converter(col)
        columns.append(values if conv is None else [conv(v) for v in values])
    return [dict(zip(names, row)) for row in zip(*columns)] if columns else [{} for _ in range(table.num_rows)]


def dumps(value: Any, **kw: Any) -> str:
    """``json.dumps`` that refuses NaN / Infinity (values must have gone through this module)."""
    return json.dumps(value, allow_nan=False, **kw)
