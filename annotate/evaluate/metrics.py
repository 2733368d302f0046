"""The figures of ``realad eval`` from a confusion matrix, with numpy only (the tests check them
against scikit-learn): agreement, macro-F1, Cohen's kappa, majority baseline, per-option
precision / recall / F1, the 95% Wilson interval of the agreement, and McNemar's test of two sets
on the same frames."""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass(frozen=True)
class Figures:
    """The figures of one confusion matrix (rows reference, columns annotation)."""

    labels: tuple[str, ...]
    confusion: np.ndarray  # (k, k) int64
    compared: int
    agreement: float | None
    macro_f1: float | None
    kappa: float | None
    majority_option: str | None
    majority_baseline: float | None
    per_option: dict[str, dict[str, float | int]]
    agreement_ci95: tuple[float, float] | None = None


#: The normal quantile of a two-sided 95% interval.
_Z95 = 1.959963984540054


def wilson_interval(hits: int, n: int, z: float = _Z95) -> tuple[float, float] | None:
    """The Wilson score interval of the proportion ``hits / n`` (None for n = 0)."""
    if n <= 0:
        return None
    p, z2 = hits / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * np.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    low = 0.0 if hits == 0 else max(0.0, centre - half)  # exact ends: rounding must not leave p outside
    high = 1.0 if hits == n else min(1.0, centre + half)
    return float(low), float(high)


def mcnemar_p(only_a: int, only_b: int) -> float:
    """Two-sided p-value of McNemar's test on the discordant pairs: frames only A got right, frames only
    B got right. Exact (binomial, p = 1/2) up to 10,000 discordant frames, the continuity-corrected
    chi-square beyond (where the two agree to 3 digits)."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    k = min(only_a, only_b)
    if n <= 10_000:
        logs = [math.lgamma(n + 1) - math.lgamma(i + 1) - math.lgamma(n - i + 1) - n * math.log(2) for i in range(k + 1)]
        top = max(logs)
        return min(1.0, 2 * math.exp(top) * sum(math.exp(v - top) for v in logs))
    chi2 = (abs(only_a - only_b) - 1) ** 2 / n
    return math.erfc(math.sqrt(chi2 / 2))


@dataclass(frozen=True)
class Paired:
    """Two sets against the same reference on the same frames (both valid, reference stated)."""

    category: str
    set_a: str
    set_b: str
    frames: int
    agreement_a: float | None
    agreement_b: float | None
    only_a: int  # frames A gets right and B wrong
    only_b: int  # frames B gets right and A wrong
    p_value: float  # McNemar, two-sided: how likely a difference this large is between equally good sets

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def figures(confusion: np.ndarray, labels: Sequence[str]) -> Figures:
    """Agreement, macro-F1, Cohen's kappa, majority baseline and per-option figures of a confusion matrix.

    ``confusion[i, j]`` counts frames whose reference is ``labels[i]`` and annotation ``labels[j]``.
    With no frames every ratio is ``None``.
    """
    c = np.asarray(confusion, dtype=np.int64)
    if c.shape != (len(labels), len(labels)):
        raise ValueError(f"confusion matrix of shape {c.shape} for {len(labels)} labels")
    n = int(c.sum())
    ref_counts, ann_counts, hits = c.sum(axis=1), c.sum(axis=0), np.diag(c)
    with np.errstate(divide="ignore", invalid="ignore"):
        precision = np.where(ann_counts > 0, hits / np.maximum(ann_counts, 1), 0.0)
        recall = np.where(ref_counts > 0, hits / np.maximum(ref_counts, 1), 0.0)
        denom = ref_counts + ann_counts  # 2tp + fp + fn
        f1 = np.where(denom > 0, 2 * hits / np.maximum(denom, 1), 0.0)
    per_option = {lab: {"precision": float(precision[i]), "recall": float(recall[i]), "f1": float(f1[i]),
                        "support": int(ref_counts[i]), "predicted": int(ann_counts[i])}
                  for i, lab in enumerate(labels)}
    if n == 0:
        return Figures(tuple(labels), c, 0, None, None, None, None, None, per_option)
    agreement = float(hits.sum() / n)
    present = denom > 0
    macro_f1 = float(f1[present].mean())
    chance = float((ref_counts * ann_counts).sum() / (n * n))
    kappa = None if chance >= 1.0 else float((agreement - chance) / (1.0 - chance))
    top = int(np.argmax(ref_counts))  # ties: the earlier option in canonical order
    return Figures(tuple(labels), c, n, agreement, macro_f1, kappa, labels[top], float(ref_counts[top] / n),
                   per_option, wilson_interval(int(hits.sum()), n))


def confusion_matrix(reference: Sequence[int] | np.ndarray, annotation: Sequence[int] | np.ndarray, k: int) -> np.ndarray:
    """(k, k) counts of (reference index, annotation index) pairs."""
    r = np.asarray(reference, dtype=np.int64)
    a = np.asarray(annotation, dtype=np.int64)
    return np.bincount(r * k + a, minlength=k * k).reshape(k, k)


__all__ = ["Figures", "Paired", "confusion_matrix", "figures", "mcnemar_p", "wilson_interval"]
