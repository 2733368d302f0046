"""Errors of the feature store. Every one names the store file it is about."""
from __future__ import annotations

from schemas.errors import RealadError


class StoreError(RealadError):
    """A store cannot be read or written as asked; the message names the file and the reason."""


class NotAStoreError(StoreError):
    """The store path names something that is not a folder (a file, a FIFO, ...)."""


class StoreMismatchError(StoreError):
    """Rows do not fit the store: embedding size, encoder id or schema version differ (both named)."""


class BadShardError(StoreError):
    """One shard listed in the manifest is missing, truncated, foreign or from a newer schema."""

    def __init__(self, file: str, reason: str) -> None:
        super().__init__(f"{file}: {reason}")
        self.file = file
        self.reason = reason


class AnnotationSetError(StoreError, LookupError):
    """No annotation set was chosen where the store holds several, or the chosen one is unknown."""


class PredicateError(StoreError, ValueError):
    """A ``where=`` / ``annotation_set=`` predicate DuckDB cannot run; the message carries DuckDB's
    reason and the columns the predicate may use."""


class BadArgumentError(StoreError, ValueError):
    """A store call given a value it cannot take (``k < 1``, an empty search text, a zero query vector,
    an unknown column or policy); the message names the argument."""


class FeatureError(StoreError, ValueError):
    """Features or a feature set the memory buffer (:mod:`store.memory`) cannot take or read (the
    message names the row, key or file)."""


class EncoderUnavailableError(StoreError):
    """``embed()`` / search needs the store's text encoder and it cannot be found or loaded here."""


class FieldExistsError(StoreError, KeyError):
    """A dataset item already has a field the annotations would be added under (choose another prefix)."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class MissingKeysError(StoreError, KeyError):
    """Some looked-up keys are not in the store; one error for the whole batch."""

    def __init__(self, message: str, missing: list[str]) -> None:
        super().__init__(message)
        self.missing = missing

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def require_utf8(text: str, what: str, error: type[StoreError] = StoreError) -> str:
    """``text`` unchanged, or ``error`` naming the first character that is not UTF-8: a command
    line argument with an undecodable byte reaches Python as a lone surrogate (``\\udcff`` for
    byte 0xff), which DuckDB and the encoder cannot take."""
    try:
        text.encode("utf-8")
    except UnicodeEncodeError as exc:
        bad = text[exc.start]
        byte = f"byte 0x{ord(bad) - 0xDC00:02x}" if 0xDC80 <= ord(bad) <= 0xDCFF else f"character {ascii(bad)}"
        raise error(f"{what} is not valid UTF-8 text ({byte} at character {exc.start + 1}); write it in UTF-8") from None
    return text
