"""The GPU check in one command: every model's train step in bf16 and f32 beside the torch peers, and a short
training through the CLI, as JSON lines. For a session that is lent a GPU for a few minutes.

    python -m benchmarks.gpu_check --out gpu.jsonl                      # every model, about 5-8 minutes
    python -m benchmarks.gpu_check --models restcn,stgcn --no_train --out gpu.jsonl

Per model: ``benchmarks.compare`` at batch ``--batch`` with ``--dtype bfloat16`` (JAX, torch eager and
torch.compile, the peers on ``--torch_device``, default cuda where this torch sees one), then the JAX step alone
in float32; each summary line holds the ratio to the faster torch, the fraction of the bf16 (f32) matmul rate and
docs/TARGETS.md's GPU targets (>= 2x torch, within 2x of the roofline). Then, unless ``--no_train``, a
Res-TCN training of ``--train_steps`` steps on a small synthetic set through ``experiments.train`` (the data
pipeline, the checkpoints and the evaluation on the device), its result line. First line: what ran where
(backend, devices, jax and torch versions). Each run has its own process and ``--timeout``; a run that fails
records its error and the check goes on. On a CPU-only machine it runs the same programs on the CPU (slowly:
use ``--models restcn --steps 2 --warmup 1 --no_train`` to try it).

The project's dependencies must import where it runs: on a machine without the package index, put the missing
wheels (e.g. tensorboardX) on ``PYTHONPATH`` and run from the checkout (``PYTHONPATH=.:/tmp/site``).
See benchmarks/README.md.
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import compare
from experiments import cli
from jaxgest import argtypes


def environment(torch_python: str) -> dict:
    """The backend, its devices and the versions, from a fresh process each (so nothing here starts a backend)."""
    jax_probe = (
        "import json, jax; d = jax.devices(); "
        "print(json.dumps({'jax': jax.__version__, 'backend': jax.default_backend(), "
        "'devices': [x.device_kind for x in d]}))"
    )
    torch_probe = (
        "import json, torch; print(json.dumps({'torch': torch.__version__, 'cuda': torch.cuda.is_available(), "
        "'torch_device': torch.cuda.get_device_name() if torch.cuda.is_available() else None}))"
    )
    out: dict = {"impl": "environment"}
    for name, python, probe in (("jax", sys.executable, jax_probe), ("torch", torch_python, torch_probe)):
        proc = subprocess.run([python, "-c", probe], capture_output=True, text=True, cwd=compare.REPO, timeout=300)
        record = compare.last_json(proc.stdout) if proc.returncode == 0 else None
        out.update(record or {f"{name}_error": (proc.stderr.strip().splitlines() or ["no output"])[-1]})
    return out


def train_smoke(steps: int, timeout: float, workdir: Path) -> dict:
    """A small synthetic set and a Res-TCN training of ``steps`` steps on it through the CLIs: their result."""
    data, run = workdir / "data", workdir / "run"
    t0 = time.perf_counter()
    prep = [sys.executable, "-m", "data_prep.synthetic", "--out", str(data), "--samples", "180", "--no_progress"]
    try:
        made = subprocess.run(prep, cwd=compare.REPO, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        return {"impl": "train", "error": f"timed out after {timeout:.0f} s: {' '.join(prep)}"}
    if made.returncode != 0:
        tail = " | ".join(made.stderr.strip().splitlines()[-3:])
        return {"impl": "train", "error": f"exit {made.returncode}: {tail}"}
    train = [sys.executable, "-m", "experiments.train", "--data", str(data), "--steps", str(steps)]
    train += ["--batch_size", "16", "--no_progress", "--workdir", str(run)]
    result = compare.run_json("train", train, timeout)  # its JSON result line, or why there is none
    return {"impl": "train", "asked_steps": steps, "seconds": round(time.perf_counter() - t0, 1), **result}


def main(argv: list[str] | None = None) -> list[dict]:
    p = cli.parser("benchmarks.gpu_check", __doc__, show_defaults=True)
    p.add_argument("--models", default=",".join(compare.MODELS), help="comma-separated models to time")
    p.add_argument("--batch_size", "--batch", dest="batch", type=argtypes.positive_int, default=64, help="batch size")
    p.add_argument("--steps", type=argtypes.positive_int, default=20, help="timed steps per run")
    p.add_argument("--warmup", type=argtypes.nonnegative_int, default=5, help="steps before timing")
    p.add_argument("--torch_python", default=sys.executable, help="interpreter that has torch (default: this one)")
    p.add_argument(
        "--torch_device", default=None, choices=["cpu", "cuda"], help="the peers' device (default: cuda if seen)"
    )
    p.add_argument("--no_train", action="store_true", help="skip the training through the CLI")
    p.add_argument("--train_steps", type=argtypes.positive_int, default=60, help="steps of that training")
    p.add_argument("--timeout", type=argtypes.positive_float, default=300.0, help="seconds per run")
    p.add_argument("--out", type=Path, default=None, help="append every JSON line to this file")
    args = p.parse_args(argv)
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    unknown = sorted(set(models) - set(compare.MODELS))
    if unknown or not models:
        p.error(f"--models: unknown {unknown or 'none given'}; known: {','.join(compare.MODELS)}")

    env = environment(args.torch_python)
    compare._emit(env, args.out)
    device = args.torch_device or ("cuda" if env.get("cuda") else "cpu")
    common = ["--batch", str(args.batch), "--steps", str(args.steps), "--warmup", str(args.warmup)]
    common += ["--timeout", str(args.timeout), "--torch_python", args.torch_python, "--torch_device", device]
    common += ["--out", str(args.out)] if args.out else []
    summaries = [env]
    for model in models:
        for dtype, skip in (("bfloat16", []), ("float32", ["--skip", "torch-eager", "torch-compile"])):
            summaries.append(compare.main(["--model", model, "--dtype", dtype, *common, *skip]))
    if not args.no_train:
        with tempfile.TemporaryDirectory(prefix="jaxgest-gpu-check-") as tmp:
            record = train_smoke(args.train_steps, args.timeout, Path(tmp))
        compare._emit(record, args.out)
        summaries.append(record)
    return summaries


if __name__ == "__main__":
    cli.entry(main)
