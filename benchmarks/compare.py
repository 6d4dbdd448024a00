"""JAX train step vs the PyTorch peer (eager and torch.compile), one subprocess each, run one after another.

    python -m benchmarks.compare --model restcn --batch 64 --steps 10
    python -m benchmarks.compare --model lstm --repeats 3 --out results.jsonl
    python -m benchmarks.compare --model restcn --jax_args=--no_cpu_defaults    # the JAX baseline

Each run prints its JSON line (benchmarks.train_step, benchmarks/torch_reference.py) with
``repeat`` and the 1-minute load average before it added; the last line is the summary:
the best samples/s of each implementation over the repeats, ``ratio`` = JAX / the faster torch
variant, the docs/TARGETS.md target and whether it is met. The peer needs torch in the
interpreter given by --torch_python (``pip install torch==2.13.0``); without it the torch
runs record an error and ``ratio`` is null. Every run inherits this process's environment
(``GLIBC_TUNABLES`` too, recorded in the summary), so JAX and torch run under the same settings:
by default the training CLIs' huge-page malloc (``glibc.malloc.hugetlb=1``, added where it applies;
``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` measures both without it).
See benchmarks/README.md.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

from tqdm import tqdm

from experiments import cli
from jaxgest import argtypes

REPO = Path(__file__).resolve().parents[1]
TORCH_SCRIPT = REPO / "benchmarks" / "torch_reference.py"  # the PyTorch peers of the three recognisers
MODELS = ("hallucination", "lstm", "restcn", "stgcn")
# docs/TARGETS.md, per platform of the JAX run: on CPU ahead of the faster torch variant (ratio > 1) and, for the
# convolution and graph models, a fraction of the FP32 matmul ceiling; on a GPU >= 2x torch and within 2x of the
# bf16 roofline (a fraction >= 0.5 of the bf16 matmul rate)
TARGET_RATIO = {"cpu": 1.0, "gpu": 2.0}
TARGET_MATMUL_FRACTION = {
    "cpu": {"restcn": 0.85, "hallucination": 0.85, "stgcn": 0.70},
    "gpu": {m: 0.5 for m in MODELS},
}
PEER_SCRIPTS = {"stgcn": REPO / "benchmarks" / "torch_stgcn.py"}  # models torch_reference.py does not have
IMPLS = ("jax", "torch-eager", "torch-compile")


def commands(args: argparse.Namespace) -> dict[str, list[str]]:
    """The command line of each implementation's benchmark at the same model and shapes."""
    common = [
        "--model",
        args.model,
        "--batch",
        str(args.batch),
        "--steps",
        str(args.steps),
        "--warmup",
        str(args.warmup),
        "--dtype",
        args.dtype,
    ]
    script = PEER_SCRIPTS.get(args.model, args.torch_script) if args.torch_script == TORCH_SCRIPT else args.torch_script
    torch = [args.torch_python, str(script), *common, "--device", args.torch_device]
    cmds = {
        "jax": [sys.executable, "-m", "benchmarks.train_step", *common, *args.jax_args.split()],
        "torch-eager": torch,
        "torch-compile": [*torch, "--compile"],
    }
    return {k: cmds[k] for k in IMPLS if k not in args.skip}


def last_json(text: str) -> dict | None:
    """The last line of ``text`` that is a JSON object."""
    for line in reversed(text.strip().splitlines()):
        try:
            value = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(value, dict):
            return value
    return None


def _affinity(cpus: set[int] | None):
    return None if cpus is None else (lambda: os.sched_setaffinity(0, cpus))


def run_json(impl: str, cmd: list[str], timeout: float, cpus: set[int] | None = None) -> dict:
    """Run one benchmark in its own process; its JSON line, or ``{"impl", "error"}`` saying why there is none."""
    try:
        proc = subprocess.run(
            cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout, preexec_fn=_affinity(cpus)
        )
    except subprocess.TimeoutExpired:
        return {"impl": impl, "error": f"timed out after {timeout:.0f} s: {' '.join(cmd)}"}
    except OSError as e:
        return {"impl": impl, "error": f"cannot run {cmd[0]}: {e}"}
    record = last_json(proc.stdout) if proc.returncode == 0 else None
    if record is None:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        hint = " (install the peer: pip install torch==2.13.0)" if "No module named 'torch'" in proc.stderr else ""
        return {"impl": impl, "error": f"exit {proc.returncode}{hint}: {' | '.join(tail)}"}
    return record


