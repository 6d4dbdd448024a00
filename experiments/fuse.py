"""Fuse the class scores of several runs on the same test split (multi-stream ensembles).

    python -m experiments.fuse runs/joint runs/bone runs/joint_motion runs/bone_motion --weights 2,2,1,1
    python -m experiments.fuse runs/joint runs/bone --json --out runs/fused.npz

Each RUN is a training work directory (its predictions.npz holds every test sample's id, label and
class probabilities, ``scores``). The fused score of a sample is the weighted sum of the runs'
probabilities (PYSKL's four-stream ensemble uses 2:2:1:1 for joint, bone, joint motion, bone motion).
Prints top-1, top-5 and mean per-class accuracy of every run and of the fusion. The runs must cover
the same test samples with the same labels and classes (their order may differ).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from experiments import cli
from jaxgest.errors import UserError
from jaxgest.evaluation import metrics


class RunScoresError(UserError):
    """A run directory without usable test scores."""


def load_scores(workdir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str] | None]:
    """(ids, labels, scores (N, C), classes) of a run's predictions.npz."""
    path = Path(workdir) / "predictions.npz"
    if not path.is_file():
        raise RunScoresError(f"{path}: no predictions (is {workdir} a finished training run?)")
    try:
        with np.load(path, allow_pickle=False) as z:
            if "scores" not in z.files:
                raise RunScoresError(
                    f"{path}: no class scores (written by a jaxgest before scores were kept; "
                    "evaluate the run again with python -m experiments.evaluate)"
                )
            ids, labels, scores = z["ids"].astype(str), z["labels"].astype(np.int64), z["scores"].astype(np.float64)
    except (OSError, ValueError, KeyError) as e:
        raise RunScoresError(f"{path}: unreadable ({e})") from e
    if scores.ndim != 2 or len(scores) != len(ids) or len(labels) != len(ids):
        raise RunScoresError(f"{path}: scores {scores.shape} do not match {len(ids)} samples")
    classes = None
    run_json = Path(workdir) / "run.json"
    if run_json.is_file():
        try:
            classes = json.loads(run_json.read_text()).get("classes")
        except ValueError:
            classes = None
    return ids, labels, scores, classes


def aligned(runs: list[Path]) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Every run's scores in the first run's sample order; refuses runs of other samples, labels or classes."""
    ids0, labels0, scores0, classes0 = load_scores(runs[0])
    order0 = {i: k for k, i in enumerate(ids0)}
    out = [scores0]
    for run in runs[1:]:
        ids, labels, scores, classes = load_scores(run)
        if set(ids) != set(ids0) or len(ids) != len(ids0):
            raise metrics.FusionError(
                f"{run}: scores for other test samples than {runs[0]} ({len(ids)} vs {len(ids0)}); "
                "fuse runs evaluated on the same split"
            )
        if classes0 is not None and classes is not None and classes != classes0:
            raise metrics.FusionError(f"{run}: classes differ from {runs[0]}'s")
        if scores.shape[1] != scores0.shape[1]:
            raise metrics.FusionError(f"{run}: {scores.shape[1]} classes, {runs[0]} has {scores0.shape[1]}")
        perm = np.array([order0[i] for i in ids])
        back = np.empty_like(perm)
        back[perm] = np.arange(len(perm))
        if not np.array_equal(labels[back], labels0):
            raise metrics.FusionError(f"{run}: labels of the same samples differ from {runs[0]}'s")
        out.append(scores[back])
    return ids0, labels0, out


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.fuse", __doc__)
    p.add_argument("runs", nargs="+", type=Path, metavar="RUN", help="training work directories to fuse")
    p.add_argument("--weights", default=None, metavar="W1,W2,...", help="one weight per run (default: equal)")
    p.add_argument("--out", type=Path, default=None, metavar="FILE.npz", help="write the fused ids, labels and scores")
    p.add_argument("--json", action="store_true", help="one JSON line per run and for the fusion instead of a table")
    args = p.parse_args(argv)
    try:
        weights = None
        if args.weights is not None:
            try:
                weights = [float(w) for w in args.weights.split(",")]
            except ValueError:
                p.error(f"--weights: expected numbers separated by commas, got {args.weights!r}")
            if len(weights) != len(args.runs):
                p.error(f"--weights: {len(weights)} weights for {len(args.runs)} runs")
            if not all(np.isfinite(w) and w >= 0 for w in weights) or sum(weights) <= 0:
                p.error(f"--weights: finite weights >= 0, not all 0, expected; got {args.weights!r}")
        if args.out is not None and (args.out.is_dir() or args.out.suffix != ".npz"):
            p.error(f"--out {args.out}: expected a FILE.npz to write (np.savez would write {args.out}.npz beside it)")
        ids, labels, scores = aligned(args.runs)
        fused = metrics.fuse(scores, weights)
    except UserError as e:
        sys.exit(f"error: {e}")
    rows = [{"run": str(r), **metrics.classification_metrics(s, labels)} for r, s in zip(args.runs, scores)]
    result = {
        "run": "fused",
        "weights": weights or [1.0] * len(scores),
        "samples": int(len(labels)),
        **metrics.classification_metrics(fused, labels),
    }
    if args.json:
        for row in [*rows, result]:
            print(json.dumps(row))
    else:
        width = max(len(r["run"]) for r in [*rows, result])
        print(f"{'run':<{width}}  top1    top5    mean-class")
        for r in [*rows, result]:
            print(f"{r['run']:<{width}}  {r['top1']:.4f}  {r['top5']:.4f}  {r['mean_class']:.4f}")
        print(f"({result['samples']} test samples; weights {','.join(f'{w:g}' for w in result['weights'])})")
    if args.out is not None:
        np.savez(args.out, ids=ids, labels=labels, scores=fused.astype(np.float32))
    return result


if __name__ == "__main__":
    cli.entry(main)
