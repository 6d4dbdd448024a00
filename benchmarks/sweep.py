"""K loss-weight settings: one vmapped program vs K sequential single runs (each with its compile); one JSON line.

    python -m benchmarks.sweep --model hallucination --settings 8 --steps 5
    python -m benchmarks.sweep --model restcn --settings 8 --steps 20

Both sides do what a run does apart from data loading: build the state, compile the step,
take ``--steps`` steps on a batch at the torch reference's shapes (benchmarks.train_step).
Setting k scales the model's first loss weight by (k + 1) / K (hallucination: a, Res-TCN: l1).
Fields: sweep_s and sequential_s (wall), ratio = sweep_s / sequential_s (target <= 0.5),
their compile and per-step parts, and max_param_diff between setting k of the sweep and
single run k (a check that both trained the same thing).
"""

from __future__ import annotations

import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.train_step import BENCH_TASKS, random_batch
from experiments import cli
from jaxgest import argtypes
from jaxgest.devices import cpu
from jaxgest.training import steps, sweep


def _settings(task, k: int) -> list[dict[str, float]]:
    name, value = next(iter(sweep.weight_values(task.weights).items()))
    return [{name: value * (i + 1) / k} for i in range(k)]


def _run(make_step, task, cfg, batch, weights, steps: int, stacked: int | None = None):
    """(state after ``steps``, init_s, compile_s, steps_s) of one program."""
    t0 = time.perf_counter()
    tx = steps.make_optimizer(cfg)
    state = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, tx)
    if stacked is not None:
        state = sweep.stack([state] * stacked)
    jax.block_until_ready(state)
    t1 = time.perf_counter()
    step = cpu.jit(make_step(task, tx, cfg.freeze), donate_argnums=0).lower(state, batch, weights).compile()
    t2 = time.perf_counter()
    for _ in range(steps):
        state, metrics = step(state, batch, weights)
    jax.block_until_ready(state)
    return state, t1 - t0, t2 - t1, time.perf_counter() - t2


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("benchmarks.sweep", __doc__, show_defaults=True)
    p.add_argument(
        "--model", default="hallucination", choices=sorted(BENCH_TASKS), help="recogniser whose loss weights are swept"
    )
    p.add_argument("--settings", type=argtypes.positive_int, default=8, help="S, the number of loss-weight settings")
    p.add_argument("--steps", type=argtypes.positive_int, default=5, help="training steps of every setting")
    p.add_argument("--batch_size", "--batch", dest="batch", type=argtypes.positive_int, default=64, help="batch size")
    p.add_argument(
        "--dtype", default="float32", choices=["float32", "bfloat16"], help="compute dtype (bfloat16 is for GPUs)"
    )
    p.add_argument(
        "--conv_batching", default=None, choices=sweep.CONV_BATCHING, help="default: unroll on CPU, vmap elsewhere"
    )
    p.add_argument(
        "--no_cpu_defaults",
        action="store_true",
        help="measure without jaxgest.devices.cpu.configure() (as benchmarks.train_step)",
    )
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    setup = cpu.configure(enable=not args.no_cpu_defaults)
    from tqdm.auto import tqdm

    task, streams, classes, cfg = BENCH_TASKS[args.model](args.batch, args.dtype)
    batch = {k: jnp.asarray(v) for k, v in random_batch(streams, args.batch, classes).items()}
    settings = _settings(task, args.settings)

    t0 = time.perf_counter()
    steps.init_variables(task, batch, 0)  # warm the eager kernels of initialisation for both sides alike
    make_sweep = lambda task, tx, freeze: sweep.make_sweep_train_step(task, tx, freeze, args.conv_batching)
    sw_state, sw_init, sw_compile, sw_steps = _run(
        make_sweep, task, cfg, batch, sweep.stack_weights(task, settings), args.steps, stacked=args.settings
    )
    sweep_s = time.perf_counter() - t0

    singles, diffs = [], []
    t0 = time.perf_counter()
    for k, s in enumerate(tqdm(settings, desc="single runs", disable=args.no_progress)):
        task_k = BENCH_TASKS[args.model](args.batch, args.dtype)[0]  # a fresh task: its own closures, its own compile
        state, *times = _run(
            steps.make_train_step, task_k, cfg, batch, sweep.with_weights(task_k.weights, s), args.steps
        )
        singles.append(times)
        mine = sweep.unstack(sw_state.params, k)
        diffs.append(
            max(
                float(jnp.abs(a - b).max())
                for a, b in zip(jax.tree_util.tree_leaves(state.params), jax.tree_util.tree_leaves(mine))
            )
        )
        del state
    sequential_s = time.perf_counter() - t0
    singles = np.asarray(singles)
    out = {
        "impl": "jax",
        "jax": jax.__version__,
        "model": args.model,
        "settings": args.settings,
        "steps": args.steps,
        "batch": args.batch,
        "dtype": args.dtype,
        "conv_batching": args.conv_batching or sweep._default_conv_batching(),
        "sweep_s": sweep_s,
        "sequential_s": sequential_s,
        "ratio": sweep_s / sequential_s,
        "sweep_init_s": sw_init,
        "sweep_compile_s": sw_compile,
        "sweep_step_ms": 1e3 * sw_steps / args.steps,
        "single_init_s_mean": float(singles[:, 0].mean()),
        "single_compile_s_mean": float(singles[:, 1].mean()),
        "single_step_ms_mean": float(1e3 * singles[:, 2].mean() / args.steps),
        "max_param_diff": max(diffs),
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
        "cores": len(os.sched_getaffinity(0)),
        "cpu_defaults": setup["cpu_defaults"],
        "xla_flags": setup["xla_flags"],
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
