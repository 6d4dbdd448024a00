"""Train K loss-weight settings in one vmapped program, evaluate each, print the ranked table.

    python -m experiments.sweep --model hallucination --grid a=1,5,10 --grid p=1,2 \\
        --train_split xview_train --test_split xview_test --workdir runs/sweep_hal
    python -m experiments.sweep --model hallucination --init_2d runs/r2d --init_3d runs/r3d --grid a=1,5,10
    python -m experiments.sweep --model restcn --grid l1=0,1e-4,1e-3
    python -m experiments.sweep --model hallucination --setting a=5,p=2 --setting a=1,p=1      # list form

Several --grid flags make a cartesian product; --setting gives one setting each. The names are
the model's loss weights (hallucination: a b g d p e; Res-TCN: l1); the other weights keep the
values of --loss_weights / --l1. Every setting starts from the same initialisation and sees the
same batches. Writes WORKDIR/{sweep.json, metrics.jsonl, checkpoints/, results.json, results.md,
best/}; WORKDIR/best is an ordinary run directory (python -m experiments.evaluate --workdir WORKDIR/best).
"""

from __future__ import annotations

import json
import time

from experiments import cli, config_file, configs
from jaxgest.devices import cpu, distributed

CONV_BATCHING = ("unroll", "vmap")  # jaxgest.training.sweep.CONV_BATCHING, named here so --help needs no JAX


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.sweep", __doc__)
    p.add_argument("--workdir", default=None, help="sweep directory (default runs/sweep-<model>-<train split>-s<seed>)")
    p.add_argument(
        "--grid", action="append", default=[], metavar="NAME=V1,V2,...", help="one axis of a grid (repeatable)"
    )
    p.add_argument(
        "--setting",
        action="append",
        default=[],
        metavar="NAME=V,...",
        help="one setting (repeatable); instead of --grid",
    )
    p.add_argument("--no_export_best", action="store_true", help="do not write WORKDIR/best")
    p.add_argument(
        "--conv_batching",
        default=None,
        choices=CONV_BATCHING,
        help="how the K settings' convolutions run: unroll (K plain convs; default on CPU) or vmap (one grouped conv)",
    )
    configs.add_flags(p)
    distributed.add_flags(p)
    args = config_file.parse_args(p, argv)  # --config RUN_DIR|FILE: its flags, under the command line's
    if bool(args.grid) == bool(args.setting):
        p.error("give either --grid (one or more) or --setting (one or more)")
    from jaxgest.training import sweep  # JAX and Flax load here, after the flags: --help and a flag error come at once

    with cli.training_exits():  # error: ... (1); interrupted: ... (143 / 130, checkpoint kept)
        cpu.configure(host_devices=configs.host_devices(args))  # before JAX starts its backend: speed, never values
        distributed.initialize_from_args(args)  # a process group, when one is asked for (docs/DISTRIBUTED.md)
        settings = sweep.parse_grid(args.grid) if args.grid else [sweep.parse_setting(s) for s in args.setting]
        t0 = time.perf_counter()
        exp = configs.build(args)
        task, data_cfg = exp.task, exp.data
        workdir = args.workdir or f"runs/sweep-{args.model}-{data_cfg.train_split}-s{args.seed}"
        config_file.check_workdir(args, workdir)
        results = sweep.sweep_and_evaluate(
            task,
            data_cfg,
            exp.train,
            workdir,
            settings,
            init_params=exp.init_params,
            progress=not args.no_progress,
            export_best=not args.no_export_best,
            conv_batching=args.conv_batching,
        )
    results["wall_s"] = time.perf_counter() - t0
    print(sweep.results_markdown(results["rows"], results["primary"]), end="")
    best = results["best"]
    print(
        json.dumps(
            {
                "settings": results["settings"],
                "steps": results["steps"],
                "best_setting": best["setting"],
                "best_weights": best["weights"],
                "best_test_accuracy": best["test_accuracy"],
                "train_samples_per_s": results["train_samples_per_s"],
                "wall_s": results["wall_s"],
            }
        )
    )
    print(
        f"{len(settings)} settings of {task.name} on {data_cfg.test_split}, "
        f"{results['wall_s']:.0f} s -> {workdir}/results.{{json,md}}"
    )
    return results


if __name__ == "__main__":
    cli.entry(main)
