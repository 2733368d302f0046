"""The tactical command vocabulary of ReAL-AD, in canonical order.

The order here fixes the one-hot layout stored in ``command_onehot`` (12 int8 slots):
direction (3), lane (3), speed (3), emergency (3). Readers index slots through
:data:`ONEHOT_SLOTS`; nothing else in the project may hard-code the layout.

The probability-based prompt of the paper adds a fourth speed option, ``STOP``, in its output
format (but not in its type list: a quirk of the paper, kept as is). Probabilities are stored in
the 13-slot layout :data:`PROB_SLOTS`.
"""
from __future__ import annotations

import itertools
from collections.abc import Mapping

import numpy as np

from schemas.errors import SchemaError

CATEGORIES: tuple[str, ...] = ("direction", "lane", "speed", "emergency")

OPTIONS: dict[str, tuple[str, ...]] = {
    "direction": ("LEFT_TURN", "RIGHT_TURN", "CONTINUE_STRAIGHT"),
    "lane": ("KEEP_LANE", "CHANGE_LANE_LEFT", "CHANGE_LANE_RIGHT"),
    "speed": ("ACCELERATE", "DECELERATE", "MAINTAIN_SPEED"),
    "emergency": ("EMERGENCY_BRAKE", "PARK", "NO_ACTION"),
}

#: Options of the probability-based prompt: speed has STOP as its fourth option.
PROB_OPTIONS: dict[str, tuple[str, ...]] = {
    **OPTIONS,
    "speed": OPTIONS["speed"] + ("STOP",),
}

#: The labels of the one-hot prompt's output format ("Direction Control: <...>").
LABELS: dict[str, str] = {
    "direction": "Direction Control",
    "lane": "Lane Management",
    "speed": "Speed Control",
    "emergency": "Emergency Control",
}

#: Other names the paper's prompts use for the same categories (type lists, probabilistic prompt).
LABEL_ALIASES: dict[str, tuple[str, ...]] = {
    "direction": ("Primary Direction Control",),
    "lane": ("Lane Positioning",),
    "speed": ("Speed Regulation",),
    "emergency": (),
}

ONEHOT_SLOTS: tuple[tuple[str, str], ...] = tuple(
    (cat, opt) for cat in CATEGORIES for opt in OPTIONS[cat]
)
ONEHOT_SIZE = len(ONEHOT_SLOTS)  # 12

PROB_SLOTS: tuple[tuple[str, str], ...] = tuple(
    (cat, opt) for cat in CATEGORIES for opt in PROB_OPTIONS[cat]
)
PROB_SIZE = len(PROB_SLOTS)  # 13

_OFFSETS = {}
_o = 0
for _cat in CATEGORIES:
    _OFFSETS[_cat] = _o
    _o += len(OPTIONS[_cat])
del _o, _cat

#: All 3^4 = 81 valid command choices, as dicts, in canonical (lexicographic slot) order.
ALL_COMBINATIONS: tuple[dict[str, str], ...] = tuple(
    dict(zip(CATEGORIES, combo)) for combo in itertools.product(*(OPTIONS[c] for c in CATEGORIES))
)


def choice_indices(choices: Mapping[str, str]) -> tuple[int, int, int, int]:
    """Index of each category's option within :data:`OPTIONS` (raises ``KeyError``/``ValueError``)."""
    return tuple(OPTIONS[cat].index(choices[cat]) for cat in CATEGORIES)  # type: ignore[return-value]


def onehot(choices: Mapping[str, str]) -> np.ndarray:
    """12-slot int8 one-hot of a full set of choices, in the canonical layout."""
    vec = np.zeros(ONEHOT_SIZE, dtype=np.int8)
    for cat, idx in zip(CATEGORIES, choice_indices(choices)):
        vec[_OFFSETS[cat] + idx] = 1
    return vec


def choices_from_onehot(vec) -> dict[str, str]:
    """Inverse of :func:`onehot`; raises ``ValueError`` unless each category has exactly one hot slot."""
    arr = np.asarray(vec).reshape(-1)
    if arr.shape[0] != ONEHOT_SIZE:
        raise SchemaError(f"one-hot must have {ONEHOT_SIZE} slots, got {arr.shape[0]}")
    out = {}
    for cat in CATEGORIES:
        seg = arr[_OFFSETS[cat] : _OFFSETS[cat] + len(OPTIONS[cat])]
        hot = np.flatnonzero(seg)
        if len(hot) != 1 or seg[hot[0]] != 1:
            raise SchemaError(f"category {cat!r} must have exactly one hot slot, got {seg.tolist()}")
        out[cat] = OPTIONS[cat][int(hot[0])]
    return out


def format_command(choices: Mapping[str, str]) -> str:
    """The canonical answer text in the one-hot prompt's output format (four lines)."""
    return "\n".join(f"{LABELS[cat]}: {choices[cat]}" for cat in CATEGORIES)


def probs_vector(probs: Mapping[str, Mapping[str, float]]) -> np.ndarray:
    """13-slot float32 vector of per-category probabilities, in the :data:`PROB_SLOTS` layout."""
    return np.array([float(probs[cat][opt]) for cat, opt in PROB_SLOTS], dtype=np.float32)


def probs_to_choices(probs: Mapping[str, Mapping[str, float]]) -> dict[str, str]:
    """Argmax choice per category over the one-hot vocabulary (:data:`OPTIONS`).

    ``STOP`` (probability prompt only) has no one-hot slot; a stop is a deceleration to zero, so its
    probability counts toward ``DECELERATE`` before the argmax (never toward ACCELERATE by a tie).
    The full distribution stays in ``command_probs``. Ties go to the earlier option in canonical order.
    """
    out = {}
    for cat in CATEGORIES:
        opts = OPTIONS[cat]
        vals = [float(probs[cat][o]) for o in opts]
        if cat == "speed":
            vals[opts.index("DECELERATE")] += float(probs[cat].get("STOP", 0.0))
        out[cat] = opts[int(np.argmax(vals))]
    return out
