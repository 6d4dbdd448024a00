"""The thesis's hallucination claim on the synthetic cross-view split, at equal training budget.

    python -m experiments.hallucination_study --workdir runs/hal_study                    # S=1200, F=600
    python -m experiments.hallucination_study --workdir runs/hal_study_quick --steps 60 --finetune 30 --batch_size 32
    python -m experiments.hallucination_study --align_3d --seed 1 --skip hal-onestage,sweep   # the staged rows only

Trains on two camera yaws (xview_train) and tests on the third (xview_test):

    restcn-2d             B on x2d, S steps                          (stage 1; the 2D baseline)
    restcn-3d             B on x3d, S steps                          (stage 1; the teacher, the upper reference)
    hal-staged            --init_2d restcn-2d --init_3d restcn-3d, F fine-tune steps, 3D frozen (2D-only inference)
    restcn-2d-flat        B on x2d_flat (x2d with a zero depth: x3d's shape), S steps   (stage 1; the control's teacher)
    hal-staged-2dteacher  hal-staged with restcn-2d-flat as the teacher: the same six-term training, parameters and
                          budget with no 3D information (the control that tells the 3D teacher's share)
    restcn-2d-long        B on x2d, S + F steps                      (the 2D baseline at the hallucination's budget)
    hal-onestage          all three streams from scratch, S + F steps, six-term loss (2D-only inference)
    sweep                 hal-staged's F steps for every --grid setting in one vmapped program; its best setting

B is the --backbone (Res-TCN or ST-GCN++; the row names keep "restcn"). The claim to check:
hal-staged (and the best sweep setting) beats restcn-2d-long and closes part of the gap to
restcn-3d, and beats hal-staged-2dteacher by what the 3D teacher itself adds. The sweep ranks by
test accuracy (the synthetic set has no validation split), so its best row is optimistic.
``--skip`` leaves rows out; they run in the order above. The two control rows read
``x2d_flat``, which the study adds to a copy of the dataset (WORKDIR/dataset: the 2D and 3D
streams, the samples and splits of --data, plus x2d_flat); every row then trains on that copy, so
that the stage-1 runs can initialise both hallucination nets (an init run must come from the same
dataset). Each run is an ordinary workdir under --workdir (resumable); the table goes to
WORKDIR/study.{json,md} and is printed.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from experiments import cli, configs
from experiments import sweep as sweep_cli
from experiments import train as train_cli
from jaxgest import argtypes
from jaxgest.devices import cpu
from jaxgest.errors import UserError

ROWS = (
    "restcn-2d",
    "restcn-3d",
    "hal-staged",
    "restcn-2d-flat",
    "hal-staged-2dteacher",
    "restcn-2d-long",
    "hal-onestage",
    "sweep",
)
CONTROL_ROWS = ("restcn-2d-flat", "hal-staged-2dteacher")
FLAT = "x2d_flat"  # the control's "3D" stream: x2d with a third coordinate of 0
DERIVED = "dataset"  # WORKDIR/dataset: the copy of --data with x2d_flat


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.hallucination_study", __doc__, show_defaults=True)
    p.add_argument(
        "--workdir",
        default="runs/hal_study",
        help="root directory: one run directory per row, plus study.json/study.md",
    )
    p.add_argument("--data", default="synthetic", help="a dataset with paired x2d/x3d streams and xview splits")
    p.add_argument(
        "--backbone",
        default="restcn",
        choices=("restcn", "stgcn"),
        help="network of every row: the stage-1 runs' --model and the hallucination nets' --backbone",
    )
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
    p.add_argument(
        "--summarize",
        nargs="+",
        default=None,
        metavar="WORKDIR",
        help="train nothing: the table over these study workdirs (one a seed): each row's test accuracy per "
        "seed, mean +- sd, the palm pair (MoveUpward + MoveDownward) and the other classes, and exact McNemar "
        "tests of hal-staged against the control and the 2D baseline",
    )
    p.add_argument("--jsonl", default=None, metavar="FILE", help="with --summarize: append its numbers as JSON lines")
    args = p.parse_args(argv)
    if args.jsonl and not args.summarize:
        p.error("--jsonl: only with --summarize")
    if args.summarize:
        with cli.training_exits():  # a UserError as one line
            out = summarize(args.summarize)
        if args.jsonl:
            with open(args.jsonl, "a") as fh:
                fh.writelines(json.dumps(line) + "\n" for line in out["lines"])
        print(out["markdown"], end="")
        return out
    skip = {x for x in args.skip.split(",") if x}
    if skip - set(ROWS):
        p.error(f"--skip: unknown rows {sorted(skip - set(ROWS))}; choose from {', '.join(ROWS)}")
    if "hal-staged" not in skip and skip & {"restcn-2d", "restcn-3d"}:
        p.error("--skip: hal-staged starts from restcn-2d and restcn-3d; skip it too")
    if "hal-staged-2dteacher" not in skip and skip & {"restcn-2d", "restcn-2d-flat"}:
        p.error("--skip: hal-staged-2dteacher starts from restcn-2d and restcn-2d-flat; skip it too")
    cpu.configure()  # before JAX starts its backend: CPU speed settings that never change values
    root = Path(args.workdir)
    s, f = args.steps, args.finetune
    data = args.data
    if not set(CONTROL_ROWS) <= skip:
        with cli.training_exits():  # a UserError as one line
            if args.data == configs.SYNTHETIC:  # the set experiments.train builds by default
                from jaxgest.data import synthetic

                source = synthetic.ensure_dataset(progress=not args.no_progress)
            else:
                source = configs.resolve_data_path(argparse.Namespace(data=args.data))
            data = str(flat_2d_dataset(source, root / DERIVED))
    runs = run_flags(args, root, data)
    rows = {}
    for name, flags in runs.items():
        if name in skip:
            continue
        print(f"== {name}", flush=True)
        r = train_cli.main([*flags, "--workdir", str(root / name)])
        rows[name] = {"test_accuracy": r["test_accuracy"], "accuracies": r["accuracies"], "steps": r["steps"]}
    if "sweep" not in skip and "hal-staged" not in skip:
        print("== sweep", flush=True)
        grid = args.grid or ["a=1,5,10", "p=1,2"]
        sw = sweep_cli.main(
            [*runs["hal-staged"], *[x for g in grid for x in ("--grid", g)], "--workdir", str(root / "sweep")]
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
        "trained_on": data,
        "backbone": args.backbone,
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


def run_flags(args: argparse.Namespace, root: Path, data: str) -> dict[str, list[str]]:
    """Each row's experiments.train flags (without --workdir), in the order the rows run."""
    s, f, b = args.steps, args.finetune, args.backbone
    common = ["--recipe", "thesis", "--data", data, "--train_split", args.train_split, "--test_split", args.test_split]
    common += ["--batch_size", str(args.batch_size), "--seed", str(args.seed)]
    common += ["--no_progress"] if args.no_progress else []
    align = ["--align_3d"] if args.align_3d else []
    every = lambda n: ["--eval_every", str(max(1, n // 6)), "--log_every", str(max(1, n // 12))]  # noqa: E731
    stage1 = lambda stream, n: ["--model", b, "--stream", stream, "--steps", str(n), *every(n)]  # noqa: E731
    hal = lambda init_3d: [  # noqa: E731
        *("--model", "hallucination", "--backbone", b, "--init_2d", str(root / "restcn-2d")),
        *("--init_3d", str(root / init_3d), "--steps", str(f), *every(f)),
    ]
    return {
        "restcn-2d": [*stage1("x2d", s), *common],
        "restcn-3d": [*stage1("x3d", s), *align, *common],
        "hal-staged": [*hal("restcn-3d"), *align, *common],
        # the control: a 2D teacher of x3d's shape and parameters; no --align_3d (it would rotate the flat
        # skeleton out of its plane: the alignment is for 3D joints)
        "restcn-2d-flat": [*stage1(FLAT, s), *common],
        "hal-staged-2dteacher": [*hal("restcn-2d-flat"), "--stream", f"x2d,{FLAT}", *common],
        "restcn-2d-long": [*stage1("x2d", s + f), *common],
        "hal-onestage": [
            "--model",
            "hallucination",
            "--backbone",
            b,
            "--steps",
            str(s + f),
            *every(s + f),
            *align,
            *common,
        ],
    }


def flat_2d_dataset(src: str | Path, dst: str | Path, stream_2d: str = "x2d", stream_3d: str = "x3d") -> Path:
    """A copy of dataset ``src`` in ``dst``: its streams ``stream_2d`` and ``stream_3d``, its samples, splits,
    metadata and info, plus ``x2d_flat`` = ``stream_2d`` with a third coordinate of exactly 0.

    x2d_flat has ``stream_3d``'s per-frame shape (T, M, J, 3), so a net on it has the 3D net's parameters,
    and holds nothing that ``stream_2d`` does not: the 3D net's inputs and parameters with the 2D information
    only. Written shard by shard, manifest last; a ``dst`` already written from the same ``src`` is reused.
    """
    from jaxgest.data import reader, shards

    src, dst = Path(src), Path(dst)
    manifest = reader.read_manifest(src)
    streams = manifest["streams"]
    for name in (stream_2d, stream_3d):
        if name not in streams:
            raise UserError(f"{src / 'manifest.json'}: no stream {name!r} (streams: {', '.join(streams)})")
    shape_2d, shape_3d = streams[stream_2d]["shape"], streams[stream_3d]["shape"]
    if shape_2d[-1] != 2 or shape_3d[-1] != 3 or shape_2d[:-1] != shape_3d[:-1]:
        raise UserError(
            f"{src / 'manifest.json'}: streams {stream_2d} {shape_2d} and {stream_3d} {shape_3d} are not paired 2D "
            "and 3D points of the same bodies and joints"
        )
    fingerprint = {
        "source": "experiments.hallucination_study.flat_2d_dataset",
        "of": str(src.resolve()),
        "of_fingerprint": manifest.get("fingerprint"),
        "streams": [stream_2d, stream_3d, FLAT],
    }
    if (dst / "manifest.json").exists():
        if reader.read_manifest(dst).get("fingerprint") == fingerprint:
            return dst
        raise UserError(
            f"{dst}: holds another dataset than the copy of {src} with {FLAT}; delete it or use another --workdir"
        )
    dst.mkdir(parents=True, exist_ok=True)
    out_shards = []
    for shard in manifest["shards"]:
        with np.load(src / shard["file"]) as z:
            arrays = {k: z[k] for k in z.files if not k.startswith("stream/")}
            arrays.update({f"stream/{n}": z[f"stream/{n}"] for n in (stream_2d, stream_3d)})
        xy = arrays[f"stream/{stream_2d}"]
        arrays[f"stream/{FLAT}"] = np.concatenate([xy, np.zeros_like(xy[..., :1])], -1).astype(
            streams[stream_3d]["dtype"]
        )
        (dst / shard["file"]).parent.mkdir(parents=True, exist_ok=True)
        out_shards.append({**shard, "sha256": shards.atomic_write_npz(dst / shard["file"], arrays)})
    keep = {n: streams[n] for n in (stream_2d, stream_3d)}
    out = {
        **manifest,
        "name": f"{manifest['name']}+{FLAT}",
        "streams": {**keep, FLAT: {"shape": shape_3d, "dtype": streams[stream_3d]["dtype"]}},
        "shards": out_shards,
        "fingerprint": fingerprint,
    }
    shards.atomic_write_json(dst / "manifest.json", out)  # last: a copy without it is unfinished
    return dst


PALM_PAIR = ("MoveUpward", "MoveDownward")  # the synthetic set's depth-cue pair (docs/SYNTHETIC.md, generator v3)
HEADS = {"hal-staged": ("net2d", "hal"), "hal-staged-2dteacher": ("net2d", "hal")}  # streams alone, in the table
TESTS = (  # (a, b): exact McNemar of a against b on the same test samples
    ("hal-staged", "hal-staged-2dteacher"),
    ("hal-staged", "restcn-2d-long"),
    ("hal-staged-2dteacher", "restcn-2d-long"),
)


def mcnemar(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar p: the binomial(n, 1/2) probability of a split at least this uneven."""
    n, k = only_a + only_b, min(only_a, only_b)
    return 1.0 if n == 0 else min(1.0, 2 * sum(math.comb(n, i) for i in range(k + 1)) / 2**n)


def _read_row(run: Path) -> dict[str, Any] | None:
    """A finished run's test predictions: {head: (N,) correct}, ids, labels, classes, steps; None if unfinished."""
    if not (run / "predictions.npz").exists() or not (run / "results.json").exists():
        return None
    results = json.loads((run / "results.json").read_text())
    with np.load(run / "predictions.npz") as z:
        ids, labels = z["ids"], z["labels"]
        heads = {k: z[k] == labels for k in results["accuracies"] if k in z.files}
    primary = "2d_only" if "2d_only" in heads else results["task"]
    classes = json.loads((run / "run.json").read_text())["classes"]
    return {"correct": heads, "primary": primary, "ids": ids, "labels": labels, "classes": classes, **results}


def _steps(name: str, have: dict[int, dict[str, Any]]) -> str:
    """A row's steps cell: "S+F" for a staged row whose seeds' stage-1 runs trained S steps."""
    r = next(iter(have.values()))
    stage1 = r.get("stage1_steps")
    return f"{stage1}+{r['steps']}" if stage1 else str(r["steps"])


def summarize(workdirs: list[str]) -> dict[str, Any]:
    """The study's table over several seeds' workdirs (see --summarize); rows missing in a workdir are left out."""
    seeds = {}
    for w in workdirs:
        study = json.loads((Path(w) / "study.json").read_text()) if (Path(w) / "study.json").exists() else {}
        runs = {name: r for name in ROWS if (r := _read_row(Path(w) / name)) is not None}
        for name in HEADS:  # the staged rows' stage-1 budget (their --init_2d run's steps)
            if name in runs and "restcn-2d" in runs:
                runs[name]["stage1_steps"] = runs["restcn-2d"]["steps"]
        if not runs:
            raise UserError(f"--summarize {w}: no finished row of the study ({', '.join(ROWS[:-1])})")
        seed = study.get(
            "seed", json.loads((Path(w) / next(iter(runs)) / "run.json").read_text())["train_config"]["seed"]
        )
        if seed in seeds:
            raise UserError(f"--summarize {w}: seed {seed} twice")
        seeds[seed] = runs
    order = sorted(seeds)
    lines, md = [], []
    head = (
        "| run | steps | " + " | ".join(f"seed {s}" for s in order) + " | mean +- sd | palm pair, mean | other, mean |"
    )
    md += [head, "|" + "---|" * (len(order) + 5)]
    for name in ROWS:
        for stream in (None, *HEADS.get(name, ())):
            have = {s: seeds[s][name] for s in order if name in seeds[s]}
            if not have:
                continue
            cells, accs, palm, other = [], [], [], []
            for s in order:
                if s not in have:
                    cells.append("")
                    continue
                r = have[s]
                ok = r["correct"][stream or r["primary"]]
                pair = np.isin(r["labels"], [r["classes"].index(c) for c in PALM_PAIR if c in r["classes"]])
                acc = float(ok.mean())
                cells.append(f"{acc:.3f}")
                accs.append(acc)
                palm.append(float(ok[pair].mean()) if pair.any() else float("nan"))
                other.append(float(ok[~pair].mean()))
                lines.append(
                    {
                        "benchmark": "hal_control",
                        "seed": s,
                        "row": name,
                        "head": stream or r["primary"],
                        "steps": r["steps"],
                        "test_accuracy": acc,
                        "palm_pair": palm[-1],
                        "other": other[-1],
                        "test_samples": int(len(ok)),
                    }
                )
            sd = f" +- {np.std(accs, ddof=1):.3f}" if len(accs) > 1 else ""
            label = name if stream is None else f"&nbsp;&nbsp; {name}: its {stream} stream alone"
            steps = _steps(name, have)
            md.append(
                f"| {label} | {steps} | {' | '.join(cells)} | {np.mean(accs):.3f}{sd} "
                f"| {np.nanmean(palm):.3f} | {np.mean(other):.3f} |"
            )
    md.append("")
    for a, b in TESTS:
        parts, pooled = [], [0, 0]
        for s in order:
            if a not in seeds[s] or b not in seeds[s]:
                continue
            ra, rb = seeds[s][a], seeds[s][b]
            if ra["ids"].tolist() != rb["ids"].tolist():
                raise UserError(f"--summarize: seed {s}: {a} and {b} were tested on different samples")
            ca, cb = ra["correct"][ra["primary"]], rb["correct"][rb["primary"]]
            only_a, only_b = int((ca & ~cb).sum()), int((cb & ~ca).sum())
            pooled = [pooled[0] + only_a, pooled[1] + only_b]
            parts.append(f"seed {s} {only_a} vs {only_b} (p {mcnemar(only_a, only_b):.2g})")
            lines.append(
                {"benchmark": "hal_control_mcnemar", "seed": s, "a": a, "b": b, "only_a": only_a, "only_b": only_b}
                | {"p_exact": mcnemar(only_a, only_b)}
            )
        if parts:
            p_pooled = mcnemar(*pooled)
            md.append(
                f"- {a} vs {b}, samples only {a} / only {b} gets right: {'; '.join(parts)}; "
                f"pooled {pooled[0]} vs {pooled[1]} (p {p_pooled:.2g}; optimistic: the seeds share the test samples)"
            )
    return {"seeds": order, "lines": lines, "markdown": "\n".join(md) + "\n"}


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
