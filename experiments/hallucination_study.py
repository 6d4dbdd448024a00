"""The thesis's hallucination claim on the synthetic cross-view split, at equal training budget.

    python -m experiments.hallucination_study --workdir runs/hal_study                    # S=1200, F=600
    python -m experiments.hallucination_study --workdir runs/hal_study_quick --steps 60 --finetune 30 --batch_size 32
    python -m experiments.hallucination_study --align_3d --seed 1 --skip hal-onestage,sweep   # the four core rows only

Trains on two camera yaws (xview_train) and tests on the third (xview_test):

    restcn-2d        Res-TCN on x2d, S steps                      (stage 1; the 2D baseline)
    restcn-3d        Res-TCN on x3d, S steps                      (stage 1; the teacher, the upper reference)
    hal-staged       --init_2d restcn-2d --init_3d restcn-3d, F fine-tune steps, 3D frozen (2D-only inference)
    restcn-2d-long   Res-TCN on x2d, S + F steps                  (the 2D baseline at the hallucination's budget)
    hal-onestage     all three streams from scratch, S + F steps, six-term loss (2D-only inference)
    sweep            hal-staged's F steps for every --grid setting in one vmapped program; its best setting

The claim to check: hal-staged (and the best sweep setting) beats restcn-2d-long and closes part
of the gap to restcn-3d. The sweep ranks by test accuracy (the synthetic set has no validation
split), so its best row is optimistic. ``--skip`` leaves rows out (the staged comparison needs
restcn-2d, restcn-3d, hal-staged and restcn-2d-long; they run first, in that order). Each run is
an ordinary workdir under --workdir (resumable); the table goes to WORKDIR/study.{json,md} and is
printed.
"""

from __future__ import annotations

import json
from pathlib import Path

from experiments import cli
from experiments import sweep as sweep_cli
from experiments import train as train_cli
from jaxgest import argtypes
from jaxgest.devices import cpu

ROWS = ("restcn-2d", "restcn-3d", "hal-staged", "restcn-2d-long", "hal-onestage", "sweep")


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.hallucination_study", __doc__, show_defaults=True)
    p.add_argument(
        "--workdir",
        default="runs/hal_study",
        help="root directory: one run directory per row, plus study.json/study.md",
    )
    p.add_argument("--data", default="synthetic", help="a dataset with paired x2d/x3d streams and xview splits")
    p.add_argument("--train_split", default="xview_train", help="training split of every run")
    p.add_argument("--test_split", default="xview_test", help="test split of every run")
    p.add_argument("--steps", type=argtypes.positive_int, default=1200, help="S: stage-1 steps")
    p.add_argument("--finetune", type=argtypes.positive_int, default=600, help="F: hallucination fine-tune steps")
    p.add_argument("--batch_size", type=argtypes.positive_int, default=64, help="batch size of every run")
    p.add_argument("--seed", type=int, default=0, help="seed of every run (initialisation, batch order, dropout)")
    p.add_argument("--grid", action="append", default=None, help="sweep axes (default: a=1,5,10 and p=1,2)")
    p.add_argument("--no_progress", action="store_true", help="no progress bars (for logs)")
    p.add_argument("--skip", default="", metavar="ROW,...", help=f"rows to leave out, of: {', '.join(ROWS)}")
    p.add_argument(
        "--align_3d",
        action="store_true",
        help="view-align the 3D stream (experiments.train --align_3d) in every run that reads it",
    )
    args = p.parse_args(argv)
    skip = {x for x in args.skip.split(",") if x}
    if skip - set(ROWS):
        p.error(f"--skip: unknown rows {sorted(skip - set(ROWS))}; choose from {', '.join(ROWS)}")
    if "hal-staged" not in skip and skip & {"restcn-2d", "restcn-3d"}:
        p.error("--skip: hal-staged starts from restcn-2d and restcn-3d; skip it too")
    cpu.configure()  # before JAX starts its backend: CPU speed settings that never change values
    root = Path(args.workdir)
    s, f = args.steps, args.finetune
    common = [
        "--recipe",
        "thesis",
        "--data",
        args.data,
        "--train_split",
        args.train_split,
        "--test_split",
        args.test_split,
        "--batch_size",
        str(args.batch_size),
        "--seed",
        str(args.seed),
    ]
    common += ["--no_progress"] if args.no_progress else []
    align = ["--align_3d"] if args.align_3d else []
    every = lambda n: ["--eval_every", str(max(1, n // 6)), "--log_every", str(max(1, n // 12))]
    runs = {
        "restcn-2d": ["--model", "restcn", "--stream", "x2d", "--steps", str(s), *every(s)],
        "restcn-3d": ["--model", "restcn", "--stream", "x3d", "--steps", str(s), *every(s), *align],
        "hal-staged": [
            "--model",
            "hallucination",
            "--init_2d",
            str(root / "restcn-2d"),
            "--init_3d",
            str(root / "restcn-3d"),
            "--steps",
            str(f),
            *every(f),
            *align,
        ],
        "restcn-2d-long": ["--model", "restcn", "--stream", "x2d", "--steps", str(s + f), *every(s + f)],
        "hal-onestage": ["--model", "hallucination", "--steps", str(s + f), *every(s + f), *align],
    }
    rows = {}
    for name, flags in runs.items():
        if name in skip:
            continue
        print(f"== {name}", flush=True)
        r = train_cli.main([*flags, *common, "--workdir", str(root / name)])
        rows[name] = {"test_accuracy": r["test_accuracy"], "accuracies": r["accuracies"], "steps": r["steps"]}
    if "sweep" not in skip and "hal-staged" not in skip:
        print("== sweep", flush=True)
        grid = args.grid or ["a=1,5,10", "p=1,2"]
        sw = sweep_cli.main(
            [*runs["hal-staged"], *common, *[x for g in grid for x in ("--grid", g)], "--workdir", str(root / "sweep")]
        )
        rows["sweep-best"] = {
            "test_accuracy": sw["best"]["test_accuracy"],
            "accuracies": sw["best"]["accuracies"],
            "steps": sw["steps"],
            "weights": sw["best"]["weights"],
        }
    table = _markdown(rows, s, f)
    study = {
        "steps": s,
        "finetune": f,
        "batch_size": args.batch_size,
        "data": args.data,
        "train_split": args.train_split,
        "test_split": args.test_split,
        "seed": args.seed,
        "align_3d": args.align_3d,
        "skipped": sorted(skip),
        "rows": rows,
    }
    (root / "study.json").write_text(json.dumps(study, indent=1))
    (root / "study.md").write_text(table)
    print(table, end="")
    return study


def _markdown(rows: dict[str, dict], s: int, f: int) -> str:
    lines = [
        f"Synthetic cross-view, S={s} stage-1 steps, F={f} fine-tune steps. "
        "Test accuracy (2D-only inference for hallucination).",
        "",
        "| run | steps | test accuracy | net2d | hal | net3d | weights |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        acc = r["accuracies"]
        cell = lambda k: f"{acc[k]:.4f}" if k in acc else ""
        weights = ",".join(f"{k}={v:g}" for k, v in r.get("weights", {}).items())
        lines.append(
            f"| {name} | {r['steps']} | {r['test_accuracy']:.4f} "
            f"| {cell('net2d')} | {cell('hal')} | {cell('net3d')} | {weights} |"
        )
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    cli.entry(main)
