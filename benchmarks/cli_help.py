"""How long every CLI's ``--help`` takes in a fresh process; prints one JSON line per command.

    python -m benchmarks.cli_help                          # every experiment CLI, 5 runs each
    python -m benchmarks.cli_help --repeats 9 --only train,sweep
    python -m benchmarks.cli_help --out cli_help.jsonl     # also append the lines to a file

Each command (``python -m experiments.<cli> --help``, and the console script ``jaxgest-<cli>
--help`` where it is installed beside this Python) runs ``--repeats`` times in a new process,
the commands interleaved round by round (A B A B ...) so that a busy moment of a shared machine
falls on all of them. Fields: ``median_s`` (wall time from start to exit, the target is under
``target_s`` = 1 s, issue 15), ``min_s``, ``max_s``, ``runs``; ``heavy_imports``: which of JAX,
Flax, optax, orbax, matplotlib and onnxruntime the command imported (one more run with
``python -X importtime``; the parser must import none of them); ``load_1min``: the machine's load
average when the runs began.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from jaxgest import argtypes

REPO = Path(__file__).resolve().parents[1]
CLIS = ("train", "sweep", "evaluate", "online", "predict", "export", "hallucination_study")
SCRIPTS = {
    "train": "jaxgest-train",
    "sweep": "jaxgest-sweep",
    "evaluate": "jaxgest-evaluate",
    "online": "jaxgest-online",
    "hallucination_study": "jaxgest-hallucination-study",
}  # pyproject.toml [project.scripts]
HEAVY = ("jax", "flax", "optax", "orbax", "matplotlib", "onnxruntime")
TARGET_S = 1.0
ENV = {
    **os.environ,
    "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])),
}  # this checkout


def commands(only: set[str] | None) -> list[list[str]]:
    """The --help command lines: python -m experiments.X, then the installed console scripts."""
    names = [c for c in CLIS if only is None or c in only]
    out = [[sys.executable, "-m", f"experiments.{c}", "--help"] for c in names]
    bindir = Path(sys.executable).parent
    out += [[str(bindir / SCRIPTS[c]), "--help"] for c in names if c in SCRIPTS and (bindir / SCRIPTS[c]).exists()]
    return out


def time_once(cmd: list[str], timeout: float) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=ENV)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: exit {proc.returncode}: {proc.stderr.strip()[-300:]}")
    return elapsed


def heavy_imports(cmd: list[str], timeout: float) -> list[str]:
    """The HEAVY top-level packages that ``cmd`` imports (``-X importtime`` on stderr)."""
    env = {**ENV, "PYTHONPROFILEIMPORTTIME": "1"}  # also reaches a console script's interpreter
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, env=env)
    names = {line.rsplit("|", 1)[-1].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    return sorted(h for h in HEAVY if h in names)


def label(cmd: list[str]) -> str:
    return " ".join(["python", *cmd[1:]] if cmd[0] == sys.executable else [Path(cmd[0]).name, *cmd[1:]])


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.cli_help", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--repeats", type=argtypes.positive_int, default=5, help="fresh processes per command (default %(default)s)"
    )
    p.add_argument("--only", default=None, metavar="CLI,...", help=f"a subset of {', '.join(CLIS)} (default: all)")
    p.add_argument(
        "--timeout", type=argtypes.positive_float, default=120.0, help="seconds per process (default %(default)s)"
    )
    p.add_argument("--out", default=None, help="also append the JSON lines to this file")
    args = p.parse_args(argv)
    only = set(args.only.split(",")) if args.only else None
    if only and only - set(CLIS):
        p.error(f"--only: unknown {sorted(only - set(CLIS))}; choose from {', '.join(CLIS)}")
    cmds = commands(only)
    load = os.getloadavg()[0]
    times: dict[int, list[float]] = {i: [] for i in range(len(cmds))}
    for _ in range(args.repeats):  # interleaved: every command sees the same moments of the machine
        for i, cmd in enumerate(cmds):
            times[i].append(time_once(cmd, args.timeout))
    lines = []
    for i, cmd in enumerate(cmds):
        t = times[i]
        line = {
            "bench": "cli_help",
            "command": label(cmd),
            "median_s": round(statistics.median(t), 4),
            "min_s": round(min(t), 4),
            "max_s": round(max(t), 4),
            "runs": len(t),
            "target_s": TARGET_S,
            "ok": statistics.median(t) < TARGET_S,
            "heavy_imports": heavy_imports(cmd, args.timeout),
            "load_1min": round(load, 2),
            "cpus": os.cpu_count(),
        }
        lines.append(line)
        print(json.dumps(line), flush=True)
    if args.out:
        with open(args.out, "a") as f:
            f.writelines(json.dumps(line) + "\n" for line in lines)
    return lines


if __name__ == "__main__":
    main()
