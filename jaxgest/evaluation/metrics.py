"""Classification metrics from class scores (numpy only): top-k, mean per-class accuracy, score fusion,
and the mean and spread of a metric over several seeds.

Scores are (N, C) class probabilities (or any monotone scores, for top-k); labels (N,) class ids.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from jaxgest.errors import UserError


class FusionError(UserError):
    """Runs whose predictions cannot be fused (different samples, classes or order)."""


def topk_accuracy(scores_NC: np.ndarray, labels_N: np.ndarray, k: int) -> float:
    """Fraction of samples whose label is among the k highest scores (ties broken by class id)."""
    scores_NC, labels_N = np.asarray(scores_NC), np.asarray(labels_N)
    if len(labels_N) == 0:
        return 0.0
    k = min(k, scores_NC.shape[1])
    # a stable sort on -score: among equal scores the lower class id ranks first, as argmax does
    top = np.argsort(-scores_NC, axis=1, kind="stable")[:, :k]
    return float((top == labels_N[:, None]).any(axis=1).mean())


def mean_class_accuracy(pred_N: np.ndarray, labels_N: np.ndarray) -> float:
    """Accuracy averaged over the classes present in ``labels_N`` (each class counts once, whatever its size)."""
    pred_N, labels_N = np.asarray(pred_N), np.asarray(labels_N)
    present = np.unique(labels_N)
    if len(present) == 0:
        return 0.0
    return float(np.mean([(pred_N[labels_N == c] == c).mean() for c in present]))


def classification_metrics(scores_NC: np.ndarray, labels_N: np.ndarray) -> dict[str, float]:
    """top1, top5 and mean per-class accuracy of one head's scores."""
    pred = np.argmax(scores_NC, axis=1)
    return {
        "top1": float((pred == labels_N).mean()) if len(labels_N) else 0.0,
        "top5": topk_accuracy(scores_NC, labels_N, 5),
        "mean_class": mean_class_accuracy(pred, labels_N),
    }


def fuse(scores: Sequence[np.ndarray], weights: Sequence[float] | None = None) -> np.ndarray:
    """Weighted sum of several runs' (N, C) scores (PYSKL's multi-stream fusion, e.g. weights 2:2:1:1)."""
    if not scores:
        raise FusionError("nothing to fuse")
    weights = [1.0] * len(scores) if weights is None else list(weights)
    if len(weights) != len(scores):
        raise FusionError(f"{len(weights)} fusion weights for {len(scores)} runs")
    shapes = {np.shape(s) for s in scores}
    if len(shapes) != 1:
        raise FusionError(f"runs hold scores of different shapes {sorted(shapes)}")
    return sum(w * np.asarray(s, np.float64) for w, s in zip(weights, scores))


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof 1; 0 for a single value) of a metric over seeds."""
    v = np.asarray([x for x in values if x is not None and not math.isnan(x)], np.float64)
    if len(v) == 0:
        return float("nan"), float("nan")
    return float(v.mean()), float(v.std(ddof=1)) if len(v) > 1 else 0.0
