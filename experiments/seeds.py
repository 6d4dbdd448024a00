"""Train the same experiment with several seeds and report the mean and standard deviation.

    python -m experiments.seeds --seeds 0,1,2 --workdir runs/msr-restcn -- --data data/msr3d --stream x --frames 80
    python -m experiments.seeds --seeds 0-4 --workdir runs/synth -- --recipe thesis

Everything after ``--`` is passed to ``python -m experiments.train`` (see its --help), once per
seed, with ``--seed K --workdir WORKDIR/seedK`` added; each run resumes like a single run, so an
interrupted command picks up where it stopped. Writes WORKDIR/seeds.json (every run's results and
the summary) and WORKDIR/seeds.md (the table), and prints the table: test top-1, top-5 and mean
per-class accuracy of the final checkpoint, and top-1 of the best-validation checkpoint, as mean +- std
(sample standard deviation over the seeds).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from experiments import cli
from jaxgest.errors import UserError
from jaxgest.evaluation import metrics

# (column, how to read it from a run's results.json)
COLUMNS = {
    "test top-1": lambda r: r.get("test_accuracy"),
    "test top-5": lambda r: (r.get("test_metrics") or {}).get("top5"),
    "test mean-class": lambda r: (r.get("test_metrics") or {}).get("mean_class"),
    "best-val test top-1": lambda r: (r.get("best_val") or {}).get("test_accuracy"),
}


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' or '0-4' (or a mix: '0-2,7') as a list of distinct seeds in order."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            a, _, b = part.strip().partition("-")
            seeds += list(range(int(a), int(b) + 1)) if b else [int(a)]
    except ValueError:
        raise UserError(f"--seeds: expected seeds like 0,1,2 or 0-4, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise UserError(f"--seeds: expected distinct non-negative seeds, got {text!r}")
    return seeds


def summarize(results: dict[int, dict]) -> dict[str, dict[str, float | int]]:
    out = {}
    for name, get in COLUMNS.items():
        values = [get(r) for r in results.values()]
        values = [v for v in values if v is not None]
        if values:
            mean, std = metrics.mean_std(values)
            out[name] = {"mean": mean, "std": std, "n": len(values)}
    return out


def table(summary: dict, results: dict[int, dict]) -> str:
    cols = list(summary)
    lines = ["| seed | " + " | ".join(cols) + " |", "| --- |" + " --- |" * len(cols)]
    for seed, r in results.items():
        cells = [COLUMNS[c](r) for c in cols]
        lines.append(f"| {seed} | " + " | ".join("" if v is None else f"{v:.4f}" for v in cells) + " |")
    lines.append(
        "| mean +- std | " + " | ".join(f"{summary[c]['mean']:.4f} +- {summary[c]['std']:.4f}" for c in cols) + " |"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    argv = list(sys.argv[1:] if argv is None else argv)
    train_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = cli.parser("experiments.seeds", __doc__)
    p.add_argument("--seeds", default="0,1,2", help="seeds to train, e.g. 0,1,2 or 0-4 (default: %(default)s)")
    p.add_argument("--workdir", required=True, help="directory of the runs (WORKDIR/seedK) and the summary")
    args = p.parse_args(own)
    try:
        seeds = parse_seeds(args.seeds)
        for flag in ("--seed", "--workdir"):
            if any(a == flag or a.startswith(flag + "=") for a in train_args):
                raise UserError(f"{flag} after '--' is set per seed by experiments.seeds; leave it out")
    except UserError as e:
        sys.exit(f"error: {e}")
    from experiments import train  # after parsing: --help stays fast

    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    results: dict[int, dict] = {}
    for n, seed in enumerate(seeds, 1):
        print(f"seed {seed} ({n}/{len(seeds)}) -> {workdir / f'seed{seed}'}", file=sys.stderr)
        results[seed] = train.main([*train_args, "--seed", str(seed), "--workdir", str(workdir / f"seed{seed}")])
        results[seed].pop("wall_s", None)
    summary = summarize(results)
    text = table(summary, results)
    (workdir / "seeds.json").write_text(
        json.dumps(
            {
                "seeds": seeds,
                "train_args": train_args,
                "summary": summary,
                "runs": {str(k): v for k, v in results.items()},
            },
            indent=1,
        )
    )
    (workdir / "seeds.md").write_text(text + "\n")
    print(text)
    return {"seeds": seeds, "summary": summary}


if __name__ == "__main__":
    cli.entry(main)
