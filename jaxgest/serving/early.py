"""Early detection: accuracy as a function of the fraction of each test sequence observed so far.

For a fraction f every test sequence of length L is cut to its first ceil(f * L) frames
(at least one) and each run's model classifies that prefix with every prediction head it
has. For the LSTM this is exactly the streaming recogniser's answer after ceil(f * L)
frames (its carry only ever saw those frames; ``last`` is the per-frame prediction at the
newest frame, ``majority`` the vote over the frames seen, ``frame`` the per-frame accuracy
over them); Res-TCN classifies the observed prefix as a whole sequence. Used by
``python -m experiments.evaluate --workdir LSTM_RUN --early --compare RESTCN_RUN``, which
writes early.json and early.png.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest import models
from jaxgest.data import pipeline as data_lib
from jaxgest.data import reader
from jaxgest.devices import cpu
from jaxgest.errors import UserError
from jaxgest.runs import checkpoint
from jaxgest.training import loop as train
from jaxgest.training import steps
from jaxgest.training.config import eval_crop

FRACTIONS: tuple[float, ...] = tuple(round(0.1 * k, 1) for k in range(1, 11))


class EarlyDetectionError(UserError):
    """Runs that cannot be compared on one split (the message names them)."""


def observed_length(length: int, fraction: float) -> int:
    """Frames observed of a length-L sequence at ``fraction``: ceil(f * L), at least 1 (float-safe)."""
    return max(1, min(length, math.ceil(round(fraction * length, 6))))


def prefix(r: reader.Ragged, fraction: float) -> reader.Ragged:
    """Every sequence of ``r`` cut to its first ``observed_length`` frames."""
    if not 0.0 < fraction <= 1.0:
        raise UserError(f"fraction must be in (0, 1], got {fraction}")
    keep = np.asarray([observed_length(int(n), fraction) for n in r.lengths], np.int64)
    offsets = np.concatenate([[0], np.cumsum(keep)]).astype(np.int64)
    rows = (
        np.concatenate([np.arange(s, s + k) for s, k in zip(r.offsets[:-1], keep)])
        if len(keep)
        else np.zeros(0, np.int64)
    )
    return reader.Ragged(r.values[rows], offsets)


def early_curve(
    eval_step: Callable,
    state: steps.TrainState,
    streams: dict[str, reader.Ragged],
    labels: np.ndarray,
    weights: Any,
    *,
    batch_size: int,
    frames: int,
    fractions: Sequence[float] = FRACTIONS,
    crop: str = "start",
) -> dict[str, list[float]]:
    """{head: [accuracy at each fraction]} of one model (``train.evaluate`` on every prefix, cut by ``crop``)."""
    curve: dict[str, list[float]] = {}
    for f in fractions:
        cut = {s: prefix(r, f) for s, r in streams.items()}
        metrics, _ = train.evaluate(
            eval_step, state, cut, labels, weights, batch_size=batch_size, frames=frames, crop=crop
        )
        for k, v in metrics.items():
            if k.startswith("accuracy/"):
                curve.setdefault(k.split("/", 1)[1], []).append(v)
    return curve


def evaluate_runs(
    workdirs: Sequence[str | Path],
    *,
    data_path: str | None = None,
    split: str | None = None,
    fractions: Sequence[float] = FRACTIONS,
    batch_size: int = 64,
) -> dict[str, Any]:
    """The early-detection curves of trained runs on one split (default: the first run's data and test split)."""
    import jax

    records = [checkpoint.read_run(w) for w in workdirs]
    split = split or records[0]["data_config"]["test_split"]
    out: dict[str, Any] = {"split": split, "fractions": list(fractions), "runs": []}
    ids0 = None
    for workdir, record in zip(workdirs, records):
        path = data_path or record["data_config"]["path"]
        task = models.task_from_record(record)
        state = checkpoint.restore_state(task, workdir, record)
        ds = reader.open_dataset(path)
        streams, labels, idx = data_lib.load_split_normalized(
            checkpoint.data_config_of(record), ds, split, checkpoint.normalizers_of(record), task.streams
        )
        if ids0 is None:
            ids0, out["data"], out["samples"] = ds.ids[idx], str(path), int(len(labels))
        elif not np.array_equal(ds.ids[idx], ids0):
            raise EarlyDetectionError(f"{workdir}: split {split!r} of {path} holds other samples than {out['data']}'s")
        weights = jax.tree_util.tree_map(np.asarray, record["weights"])
        curve = early_curve(
            cpu.jit(steps.make_eval_step(task)),
            state,
            streams,
            labels,
            weights,
            batch_size=batch_size,
            frames=record["train_config"]["frames"],
            fractions=fractions,
            crop=eval_crop(checkpoint.train_config_of(record).crop),
        )
        out["runs"].append(
            {
                "workdir": str(workdir),
                "task": task.name,
                "streams": list(task.streams),
                "primary": task.primary,
                "frames": record["train_config"]["frames"],
                "accuracy": curve,
            }
        )
    return out


def _series(result: dict[str, Any]) -> list[tuple[str, list[float], bool]]:
    """(label, accuracies, is_primary) of every run's every head."""
    out = []
    for run in result["runs"]:
        name = f"{run['task']} ({'+'.join(run['streams'])})"
        for head, acc in run["accuracy"].items():
            out.append((name if head == run["task"] else f"{name} {head}", acc, head == run["primary"]))
    return out


def format_table(result: dict[str, Any]) -> str:
    """A Markdown table: one row per fraction, one column per run and head."""
    series = _series(result)
    lines = ["| observed | " + " | ".join(s[0] for s in series) + " |", "|---" * (len(series) + 1) + "|"]
    for i, f in enumerate(result["fractions"]):
        lines.append(f"| {f:.0%} | " + " | ".join(f"{s[1][i]:.3f}" for s in series) + " |")
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> None:
    """Accuracy vs observed fraction, one line per run and head (primary heads solid)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    xs = [100 * f for f in result["fractions"]]
    for label, acc, primary in _series(result):
        ax.plot(xs, acc, marker="o" if primary else ".", linestyle="-" if primary else "--", label=label)
    ax.set_xlabel("observed part of each sequence (%)")
    ax.set_ylabel("accuracy")
    ax.set_ylim(0, 1)
    ax.set_xlim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"early detection on {result['split']} ({result['samples']} samples)")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(result: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    """out_dir/early.json and out_dir/early.png."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "early.json").write_text(json.dumps(result, indent=1))
    plot(result, out_dir / "early.png")
    return out_dir / "early.json", out_dir / "early.png"
