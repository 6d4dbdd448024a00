"""Several input modalities in one command: one run per modality, then their score fusion.

    python -m experiments.train --data data/msr3d --stream x --modality joint,bone,motion,bone_motion \\
        --workdir runs/msr-4s
    python -m experiments.evaluate --workdir runs/msr-4s            # every member evaluated, then fused
    python -m experiments.export --workdir runs/msr-4s --out deploy/msr-4s.onnx   # one model: members + fusion

``experiments.train --modality A,B,...`` trains each modality as an ordinary run in
``WORKDIR/<modality>/`` (every other flag the same; each resumes like a single run, so giving the
command again after an interruption picks up where it stopped), then fuses the members' test class
probabilities with ``--fusion_weights`` (default PYSKL's: joint 2, bone 2, motion 1, bone motion 1)
and writes ``WORKDIR/multistream.json`` (the members and weights), ``WORKDIR/results.json`` (the fused
test accuracy, top-5 and mean per-class, beside every member's) and ``WORKDIR/predictions.npz`` (the
fused scores of every test sample). A member's own results stay in its directory.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from experiments import fuse
from jaxgest.evaluation import metrics
from jaxgest.evaluation.fusion import (
    MODALITIES,
    PYSKL_WEIGHTS,
    RECORD,
    VERSION,
    MultiStreamError,
    is_multistream,
    read_record,
    summary,
)

__all__ = ["is_multistream", "read_record", "RECORD"]


def modality_flag(text: str) -> str:
    """The --modality flag's type: one modality or several, comma-separated (checked, returned as given)."""
    parse_modalities(text)
    return text


def parse_modalities(text: str) -> tuple[str, ...]:
    """'joint,bone' -> ('joint', 'bone'): known, distinct modalities."""
    import argparse

    names = tuple(s.strip() for s in text.split(","))
    bad = [s for s in names if s not in MODALITIES]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"expected one or more of {', '.join(MODALITIES)} separated by commas, got {text!r}"
        )
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a modality is named twice in {text!r}")
    return names


def fusion_weights(modalities: tuple[str, ...], text: str | None) -> list[float]:
    """--fusion_weights W1,W2,... (one finite, non-negative weight per modality, not all 0), else PYSKL's."""
    if text is None:
        return [PYSKL_WEIGHTS[m] for m in modalities]
    try:
        weights = [float(w) for w in text.split(",")]
    except ValueError:
        raise MultiStreamError(f"--fusion_weights: expected numbers separated by commas, got {text!r}") from None
    if len(weights) != len(modalities):
        raise MultiStreamError(
            f"--fusion_weights: {len(weights)} weights for {len(modalities)} modalities ({', '.join(modalities)})"
        )
    if not all(np.isfinite(w) and w >= 0 for w in weights) or not any(weights):
        raise MultiStreamError(f"--fusion_weights: weights must be finite, >= 0 and not all 0, got {text!r}")
    return weights