def summarize(records: list[dict], model: str, batch: int) -> dict:
    """Best samples/s per implementation, JAX over the faster torch variant, and the targets."""
    best: dict[str, dict] = {}
    for r in records:
        if "samples_per_s" in r and r["samples_per_s"] > best.get(r["impl"], {}).get("samples_per_s", -1.0):
            best[r["impl"]] = r
    torch_best = max(
        (best[k] for k in ("torch-eager", "torch-compile") if k in best), key=lambda r: r["samples_per_s"], default=None
    )
    jax_best = best.get("jax")
    ratio = jax_best["samples_per_s"] / torch_best["samples_per_s"] if jax_best and torch_best else None
    platform = "cpu" if jax_best is None or jax_best.get("platform", "cpu") == "cpu" else "gpu"
    target = TARGET_RATIO[platform]
    out = {
        "impl": "summary",
        "model": model,
        "batch": batch,
        "platform": platform,
        **{f"{k.replace('-', '_')}_samples_per_s": best[k]["samples_per_s"] if k in best else None for k in IMPLS},
        "faster_torch": torch_best["impl"] if torch_best else None,
        "ratio": ratio,
        "target_ratio": target,
        # CPU: "ahead of" the faster torch; GPU: ">= 2x"
        "meets_ratio": None if ratio is None else (ratio > target if platform == "cpu" else ratio >= target),
        "fraction_of_matmul": jax_best.get("fraction_of_matmul") if jax_best else None,
        "target_fraction_of_matmul": TARGET_MATMUL_FRACTION[platform].get(model),
        "jax_cores": jax_best.get("cores") if jax_best else None,
        "torch_threads": torch_best.get("threads") if torch_best else None,
        "loadavg_1m": [r.get("loadavg_1m") for r in records],
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),  # every run inherits it, torch's too
        "errors": {r["impl"]: r["error"] for r in records if "error" in r} or None,
    }
    frac, target = out["fraction_of_matmul"], out["target_fraction_of_matmul"]
    out["meets_fraction_of_matmul"] = None if frac is None or target is None else frac >= target
    return out


def _commit() -> str | None:
    try:
        return (
            subprocess.run(
                ["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True
            ).stdout.strip()
            or None
        )
    except OSError:
        return None


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("benchmarks.compare", __doc__, show_defaults=True)
    p.add_argument("--model", default="restcn", choices=MODELS, help="recogniser to time")
    p.add_argument(
        "--batch_size", "--batch", dest="batch", type=argtypes.positive_int, default=64, help="batch size of every run"
    )
    p.add_argument("--steps", type=argtypes.positive_int, default=10, help="timed steps per run (after --warmup)")
    p.add_argument("--warmup", type=argtypes.nonnegative_int, default=3, help="steps before timing")
    p.add_argument(
        "--dtype",
        default="float32",
        choices=["float32", "bfloat16"],
        help="compute dtype of every run (the torch peers: autocast)",
    )
    p.add_argument(
        "--torch_device",
        default="cpu",
        choices=["cpu", "cuda"],
        help="where the torch peers run (JAX runs on its default backend: the GPU where jax has one)",
    )
    p.add_argument(
        "--repeats",
        type=argtypes.positive_int,
        default=1,
        help="rounds of (jax, eager, compile); the summary keeps each one's best",
    )
    p.add_argument("--skip", nargs="*", default=[], choices=IMPLS, help="implementations not to run")
    p.add_argument(
        "--jax_args", default="", help="extra flags for benchmarks.train_step, e.g. --jax_args=--no_cpu_defaults"
    )
    p.add_argument("--torch_python", default=sys.executable, help="interpreter that has torch (default: this one)")
    p.add_argument(
        "--torch_script",
        type=Path,
        default=TORCH_SCRIPT,
        help="the PyTorch peer (default: the reference implementation the project is timed against; "
        "benchmarks/torch_stgcn.py for stgcn)",
    )
    p.add_argument(
        "--cpus", default=None, help="comma-separated CPU ids every run is pinned to (default: inherit this process's)"
    )
    p.add_argument("--timeout", type=argtypes.positive_float, default=1800.0, help="seconds per run")
    p.add_argument("--out", type=Path, default=None, help="append every JSON line to this file")
    args = p.parse_args(argv)
    if "torch-eager" not in args.skip or "torch-compile" not in args.skip:
        if not args.torch_script.is_file():
            p.error(f"--torch_script {args.torch_script} does not exist")
    cpus = {int(c) for c in args.cpus.split(",")} if args.cpus else None

    plan = [(r, impl, cmd) for r in range(args.repeats) for impl, cmd in commands(args).items()]
    records = []
    for repeat, impl, cmd in tqdm(plan, desc=f"compare {args.model}", file=sys.stderr):
        load = os.getloadavg()[0]
        record = {**run_json(impl, cmd, args.timeout, cpus), "repeat": repeat, "loadavg_1m": round(load, 2)}
        records.append(record)
        _emit(record, args.out)
    summary = {
        **summarize(records, args.model, args.batch),
        "commit": _commit(),
        "cpus": len(cpus or os.sched_getaffinity(0)),
    }
    _emit(summary, args.out)
    return summary


def _emit(record: dict, out: Path | None) -> None:
    line = json.dumps(record)
    print(line, flush=True)
    if out is not None:
        with out.open("a") as f:
            f.write(line + "\n")


if __name__ == "__main__":
    cli.entry(main)  # under the training CLIs' huge-page malloc (jaxgest.devices.cpu.reexec_with_hugepages)
