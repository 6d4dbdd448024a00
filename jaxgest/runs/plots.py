"""Evaluation reports: confusion matrix, per-class accuracy, training curves (matplotlib, Agg)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest.errors import UserError


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def confusion_matrix(labels_N: np.ndarray, preds_N: np.ndarray, num_classes: int) -> np.ndarray:
    """(K, K) counts: row = true class, column = predicted class."""
    cm = np.zeros((num_classes, num_classes), np.int64)
    np.add.at(cm, (labels_N, preds_N), 1)
    return cm


def per_class_accuracy(cm_KK: np.ndarray, classes: list[str]) -> dict[str, float | None]:
    """Recall of each class (None for a class without test samples)."""
    totals = cm_KK.sum(1)
    return {c: (float(cm_KK[i, i] / totals[i]) if totals[i] else None) for i, c in enumerate(classes)}


def plot_confusion(cm_KK: np.ndarray, classes: list[str], path: Path, title: str = "") -> None:
    """Row-normalised confusion matrix as a PNG (counts printed where the matrix is small)."""
    plt = _pyplot()
    k = len(classes)
    norm = cm_KK / np.maximum(cm_KK.sum(1, keepdims=True), 1)
    size = max(5.0, 0.32 * k + 2)
    fig, ax = plt.subplots(figsize=(size, size))
    im = ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xlabel("predicted")
    ax.set_ylabel("true")
    ax.set_title(title)
    if k <= 30:
        ax.set_xticks(range(k), classes, rotation=60, ha="right", fontsize=8)
        ax.set_yticks(range(k), classes, fontsize=8)
        for i in range(k):
            for j in range(k):
                if cm_KK[i, j]:
                    ax.text(
                        j,
                        i,
                        str(cm_KK[i, j]),
                        ha="center",
                        va="center",
                        fontsize=7,
                        color="white" if norm[i, j] > 0.5 else "black",
                    )
    bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    bar.set_label("fraction of the true class's samples")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class MetricsLogError(UserError):
    """A metrics.jsonl with a damaged line that is not the last one."""


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The records of a metrics.jsonl; a torn last line (a run killed while writing it) is left out."""
    lines = [(n, line) for n, line in enumerate(Path(path).read_text(errors="replace").splitlines(), 1) if line.strip()]
    records = []
    for k, (n, line) in enumerate(lines):
        try:
            record = json.loads(line)
            if not isinstance(record, dict):
                raise ValueError("not a JSON object")
        except ValueError as e:
            if k == len(lines) - 1:
                break  # torn by a kill mid-write: the run that resumes rewrites it
            raise MetricsLogError(f"{path}:{n}: damaged record ({e})") from e
        records.append(record)
    return records


def _series(ax, steps: list[int], values: list[float], label: str, **kw) -> None:
    """One curve; with few points a marker on each, so a single evaluation is visible too."""
    marker = "o" if len(steps) <= 30 else None
    ax.plot(steps, values, marker=marker, ms=3, label=label, **kw)


def plot_training_curves(metrics: list[dict[str, Any]], path: Path, title: str = "") -> None:
    """Cross-entropy, the regulariser, accuracy and the learning rate against step, every axis labelled.

    The training loss is split into its cross-entropy (``ce``) and the L1 term (``l1``, unweighted)
    where the run logs them (the evaluations' ``ce`` too), so the curve shows what the classifier
    does and not the regulariser's size; evaluations are labelled with their split.
    """
    from matplotlib.ticker import MaxNLocator

    plt = _pyplot()
    train = [m for m in metrics if m.get("event") == "train" and "setting" not in m]
    evals = [m for m in metrics if m.get("event") == "eval" and "setting" not in m]
    split = evals[0].get("split", "eval") if evals else "eval"
    has_reg = bool(train) and "l1" in train[0]
    fig, axes = plt.subplots(1, 3 if has_reg else 2, figsize=(15 if has_reg else 11, 4))
    ax_loss, ax_acc = axes[0], axes[-1]
    if train:
        key = "ce" if "ce" in train[0] else "loss"
        _series(
            ax_loss,
            [m["step"] for m in train],
            [m[key] for m in train],
            "train cross-entropy" if key == "ce" else "train loss",
            lw=1,
        )
    if evals:
        if all("ce" in m for m in evals):  # the evaluation's cross-entropy, comparable with the training one
            _series(ax_loss, [m["step"] for m in evals], [m["ce"] for m in evals], f"{split} cross-entropy")
        else:  # a run from before evaluations logged it
            _series(
                ax_loss, [m["step"] for m in evals], [m["loss"] for m in evals], f"{split} loss (with the regulariser)"
            )
        for key in sorted({k for m in evals for k in m if k.startswith("accuracy/")}):
            _series(ax_acc, [m["step"] for m in evals], [m.get(key) for m in evals], f"{split} {key.split('/', 1)[1]}")
    if train and "accuracy" in train[0]:
        ax_acc.plot(
            [m["step"] for m in train], [m["accuracy"] for m in train], lw=1, alpha=0.5, label="train (one batch)"
        )
    ax_loss.set_yscale("log")
    ax_loss.set_ylabel("loss")
    ax_acc.set_ylabel("accuracy")
    ax_acc.set_ylim(0, 1)
    if has_reg:
        _series(
            axes[1],
            [m["step"] for m in train],
            [m["l1"] for m in train],
            "L1 of the conv kernels",
            lw=1,
            color="tab:purple",
        )
        axes[1].set_ylabel("regulariser (unweighted sum |w|)")
        axes[1].legend(loc="upper right", fontsize=8)
    if train and "learning_rate" in train[0]:
        lr = ax_loss.twinx()
        lr.plot([m["step"] for m in train], [m["learning_rate"] for m in train], "k:", lw=1, label="learning rate")
        lr.set_ylabel("learning rate (dotted)")
        lr.set_yscale("log")
        lr.legend(loc="lower left", fontsize=8)
    steps = [m["step"] for m in train + evals]
    lo, hi = (min(steps), max(steps)) if steps else (0, 1)
    for ax in axes:
        ax.set_xlabel("step")
        ax.set_xlim(lo - max(1, 0.02 * (hi - lo)), hi + max(1, 0.02 * (hi - lo)))  # a lone point stays in view
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.grid(alpha=0.3)
    ax_loss.legend(loc="upper right", fontsize=8)
    ax_acc.legend(loc="lower right", fontsize=8)
    fig.suptitle(Path(title).name if "/" in title else title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
