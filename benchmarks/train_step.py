"""Train-step speed of a recogniser at the torch reference's shapes; prints one JSON line.

    python -m benchmarks.train_step --model restcn --batch 64 --steps 10
    python benchmarks/torch_reference.py --model restcn --batch 64 --steps 10            # peer, separate process
    python benchmarks/torch_reference.py --model restcn --batch 64 --steps 10 --compile

Fields: samples_per_s, step_ms, flops_per_sample (XLA cost analysis of the compiled step), cpu_ms and
minor_faults_per_step (process CPU time and page faults per step: robust to other jobs on a shared machine),
achieved_flops_per_s, matmul_flops_per_s (this machine's matmul rate in the compute dtype, measured in the same
process; 2048 x 2048 on CPU, 8192 x 8192 on a GPU) and their ratio, device; cores (CPUs this process may use),
cpu_defaults, compiler_options and xla_flags (what jaxgest.devices.cpu applied; --no_cpu_defaults measures
without it), glibc_tunables (the process's GLIBC_TUNABLES: see benchmarks/README.md on glibc.malloc.hugetlb).
See benchmarks/README.md.
"""

from __future__ import annotations

import json
import os
import resource
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from experiments import cli
from jaxgest import argtypes, models
from jaxgest.devices import cpu
from jaxgest.devices import mesh as mesh_lib
from jaxgest.models import res_tcn
from jaxgest.training import steps


def _bench_task(model: str, batch: int, dtype: str):
    """(task, {stream: (T, F)}, K, TrainConfig) of ``model`` at the torch reference's shapes, with its own recipe."""
    module = models.get(model)
    shapes = BENCH_SHAPES[model]
    classes = 9 if model == "lstm" else 60
    if model == "hallucination":  # one stage: all three streams train, as the peer
        net = res_tcn.ResTCNConfig(num_classes=classes, dtype=dtype)
        config = module.HallucinationConfig(net2d=net, net3d=net)
    else:  # Res-TCN, the LSTM; ST-GCN++'s defaults are NTU-60 joints (2 x 25 x 3)
        config = module.Config(num_classes=classes, dtype=dtype)
    task = module.task(config, tuple(shapes))
    frames = next(iter(shapes.values()))[0]
    return task, shapes, classes, steps.TrainConfig(batch_size=batch, frames=frames, **module.train_defaults(config))


# model -> {stream: (T, F)}: the shapes of the PyTorch peers (benchmarks/torch_reference.py, torch_stgcn.py)
BENCH_SHAPES: dict[str, dict[str, tuple[int, int]]] = {
    "restcn": {"x3d": (300, 150)},
    "hallucination": {"x2d": (300, 100), "x3d": (300, 150)},
    "lstm": {"openpose": (64, 100)},  # T=64, F=100, hidden 128
    "stgcn": {"x3d": (100, 150)},  # benchmarks/torch_stgcn.py: 2 persons x 25 joints x 3, PYSKL's 100-frame clips
}
BENCH_TASKS: dict[str, Callable] = {m: (lambda b, d, m=m: _bench_task(m, b, d)) for m in BENCH_SHAPES}


def random_batch(streams: dict[str, tuple[int, int]], batch: int, classes: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A full-length random batch with the given stream shapes (all frames valid)."""
    rng = np.random.default_rng(seed)
    t = next(iter(streams.values()))[0]
    out = {s: rng.standard_normal((batch, tf[0], tf[1]), dtype=np.float32) for s, tf in streams.items()}
    out.update(
        mask=np.ones((batch, t), np.float32),
        label=rng.integers(0, classes, batch).astype(np.int32),
        weight=np.ones(batch, np.float32),
        index=np.arange(batch, dtype=np.int32),
    )
    return out


def matmul_flops_per_s(n: int | None = None, reps: int = 10, dtype: str = "float32") -> float:
    """This machine's matmul rate through XLA in ``dtype``: the ceiling the train step is compared with.

    ``n`` x ``n`` squares, 2048 on CPU, 8192 on an accelerator (smaller ones leave a GPU's tensor cores idle)."""
    n = n or (2048 if jax.default_backend() == "cpu" else 8192)
    a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n), dtype=np.float32), dtype=dtype)
    f = jax.jit(lambda x: x @ x)
    f(a).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(reps):
        out = f(a)
    out.block_until_ready()
    return 2 * n**3 * reps / (time.perf_counter() - t0)


