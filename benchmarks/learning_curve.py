"""Learning curves: the CLI defaults on a dataset subsampled to K training clips per class; JSON lines.

    python -m benchmarks.learning_curve --data data/msr3d --stream x --frames 80 --per_class 3,5,10,all \\
        --seeds 0,1,2 --models restcn,lstm --workdir runs/lc --out lc.jsonl -- --host_devices 1
    python -m benchmarks.learning_curve --data synthetic --per_class 3,5,10,20 --models restcn --workdir runs/lc
    python -m benchmarks.learning_curve --data data/msr3d --per_class 3,all --variants steps=500,steps=3000 ...
    python -m benchmarks.learning_curve --table lc.jsonl            # the markdown table of docs/RECIPES.md

For every model, size and seed it writes a dataset of K clips per class drawn (seeded by the run's
seed) from the training split, the test split whole (``WORKDIR/data/``, shards hard-linked or copied,
only the manifest's splits differ), and runs ``python -m experiments.train`` on it with nothing but
the data flags, ``--seed`` and what follows ``--``: the defaults (the budget rule, early stop, refit).
A ``--variants`` entry ``steps=N`` (or any ``flag=value,...`` joined by ``+``, e.g.
``steps=3000+lr=0.03``; ``standardize=`` a switch, ``augment=rotate;scale`` a list) adds a run with that
budget and ``--refit off --early_stop_patience 0``, to compare budgets on the carved validation. One
JSON line per run: dataset, model, per_class, seed, variant, train_clips, steps, batch_size, test and
validation accuracy, the refit's selection run, wall and CPU seconds, load. A run that finished (its
results.json) is read back, not trained again. Never tune on the test split: compare variants by
``val_accuracy`` (``select_val_accuracy`` for a refit default).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from jaxgest.data import reader


def subset_dataset(src: Path, out: Path, train_split: str, test_split: str, per_class: int | None, seed: int) -> Path:
    """``out``: ``src`` with ``train_split`` cut to ``per_class`` clips per class (None: all), drawn by ``seed``."""
    if (out / reader.MANIFEST).exists():
        return out
    ds = reader.open_dataset(src, verify=False)
    manifest = json.loads((src / reader.MANIFEST).read_text())
    idx = ds.split_indices(train_split)
    if per_class is not None:
        rng = np.random.default_rng((seed, 0x1C))
        keep = [rng.permutation(idx[ds.labels[idx] == c])[:per_class] for c in np.unique(ds.labels[idx])]
        idx = np.sort(np.concatenate(keep))
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for shard in manifest["shards"]:
        target = tmp / shard["file"]
        target.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.link(src / shard["file"], target)
        except OSError:
            shutil.copy2(src / shard["file"], target)
    manifest["splits"] = {train_split: [str(ds.ids[i]) for i in idx], test_split: manifest["splits"][test_split]}
    manifest.setdefault("info", {})["subset"] = {"source": str(src), "per_class": per_class, "seed": seed}
    (tmp / reader.MANIFEST).write_text(json.dumps(manifest, indent=1))
    tmp.rename(out)
    return out


def _variant_flags(variant: str) -> list[str]:
    if variant == "default":
        return []
    flags = ["--refit", "off", "--early_stop_patience", "0"]
    for item in variant.split("+"):
        name, _, value = item.partition("=")
        flags += [f"--{name}"] + ([value.replace(";", ",")] if value else [])  # flag= : a switch; ';' in a value: ','
    return flags


def _row(results: dict, run: dict) -> dict:
    """The JSON line of a finished run."""
    budget = json.loads((Path(run["workdir"]) / "run.json").read_text()).get("budget") or {}
    refit = results.get("refit") or {}
    sel = refit.get("selection_results") or {}
    return {
        **{k: v for k, v in run.items() if k != "workdir"},
        "workdir": run["workdir"],
        "train_clips": (refit.get("train_clips") or (budget.get("train_samples"))),
        "steps": results["steps"],
        "batch_size": budget.get("batch_size"),
        "budget": budget.get("why"),
        "test_accuracy": results["test_accuracy"],
        "val_accuracy": results.get("val_accuracy"),
        "best_val": results.get("best_val"),
        "early_stop": results.get("early_stop"),
        "refit": bool(refit),
        "selected_steps": refit.get("selected_steps"),
        "select_test_accuracy": sel.get("test_accuracy"),
        "select_val_accuracy": sel.get("val_accuracy"),
        "validation_clips": refit.get("validation_clips") or (results.get("validation") or {}).get("samples"),
    }


def run_one(args: argparse.Namespace, data_dir: Path, run: dict, extra: list[str]) -> dict:
    workdir = Path(run["workdir"])
    results_path = workdir / "results.json"
    timing = {}
    if not results_path.exists():
        cmd = [
            sys.executable,
            "-m",
            "experiments.train",
            "--data",
            str(data_dir),
            "--model",
            run["model"],
            "--seed",
            str(run["seed"]),
            "--workdir",
            str(workdir),
            "--no_progress",
            *args.flags,
            *_variant_flags(run["variant"]),
            *extra,
        ]
        workdir.parent.mkdir(parents=True, exist_ok=True)
        t0, c0 = time.perf_counter(), os.times()
        with open(workdir.with_suffix(".log"), "w") as log:
            done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT)
        c1 = os.times()
        if done.returncode != 0:
            return {**run, "error": f"exit {done.returncode}, see {workdir.with_suffix('.log')}"}
        timing = {
            "wall_s": round(time.perf_counter() - t0, 1),
            "cpu_s": round(c1.children_user - c0.children_user + c1.children_system - c0.children_system, 1),
            "load": os.getloadavg()[0],
        }
    return {**_row(json.loads(results_path.read_text()), run), **timing}


def table(rows: list[dict]) -> str:
    """Markdown: test accuracy mean +- std over seeds per (dataset, model, variant) and size."""
    rows = list({r.get("workdir", i): r for i, r in enumerate(rows)}.values())  # a run read back again counts once
    groups: dict[tuple, dict] = {}
    for r in rows:
        if "error" in r:
            continue
        groups.setdefault((r["dataset"], r["model"], r["variant"]), {}).setdefault(r["per_class"], []).append(r)
    sizes = sorted(
        {r["per_class"] for r in rows if "error" not in r}, key=lambda k: (k == "all", k if k != "all" else 0)
    )
    head = "| dataset | model | run | " + " | ".join(f"{k} / class" if k != "all" else "all" for k in sizes) + " |"
    out = [head, "|" + " --- |" * (3 + len(sizes))]

    def cell(rs: list[dict], key: str) -> str:
        vals = [r[key] for r in rs if r.get(key) is not None]
        if not vals:
            return "-"
        clips = statistics.mean(r["train_clips"] for r in rs if r.get("train_clips"))
        sd = f" ± {statistics.stdev(vals):.3f}" if len(vals) > 1 else ""
        return f"{statistics.mean(vals):.3f}{sd} ({len(vals)}, {clips:.0f} clips)"

    for (dataset, model, variant), by in sorted(groups.items()):
        out.append(
            f"| {dataset} | {model} | {variant}, test | "
            + " | ".join(cell(by.get(k, []), "test_accuracy") for k in sizes)
            + " |"
        )
        key = "select_val_accuracy" if variant == "default" else "val_accuracy"
        out.append(
            f"| {dataset} | {model} | {variant}, validation | "
            + " | ".join(cell(by.get(k, []), key) for k in sizes)
            + " |"
        )
        if variant == "default":
            out.append(
                f"| {dataset} | {model} | default without refit (its selection run), test | "
                + " | ".join(cell(by.get(k, []), "select_test_accuracy") for k in sizes)
                + " |"
            )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(
        prog="benchmarks.learning_curve", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--data", default="synthetic", help="'synthetic' (built-in) or a dataset directory (default: %(default)s)"
    )
    p.add_argument("--name", default=None, help="the dataset's name in the lines (default: the directory's)")
    p.add_argument("--train_split", default=None, help="default: xsub_train for synthetic, else train")
    p.add_argument("--test_split", default=None, help="default: xsub_test for synthetic, else test")
    p.add_argument("--stream", default=None, help="passed to experiments.train")
    p.add_argument("--frames", default=None, help="passed to experiments.train")
    p.add_argument("--per_class", default="3,5,10,20,all", help="sizes: clips per class, or all (default: %(default)s)")
    p.add_argument("--seeds", default="0,1,2", help="(default: %(default)s)")
    p.add_argument("--models", default="restcn,lstm", help="(default: %(default)s)")
    p.add_argument(
        "--variants",
        default="default",
        help="comma-separated: default, or flag=value[+flag=value] runs without refit and early stop "
        "(default: %(default)s)",
    )
    p.add_argument("--workdir", default="runs/learning_curve", help="runs and subsets go here (default: %(default)s)")
    p.add_argument("--out", default=None, help="append the JSON lines to this file too (default: stdout only)")
    p.add_argument("--table", default=None, metavar="JSONL", help="print the markdown table of these lines and exit")
    args = p.parse_args(argv)
    if args.table:
        print(table([json.loads(line) for line in Path(args.table).read_text().splitlines() if line.strip()]))
        return
    if args.data == "synthetic":
        from jaxgest.data import synthetic

        src, name = Path(synthetic.ensure_dataset(progress=False)), args.name or "synthetic"
    else:
        src, name = Path(args.data), args.name or Path(args.data).name
    train_split = args.train_split or ("xsub_train" if args.data == "synthetic" else "train")
    test_split = args.test_split or ("xsub_test" if args.data == "synthetic" else "test")
    args.flags = ["--train_split", train_split, "--test_split", test_split]
    args.flags += ["--stream", args.stream] if args.stream else []
    args.flags += ["--frames", args.frames] if args.frames else []
    root = Path(args.workdir)
    for model in args.models.split(","):
        for k in args.per_class.split(","):
            for variant in args.variants.split(","):
                for seed in (int(s) for s in args.seeds.split(",")):
                    per_class = None if k == "all" else int(k)
                    sub = subset_dataset(
                        src,
                        root / "data" / f"{name}-k{k}-s{seed if per_class else 0}",
                        train_split,
                        test_split,
                        per_class,
                        seed,
                    )
                    tag = variant.replace("=", "").replace("+", "_")
                    run = {
                        "dataset": name,
                        "model": model,
                        "per_class": k if k == "all" else int(k),
                        "seed": seed,
                        "variant": variant,
                        "workdir": str(root / name / model / f"k{k}-{tag}-s{seed}"),
                    }
                    line = json.dumps(run_one(args, sub, run, extra))
                    print(line, flush=True)
                    if args.out:
                        with open(args.out, "a") as f:
                            f.write(line + "\n")


if __name__ == "__main__":
    main()