def member_argv(argv: list[str], modality: str, workdir: Path) -> list[str]:
    """The training command line of one member: ``argv`` without --modality / --workdir / --fusion_weights,
    plus its own."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
            continue
        if a in ("--modality", "--workdir", "--fusion_weights"):
            skip = True
            continue
        if a.startswith(("--modality=", "--workdir=", "--fusion_weights=")):
            continue
        out.append(a)
    return [*out, "--modality", modality, "--workdir", str(workdir / modality)]


def train_streams(
    argv: list[str], modalities: tuple[str, ...], weights_text: str | None, workdir: Path, train_main
) -> dict[str, Any]:
    """Train every member (``train_main(member argv)``), then fuse their test scores into ``workdir``."""
    weights = fusion_weights(modalities, weights_text)
    workdir.mkdir(parents=True, exist_ok=True)
    record = {
        "version": VERSION,
        "members": [{"modality": m, "weight": w} for m, w in zip(modalities, weights)],
        "command": ["python", "-m", "experiments.train", *argv],
    }
    path = workdir / RECORD
    if path.is_file():  # a resumed command: its members may not all have started yet
        old = read_record(workdir, members_trained=False)
        if [m["modality"] for m in old["members"]] != list(modalities):
            raise MultiStreamError(
                f"{path}: this workdir holds modalities {[m['modality'] for m in old['members']]}, "
                f"not {list(modalities)}: give another --workdir"
            )
    else:
        path.write_text(json.dumps(record, indent=1))
    results = {}
    for n, m in enumerate(modalities, 1):
        print(f"modality {m} ({n}/{len(modalities)}) -> {workdir / m}", file=sys.stderr)
        results[m] = train_main(member_argv(argv, m, workdir))
    path.write_text(json.dumps(record, indent=1))  # the weights of this command (members are the same)
    ids, labels, fused, out = _fused(modalities, [workdir / m for m in modalities], weights)
    out["weights"] = dict(zip(modalities, weights))
    out["test_accuracy"], out["test_samples"] = out["accuracy"], out["samples"]
    out["steps"] = {m: r.get("steps") for m, r in results.items()}
    np.savez(
        workdir / "predictions.npz",
        ids=ids,
        labels=labels,
        scores=fused.astype(np.float32),
        predicted=np.argmax(fused, 1),
    )
    (workdir / "results.json").write_text(json.dumps(out, indent=1))
    return out


def _fused(names, dirs: list[Path], weights: list[float]) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """(ids, labels, fused scores, summary) of the members' predictions.npz in ``dirs``, aligned by sample id
    (experiments.fuse.aligned: the same samples, labels and classes, or an error naming the member)."""
    ids, labels, scores = fuse.aligned(dirs)
    fused = metrics.fuse(scores, weights)
    return ids, labels, fused, summary(labels, fused, dict(zip(names, scores)))


def format_summary(out: dict[str, Any]) -> str:
    """The fused and member accuracies as a small table."""
    rows = [(m, r) for m, r in out["members"].items()] + [
        ("fused", {"top1": out["accuracy"], "top5": out["top5"], "mean_class": out["mean_class"]})
    ]
    width = max(len(m) for m, _ in rows)
    lines = [f"{'stream':<{width}}  weight  top1    top5    mean-class"]
    for m, r in rows:
        w = f"{out['weights'][m]:g}" if m in out["weights"] else ""
        lines.append(f"{m:<{width}}  {w:<6}  {r['top1']:.4f}  {r['top5']:.4f}  {r['mean_class']:.4f}")
    lines.append(f"({out['samples']} test samples)")
    return "\n".join(lines)


def evaluate_streams(
    workdir: Path, data_path: str | None, split: str | None, batch_size: int, test_clips: int | None, evaluate_run
) -> dict[str, Any]:
    """Every member evaluated on ``split`` (``evaluate_run``, experiments.evaluate's), then their fusion, written
    to WORKDIR/eval-<split>/ (metrics.json, predictions.npz)."""
    rec = read_record(workdir)
    names = [m["modality"] for m in rec["members"]]
    weights = [float(m["weight"]) for m in rec["members"]]
    runs = [evaluate_run(workdir / m, data_path, split, batch_size, test_clips) for m in names]
    split = runs[0]["split"]
    ids, labels, fused, out = _fused(names, [workdir / m / f"eval-{split}" for m in names], weights)
    out.update(split=split, weights=dict(zip(names, weights)), workdir=str(workdir))
    out_dir = workdir / f"eval-{split}"
    out_dir.mkdir(exist_ok=True)
    (out_dir / "metrics.json").write_text(json.dumps(out, indent=1))
    np.savez(
        out_dir / "predictions.npz",
        ids=ids,
        labels=labels,
        scores=fused.astype(np.float32),
        predicted=np.argmax(fused, 1),
    )
    return out