def time_step(step: Callable, state, batch, weights, steps: int, warmup: int) -> tuple[float, object, dict[str, float]]:
    """Seconds per step after warm-up (state threaded through, as in training), the state, and per-step
    process CPU time and minor page faults (less sensitive to other jobs on a shared machine than wall time)."""
    for _ in range(warmup):
        state, m = step(state, batch, weights)
    jax.block_until_ready(state)
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        state, m = step(state, batch, weights)
    jax.block_until_ready(state)
    seconds, r1 = (time.perf_counter() - t0) / steps, resource.getrusage(resource.RUSAGE_SELF)
    cpu_s = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
    return (
        seconds,
        state,
        {"cpu_ms": 1e3 * cpu_s / steps, "minor_faults_per_step": (r1.ru_minflt - r0.ru_minflt) / steps},
    )


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("benchmarks.train_step", __doc__, show_defaults=True)
    p.add_argument(
        "--model", default="restcn", choices=sorted(BENCH_TASKS), help="recogniser at the torch reference's shapes"
    )
    p.add_argument("--batch_size", "--batch", dest="batch", type=argtypes.positive_int, default=64, help="batch size")
    p.add_argument("--steps", type=argtypes.positive_int, default=10, help="timed steps (after --warmup)")
    p.add_argument("--warmup", type=argtypes.nonnegative_int, default=3, help="steps before timing")
    p.add_argument(
        "--dtype", default="float32", choices=["float32", "bfloat16"], help="compute dtype (bfloat16 is for GPUs)"
    )
    p.add_argument("--no_matmul", action="store_true", help="skip measuring the matmul ceiling")
    p.add_argument(
        "--no_cpu_defaults", action="store_true", help="measure without jaxgest.devices.cpu.configure() (the baseline)"
    )
    p.add_argument(
        "--host_devices",
        type=argtypes.positive_int,
        default=None,
        help="data parallel over N forced host CPU devices (batch split over a Mesh, as TrainConfig.data_parallel); "
        "default: what experiments.train uses (1). "
        "Recorded as host_devices",
    )
    args = p.parse_args(argv)
    if args.host_devices is None:
        args.host_devices = models.default_host_devices(args.model, args.batch)
    setup = cpu.configure(
        enable=not args.no_cpu_defaults, host_devices=args.host_devices
    )  # the record's xla_flags shows it

    task, streams, classes, cfg = BENCH_TASKS[args.model](args.batch, args.dtype)
    mesh = mesh_lib.data_mesh() if args.host_devices > 1 else None
    if mesh is not None and (mesh.size != args.host_devices or args.batch % mesh.size):
        p.error(
            f"--host_devices {args.host_devices}: got {mesh.size} devices; the batch {args.batch} must divide over them"
        )
    host_batch = random_batch(streams, args.batch, classes)
    batch = mesh_lib.shard_batch(host_batch, mesh)
    variables = steps.init_variables(task, {k: jnp.asarray(v) for k, v in host_batch.items()}, 0)
    tx = steps.make_optimizer(cfg)
    state = mesh_lib.replicate(steps.create_state(task, variables, cfg, tx), mesh)
    weights = mesh_lib.replicate(jax.tree_util.tree_map(jnp.asarray, task.weights), mesh)
    step = cpu.jit(steps.make_train_step(task, tx, cfg.freeze), donate_argnums=0)
    t0 = time.perf_counter()
    compiled = step.lower(state, batch, weights).compile()
    compile_s = time.perf_counter() - t0
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    flops = float(cost.get("flops", float("nan"))) if cost else float("nan")
    flops *= args.host_devices  # a partitioned program's cost analysis is per device
    seconds, _, usage = time_step(step, state, batch, weights, args.steps, args.warmup)
    out = {
        "impl": "jax",
        "jax": jax.__version__,
        "model": args.model,
        "batch": args.batch,
        "steps": args.steps,
        "dtype": args.dtype,
        "samples_per_s": args.batch / seconds,
        "step_ms": 1e3 * seconds,
        "compile_s": compile_s,
        **usage,
        "flops_per_sample": flops / args.batch,
        "achieved_flops_per_s": flops / seconds,
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "cores": len(os.sched_getaffinity(0)),
        "host_devices": args.host_devices,
        "cpu_defaults": setup["cpu_defaults"],
        "compiler_options": cpu.compiler_options(),
        "xla_flags": setup["xla_flags"],
        "glibc_tunables": setup["glibc_tunables"],
    }
    if not args.no_matmul:
        peak = matmul_flops_per_s(dtype=args.dtype)
        out.update(
            matmul_flops_per_s=peak, matmul_dtype=args.dtype, fraction_of_matmul=out["achieved_flops_per_s"] / peak
        )
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    cli.entry(main)  # under the training CLIs' huge-page malloc (jaxgest.devices.cpu.reexec_with_hugepages)
