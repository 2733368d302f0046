"""A backend's answer: the text, and why its generation ended.

Backends return :class:`Answer` s where they know the finish reason (``str`` subclasses, so every
caller that wants text has text): ``stop`` (the model ended its answer), ``length`` (cut by
``max_new_tokens``), or what a server says (OpenAI ``finish_reason``: also ``content_filter``,
...). A plain ``str`` is an answer whose finish reason is unknown. The scheduler records it per
attempt (the store's ``strategy_finish`` / ``command_finish``).
"""
from __future__ import annotations

#: The finish reason of an answer cut by ``max_new_tokens``.
LENGTH = "length"
STOP = "stop"


class Answer(str):
    """Answer text with its ``finish_reason`` (None: unknown)."""

    finish_reason: str | None

    def __new__(cls, text: str, finish_reason: str | None = None) -> Answer:
        obj = super().__new__(cls, text)
        obj.finish_reason = finish_reason
        return obj

    def __reduce__(self):  # pickled across processes (Ray workers) with its reason
        return (Answer, (str(self), self.finish_reason))


def finish_reason(answer: object) -> str | None:
    """The finish reason of a backend's answer (None for a plain string or anything else)."""
    reason = getattr(answer, "finish_reason", None)
    return reason if isinstance(reason, str) else None


__all__ = ["Answer", "LENGTH", "STOP", "finish_reason"]
