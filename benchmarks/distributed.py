"""Res-TCN train-step speed across processes: 2 processes x 1 CPU device vs 1 process x 2 host devices vs 1 x 1.

    python -m benchmarks.distributed --batch 64 --steps 10 --repeats 2
    python -m benchmarks.distributed --configs 1x1,2x1 --repeats 3 --out dist.jsonl

Every configuration runs in its own process(es), one after another, the configurations
interleaved in each repeat (A B C A B C) so that each gets the machine's quiet and busy moments
alike. ``PxD``: P processes (through ``experiments.launch``: gloo collectives on CPU) with D
forced host devices each; the global batch is split over a mesh of all P*D devices, each process
placing its rows with ``jax.make_array_from_process_local_data`` as the training loop does, the
state replicated and the step's outputs kept replicated (``jaxgest.training.loop.fit`` in a process
group). ``2x1pin``: 2 processes, each pinned to its own core (XLA then sizes its thread pool to
one core, where unpinned processes share both cores with twice the threads).

One JSON line per run (process 0's timing; the processes step in lockstep): config, processes,
devices_per_process, samples_per_s, step_ms, cpu_ms (process 0's CPU time per step),
cpu_ms_all_processes (summed over the processes: the work a step costs the machine, which other
jobs on a shared machine disturb less than the wall time), loadavg_1m (before the run), repeat.
The summary line: the best samples_per_s of each configuration, its scaling efficiency =
samples_per_s / (devices x the best 1x1 samples_per_s), and the least cpu_ms_all_processes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

from experiments import cli
from jaxgest import argtypes
from jaxgest.devices import cpu

CONFIGS = ("1x1", "1x2", "2x1", "2x1pin")


def _parse(config: str) -> tuple[int, int, bool]:
    """'2x1pin' -> (2 processes, 1 device each, pinned)."""
    pin = config.endswith("pin")
    p, d = config.removesuffix("pin").split("x")
    return int(p), int(d), pin


def worker(batch: int, steps: int, warmup: int, devices_per_process: int, pin: bool) -> dict | None:
    """Time the Res-TCN step in this process (one of a group when the launcher's environment is set)."""
    if pin:  # before XLA sizes its thread pool
        cores = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cores[int(os.environ.get("JAX_PROCESS_ID", "0")) % len(cores)]})
    from jaxgest.devices import distributed

    cpu.configure(host_devices=devices_per_process)
    distributed.initialize()
    import jax
    import jax.numpy as jnp

    from benchmarks.train_step import BENCH_TASKS, random_batch, time_step
    from jaxgest.devices import mesh as mesh_lib
    from jaxgest.training import steps as steps_lib

    task, streams, classes, cfg = BENCH_TASKS["restcn"](batch, "float32")
    mesh = mesh_lib.data_mesh() if jax.device_count() > 1 else None
    if mesh is not None and batch % mesh.size:
        raise SystemExit(f"error: --batch {batch} must divide over {mesh.size} devices")
    host_batch = random_batch(streams, batch, classes)  # the global batch: the same on every process
    rows = mesh_lib.process_rows(batch, mesh)
    local = host_batch if rows is None else {k: v[rows] for k, v in host_batch.items()}
    variables = steps_lib.init_variables(task, {k: jnp.asarray(v) for k, v in host_batch.items()}, 0)
    tx = steps_lib.make_optimizer(cfg)
    state = mesh_lib.replicate(steps_lib.create_state(task, variables, cfg, tx), mesh)
    weights = mesh_lib.replicate(jax.tree_util.tree_map(jnp.asarray, task.weights), mesh)
    whole = {"out_shardings": mesh_lib.replicated(mesh)} if distributed.process_count() > 1 else {}
    step = cpu.jit(steps_lib.make_train_step(task, tx, cfg.freeze), donate_argnums=0, **whole)
    seconds, _, usage = time_step(step, state, mesh_lib.shard_batch(local, mesh), weights, steps, warmup)
    out = {
        "impl": "jax",
        "model": "restcn",
        "batch": batch,
        "steps": steps,
        "processes": distributed.process_count(),
        "process_index": distributed.process_index(),
        "devices_per_process": devices_per_process,
        "devices": jax.device_count(),
        "pinned": pin,
        "samples_per_s": batch / seconds,
        "step_ms": 1e3 * seconds,
        "cpu_ms": usage["cpu_ms"],
        "cores": len(os.sched_getaffinity(0)),
        "jax": jax.__version__,
    }
    print("RESULT " + json.dumps(out), flush=True)  # every process: the CPU time of the step is theirs together
    return out


