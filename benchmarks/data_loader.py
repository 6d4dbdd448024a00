"""Data loader speed next to the training step it feeds; prints one JSON line.

    python -m benchmarks.data_loader                                  # Res-TCN: x3d, T=300, batch 64, built-in set
    python -m benchmarks.data_loader --model lstm                     # openpose features, T=64
    python -m benchmarks.data_loader --model hallucination --data /data/ntu60
    python -m benchmarks.data_loader --step_samples_per_s 110         # no train-step run: compare with this rate

Measures in this process, with the code a training run uses (``jaxgest.data.pipeline.prepare_data``,
``jaxgest.data.pipeline.train_batches`` with random crops, through ``jaxgest.data.pipeline.Prefetch``):

- ``load_*``: opening the dataset (sha256 of every shard), reading the train and test splits,
  per-stream features, fitting and applying the normalisers: once per run.
- ``batch_*``: ``--steps`` training batches of ``--batch`` samples and ``--frames`` frames,
  consumed as fast as the loader makes them (``batch_samples_per_s``).

Then runs ``benchmarks.train_step`` for ``--model`` at the same batch in a separate process (JAX's
thread pool and this one would slow each other down) and reports ``ratio`` = batch_samples_per_s /
the step's samples/s, against docs/TARGETS.md's target of 20: a loader at 20x the step takes
at most 1/20 of the CPU from training. ``train_step`` times random inputs at the torch reference's
shapes (T=300, F=150 for Res-TCN, F=100 for the 2D stream, T=64 F=100 for the LSTM). The built-in
set has one body (x3d F=75, x2d F=50) and at most 128 frames, so at T=300 its batches are part
padding: give ``--data`` an NTU conversion (two bodies, up to 300 frames) for the real load.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from benchmarks import compare
from jaxgest import argtypes

# model -> (streams, frames): the shapes benchmarks.train_step times
MODEL_INPUTS = {"restcn": (("x3d",), 300), "hallucination": (("x2d", "x3d"), 300), "lstm": (("openpose",), 64)}
TARGET_RATIO = 20.0  # docs/TARGETS.md


def train_step_rate(model: str, batch: int, steps: int, timeout: float) -> dict:
    """``benchmarks.train_step``'s JSON line from its own process, or ``{"impl", "error"}``."""
    cmd = [
        sys.executable,
        "-m",
        "benchmarks.train_step",
        "--model",
        model,
        "--batch",
        str(batch),
        "--steps",
        str(steps),
        "--no_matmul",
    ]
    return compare.run_json("jax", cmd, timeout)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.data_loader",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--model", choices=sorted(MODEL_INPUTS), default="restcn", help="whose inputs and step (default %(default)s)"
    )
    p.add_argument("--data", default="synthetic", help="dataset directory, or 'synthetic' (the built-in set; default)")
    p.add_argument("--streams", default=None, help="comma-separated streams (default: the model's, e.g. x3d)")
    p.add_argument(
        "--frames", type=argtypes.positive_int, default=None, help="T (default: the model's benchmark shape, 300 or 64)"
    )
    p.add_argument("--train_split", default=None, help="default: xsub_train (or the dataset's first split)")
    p.add_argument(
        "--batch_size",
        "--batch",
        dest="batch",
        type=argtypes.positive_int,
        default=64,
        help="batch size (default %(default)s)",
    )
    p.add_argument(
        "--steps", type=argtypes.positive_int, default=300, help="training batches timed (default %(default)s)"
    )
    p.add_argument(
        "--warmup", type=argtypes.nonnegative_int, default=10, help="batches before timing (default %(default)s)"
    )
    p.add_argument(
        "--step_samples_per_s",
        type=argtypes.positive_float,
        default=None,
        help="the train step's rate; skips running benchmarks.train_step",
    )
    p.add_argument(
        "--step_steps",
        type=argtypes.positive_int,
        default=8,
        help="steps of the benchmarks.train_step run (default %(default)s)",
    )
    p.add_argument(
        "--timeout",
        type=argtypes.positive_float,
        default=900.0,
        help="seconds for the train-step run (default %(default)s)",
    )
    args = p.parse_args(argv)

    from jaxgest.data import pipeline as data_lib
    from jaxgest.data import reader

    streams, frames = MODEL_INPUTS[args.model]
    streams = tuple(args.streams.split(",")) if args.streams else streams
    frames = args.frames or frames
    if args.data == "synthetic":
        from jaxgest.data import synthetic

        path = synthetic.ensure_dataset(progress=False)
    else:
        path = Path(args.data)
    splits = reader.open_dataset(path, verify=False).splits
    train_split = args.train_split or ("xsub_train" if "xsub_train" in splits else next(iter(splits)))
    test_split = train_split.replace("_train", "_test")
    test_split = test_split if test_split in splits else train_split
    cfg = data_lib.DataConfig(path=str(path), streams=streams, train_split=train_split, test_split=test_split)

    t0 = time.perf_counter()
    prepared = data_lib.prepare_data(cfg)
    load_s = time.perf_counter() - t0
    loaded = len(prepared.train_labels) + len(prepared.test_labels)
    load_bytes = sum(r.values.nbytes for part in (prepared.train, prepared.test) for r in part.values())

    batches = data_lib.Prefetch(
        data_lib.train_batches(
            prepared.train,
            prepared.train_labels,
            batch_size=args.batch,
            frames=frames,
            seed=0,
            num_steps=args.warmup + args.steps,
            crop="random",
        )
    )
    for _ in range(args.warmup):
        next(batches)
    t0, cpu0 = time.perf_counter(), time.process_time()
    for _ in range(args.steps):
        batch = next(batches)
    batch_s, batch_cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    batches.close()
    batch_rate = args.steps * args.batch / batch_s

    if args.step_samples_per_s is not None:
        step = {"samples_per_s": args.step_samples_per_s, "source": "--step_samples_per_s"}
    else:
        step = train_step_rate(args.model, args.batch, args.step_steps, args.timeout)
    step_rate = step.get("samples_per_s")
    out = {
        "benchmark": "data_loader",
        "model": args.model,
        "data": str(path),
        "streams": list(streams),
        "train_split": train_split,
        "batch": args.batch,
        "frames": frames,
        "features": {s: int(batch[s].shape[-1]) for s in streams},
        "load_samples": loaded,
        "load_s": round(load_s, 3),
        "load_samples_per_s": loaded / load_s,
        "load_mb_per_s": load_bytes / 1e6 / load_s,
        "batch_steps": args.steps,
        "batch_samples_per_s": batch_rate,
        "batch_ms": 1e3 * batch_s / args.steps,
        "batch_cpu_ms": 1e3 * batch_cpu_s / args.steps,
        "step_samples_per_s": step_rate,
        "step_error": step.get("error"),
        "ratio": batch_rate / step_rate if step_rate else None,
        "target_ratio": TARGET_RATIO,
        "meets_ratio": batch_rate / step_rate >= TARGET_RATIO if step_rate else None,
        "cores": len(os.sched_getaffinity(0)),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
