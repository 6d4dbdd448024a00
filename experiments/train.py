"""Train a recogniser and evaluate it on every test sample.

    python -m experiments.train                                   # Res-TCN, 3D, synthetic xsub
    python -m experiments.train --stream x2d --train_split xview_train --test_split xview_test
    python -m experiments.train --data /data/ntu60 --frames 300 --steps 40000 --workdir runs/ntu_xsub
    python -m experiments.train --config runs/ntu_xsub --seed 1 --workdir runs/ntu_xsub_s1   # that run, seed 1

Re-running with the same --workdir resumes from its latest checkpoint (and may extend --steps).
--config takes every flag from a finished run's run.json (or from a JSON file {"flag": value});
the flags given on the command line replace the file's.
Writes WORKDIR/{run.json, metrics.jsonl, checkpoints/, results.json, predictions.npz}.
--modality joint,bone,motion,bone_motion trains one such run per modality in WORKDIR/<modality>/ and
writes their score fusion into WORKDIR (multistream.json, results.json, predictions.npz; experiments/multistream.py).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from experiments import cli, config_file, configs, multistream
from jaxgest.devices import cpu, distributed


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    p = cli.parser("experiments.train", __doc__)
    p.add_argument(
        "--workdir", default=None, help="run directory (default: runs/<model>-<stream>-<train split>-s<seed>)"
    )
    p.add_argument(
        "--fusion_weights",
        default=None,
        metavar="W,W,...",
        help="with several --modality: the score-fusion weight of each, in their order (default: joint 2, "
        "bone 2, motion 1, bone_motion 1, as PYSKL's 4-stream ensemble)",
    )
    configs.add_flags(p)
    distributed.add_flags(p)
    args = config_file.parse_args(p, argv)  # --config RUN_DIR|FILE: its flags, under the command line's
    modalities = multistream.parse_modalities(args.modality)
    if len(modalities) > 1:  # one run per modality, then their fusion (experiments/multistream.py)
        return _multistream(argv, args, modalities)
    if args.fusion_weights is not None:
        p.error("--fusion_weights: only with several --modality")
    from jaxgest.training import (
        loop as train,  # JAX and Flax load here, after the flags: --help and a flag error come at once
    )

    t0 = time.perf_counter()
    with cli.training_exits():  # error: ... (1); interrupted: ... (143 / 130, checkpoint kept)
        cpu.configure(host_devices=configs.host_devices(args))  # before JAX starts its backend: speed, never values
        distributed.initialize_from_args(args)  # a process group, when one is asked for (docs/DISTRIBUTED.md)
        exp = configs.build(args)
        task, data_cfg = exp.task, exp.data
        workdir = args.workdir or f"runs/{args.model}-{'+'.join(data_cfg.streams)}-{data_cfg.train_split}-s{args.seed}"
        config_file.check_workdir(args, workdir)
        results = train.train_and_evaluate(
            task,
            data_cfg,
            exp.train,
            workdir,
            init_params=exp.init_params,
            budget=exp.budget,
            progress=not args.no_progress,
        )
    results["wall_s"] = time.perf_counter() - t0
    print(json.dumps({k: results[k] for k in ("test_accuracy", "test_samples", "steps", "train_samples_per_s")}))
    head = (
        "" if task.primary == task.name else f" ({task.primary.replace('_', '-')} prediction)"
    )  # e.g. hallucination: 2D only
    print(
        f"{task.name} on {data_cfg.test_split} ({'+'.join(data_cfg.streams)}): test accuracy{head} "
        f"{results['test_accuracy']:.4f} over {results['test_samples']} samples, "
        f"{results['steps']} steps, {results['wall_s']:.0f} s -> {workdir}/results.json"
    )
    return results


def _multistream(argv: list[str], args, modalities: tuple[str, ...]) -> dict:
    """experiments.train --modality A,B,...: every member trained in WORKDIR/<modality>, then fused in WORKDIR."""
    t0 = time.perf_counter()
    streams_given = args.stream.replace(",", "+") if args.stream else "default"
    workdir = Path(args.workdir or f"runs/{args.model}-{streams_given}-{'+'.join(modalities)}-s{args.seed}")
    with cli.training_exits():
        results = multistream.train_streams(argv, modalities, args.fusion_weights, workdir, main)
    results["wall_s"] = time.perf_counter() - t0
    print(multistream.format_summary(results))
    print(
        f"fused {'+'.join(modalities)}: test accuracy {results['test_accuracy']:.4f} over {results['test_samples']} "
        f"samples, {results['wall_s']:.0f} s -> {workdir}/results.json"
    )
    return results


if __name__ == "__main__":
    cli.entry(main)