def run_config(config: str, args) -> dict:
    """One run of ``config`` in fresh processes; its JSON record."""
    processes, devices, pin = _parse(config)
    inner = [
        sys.executable,
        "-m",
        "benchmarks.distributed",
        "--worker",
        "--batch",
        str(args.batch),
        "--steps",
        str(args.steps),
        "--warmup",
        str(args.warmup),
        "--devices_per_process",
        str(devices),
    ] + (["--pin"] if pin else [])
    cmd = (
        inner
        if processes == 1
        else [sys.executable, "-m", "experiments.launch", "--processes", str(processes), "--", *inner]
    )
    # the worker sets its own device count (jaxgest.devices.cpu.configure): none inherited
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(cpu.HOST_DEVICES_FLAG)]
    env = {**os.environ, "XLA_FLAGS": " ".join(flags)}
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=args.timeout)
    found = [json.loads(l.split("RESULT ", 1)[1]) for l in out.stdout.splitlines() if "RESULT " in l]
    if out.returncode or len(found) != processes:
        return {"config": config, "error": (out.stderr or out.stdout)[-800:], "returncode": out.returncode}
    first = next(r for r in found if r["process_index"] == 0)
    return {
        "config": config,
        **first,
        "cpu_ms_all_processes": sum(r["cpu_ms"] for r in found),
        "loadavg_1m": load,
        "wall_s": time.perf_counter() - t0,
    }


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("benchmarks.distributed", __doc__, show_defaults=True)
    p.add_argument("--batch", type=argtypes.positive_int, default=64, help="global batch size")
    p.add_argument("--steps", type=argtypes.positive_int, default=10, help="timed steps (after --warmup)")
    p.add_argument("--warmup", type=argtypes.nonnegative_int, default=3, help="steps before timing")
    p.add_argument("--repeats", type=argtypes.positive_int, default=2, help="rounds over the configurations")
    p.add_argument("--configs", default=",".join(CONFIGS), help="comma-separated PxD[pin] configurations")
    p.add_argument("--timeout", type=argtypes.positive_float, default=900, help="seconds one run may take")
    p.add_argument("--out", default=None, help="also append the JSON lines to this file")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--devices_per_process", type=argtypes.positive_int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--pin", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        return worker(args.batch, args.steps, args.warmup, args.devices_per_process, args.pin) or {}
    configs = [c for c in args.configs.split(",") if c]
    for c in configs:
        try:
            _parse(c)
        except ValueError:
            p.error(f"--configs: {c!r} is not PxD or PxDpin")
    records = []

    def emit(record: dict) -> None:
        print(json.dumps(record), flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(json.dumps(record) + "\n")

    for repeat in range(args.repeats):
        for c in configs:
            record = {**run_config(c, args), "repeat": repeat}
            records.append(record)
            emit(record)
    best = {
        c: max((r["samples_per_s"] for r in records if r["config"] == c and "samples_per_s" in r), default=None)
        for c in configs
    }
    base = best.get("1x1")
    summary = {
        "summary": True,
        "batch": args.batch,
        "steps": args.steps,
        "repeats": args.repeats,
        "best_samples_per_s": best,
        "scaling_efficiency": {
            c: (v / (_parse(c)[0] * _parse(c)[1] * base) if v and base else None) for c, v in best.items()
        },
        "min_cpu_ms_all_processes": {
            c: min(
                (r["cpu_ms_all_processes"] for r in records if r["config"] == c and "cpu_ms_all_processes" in r),
                default=None,
            )
            for c in configs
        },
        "errors": [r for r in records if "error" in r],
    }
    emit(summary)
    return summary


if __name__ == "__main__":
    main()
