"""Evaluate a trained run: accuracy on a split, confusion matrix, per-class accuracy, curves.

    python -m experiments.evaluate --workdir runs/restcn-x3d-xsub_train-s0
    python -m experiments.evaluate --workdir W --data /data/ntu60 --split xview_test
    python -m experiments.evaluate --workdir runs/lstm --early --compare runs/restcn-x2d
    python -m experiments.evaluate --workdir W --test_clips 5     # scores averaged over 5 windows per sample

Writes into WORKDIR/eval-<split>/: metrics.json (accuracy of every head, per-class accuracy),
confusion.png, and WORKDIR/training_curves.png from metrics.jsonl. With --early (and
--compare RUN ...) also early.json / early.png: accuracy vs observed fraction (jaxgest.serving.early).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from experiments import cli, multistream
from jaxgest import argtypes
from jaxgest.devices import cpu
from jaxgest.errors import UserError
from jaxgest.training.config import eval_crop


def _writable_dir(path: Path, flag: str) -> Path:
    """``path`` created if need be and writable, else a UserError naming ``flag`` (before anything is evaluated)."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UserError(
            f"{flag} {path}: cannot write the results there ({e.strerror}); give --out DIR (a writable directory)"
        ) from None
    return path


def evaluate_run(
    workdir: Path,
    data_path: str | None = None,
    split: str | None = None,
    batch_size: int = 64,
    test_clips: int | None = None,
    out: Path | None = None,
) -> dict:
    """Restore the run's latest checkpoint and evaluate it on every sample of ``split``.

    ``test_clips``: windows per sample whose class probabilities are averaged (``train.evaluate``;
    default: the run's own ``--test_clips``).
    """
    import jax  # JAX, Flax and matplotlib load here, not for --help

    from jaxgest import models
    from jaxgest.data import pipeline as data_lib
    from jaxgest.data import reader
    from jaxgest.runs import checkpoint
    from jaxgest.runs import plots as report
    from jaxgest.training import loop as train
    from jaxgest.training import steps

    record = checkpoint.read_run(workdir)
    data_cfg = checkpoint.data_config_of(record)
    data_path = data_path or data_cfg.path
    split = split or data_cfg.test_split
    out_dir = _writable_dir(out, "--out") if out is not None else _writable_dir(workdir / f"eval-{split}", "--workdir")
    task = models.task_from_record(record)
    state = checkpoint.restore_state(task, workdir, record)
    ds = reader.open_dataset(data_path)
    if ds.classes != record["classes"]:
        raise UserError(
            f"--data {data_path}: classes differ from the run's ({len(ds.classes)} vs {len(record['classes'])})"
        )
    streams, labels, idx = data_lib.load_split_normalized(
        data_cfg, ds, split, checkpoint.normalizers_of(record), task.streams
    )
    weights = jax.tree_util.tree_map(np.asarray, record["weights"])
    eval_step = cpu.jit(steps.make_eval_step(task))
    train_cfg = checkpoint.train_config_of(record)
    clips = train_cfg.test_clips if test_clips is None else test_clips
    metrics, preds = train.evaluate(
        eval_step,
        state,
        streams,
        labels,
        weights,
        batch_size=batch_size,
        frames=train_cfg.frames,
        progress=True,
        clips=clips,
        primary=task.primary,
        crop=eval_crop(train_cfg.crop),
    )
    cm = report.confusion_matrix(labels, preds[task.primary], len(ds.classes))
    result = {
        "workdir": str(workdir),
        "data": str(data_path),
        "split": split,
        "accuracy": metrics[f"accuracy/{task.primary}"],
        "samples": metrics["samples"],
        "test_clips": clips,  # > 1: each sample's scores averaged over that many windows (a protocol difference)
        "top5": metrics.get("top5"),
        "mean_class": metrics.get("mean_class"),
        "accuracies": train.accuracies(metrics),
        "loss": metrics["loss"],
        "cross_entropy": metrics.get("ce"),  # the loss without its regularisers and weights
        "per_class_accuracy": report.per_class_accuracy(cm, ds.classes),
        "confusion": cm.tolist(),
    }
    (out_dir / "metrics.json").write_text(json.dumps(result, indent=1))
    # every sample's scores, as in training's predictions.npz (a multi-stream run fuses its members' from here)
    np.savez(out_dir / "predictions.npz", ids=np.asarray(ds.ids)[idx], labels=labels, **preds)
    report.plot_confusion(
        cm, ds.classes, out_dir / "confusion.png", f"{task.name} on {split}: {result['accuracy']:.3f}"
    )
    if (workdir / "metrics.jsonl").exists():
        curves = (out_dir if out is not None else workdir) / "training_curves.png"
        report.plot_training_curves(report.read_metrics(workdir / "metrics.jsonl"), curves, str(workdir))
    result["out"] = str(out_dir)
    return result


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.evaluate", __doc__, show_defaults=True)
    p.add_argument("--workdir", required=True, help="a run directory written by experiments.train")
    p.add_argument("--data", default=None, help="dataset directory (default: the run's)")
    p.add_argument("--split", default=None, help="split to evaluate (default: the run's test split)")
    p.add_argument(
        "--batch_size",
        type=argtypes.positive_int,
        default=64,
        help="evaluation batch size (speed only; every sample is evaluated)",
    )
    p.add_argument(
        "--test_clips",
        type=argtypes.positive_int,
        default=None,
        metavar="N",
        help="average each sample's class probabilities over N uniformly placed windows of the run's frames "
        "(default: the run's --test_clips, 1 for most)",
    )
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="where to write metrics.json, confusion.png (and training_curves.png) (default: WORKDIR/eval-SPLIT)",
    )
    p.add_argument(
        "--early",
        action="store_true",
        help="also early detection: accuracy vs observed fraction of each sequence -> early.json, early.png",
    )
    p.add_argument(
        "--compare", nargs="*", default=[], help="with --early: more runs on the same curves (e.g. a Res-TCN run)"
    )
    args = p.parse_args(argv)
    cpu.configure()  # before JAX starts its backend: CPU speed settings that never change values
    workdir = Path(args.workdir)
    if multistream.is_multistream(workdir):  # several modalities trained by one command: each member, then the fusion
        with cli.training_exits():
            result = multistream.evaluate_streams(
                workdir, args.data, args.split, args.batch_size, args.test_clips, evaluate_run
            )
        print(multistream.format_summary(result))
        print(
            f"{result['split']}: fused accuracy {result['accuracy']:.4f} over {result['samples']} samples "
            f"-> {workdir / ('eval-' + result['split'])}/metrics.json"
        )
        return result
    try:
        result = evaluate_run(workdir, args.data, args.split, args.batch_size, args.test_clips, args.out)
        if args.early:
            from jaxgest.serving import early

            curves = early.evaluate_runs(
                [workdir, *args.compare], data_path=args.data, split=result["split"], batch_size=args.batch_size
            )
            paths = early.write_report(curves, Path(result["out"]))
            result["early"] = curves
            print(early.format_table(curves))
            print(f"wrote {paths[0]} and {paths[1]}")
    except UserError as e:
        sys.exit(f"error: {e}")
    clips = f", {result['test_clips']} clips averaged" if result["test_clips"] > 1 else ""
    print(f"{result['split']}: accuracy {result['accuracy']:.4f} over {result['samples']} samples{clips}")
    for name, acc in result["per_class_accuracy"].items():
        print(f"  {name:24s} {'-' if acc is None else f'{acc:.3f}'}")
    print(f"wrote {result['out']}/{{metrics.json,confusion.png}}")
    return result


if __name__ == "__main__":
    cli.entry(main)
