"""Where a train step's time goes, from XLA's own profile: per-thunk times of the compiled step, JSON lines.

    python -m benchmarks.profile_step --model stgcn --batch 16 --steps 3
    taskset -c 0 python -m benchmarks.profile_step --model stgcn --top 40 --hlo step.hlo.txt

Traces ``--steps`` steps (after one warm-up) with ``jax.profiler`` (a Perfetto trace: XLA:CPU's thunk
executor names every fusion, dot and copy it runs), keeps each op's fastest step (one op's time is inflated
when another process takes the core), and maps every op to the model code through the optimised HLO's
``op_name`` metadata (``jvp(...)`` forward, ``transpose(jvp(...))`` backward). Lines: ``{"kind": "op"}`` for
the ``--top`` slowest ops (name, HLO shape, op_name, ms); ``{"kind": "module"}`` per (F/B, module path with the
block index dropped); ``{"kind": "category"}`` per op kind (``ynn_fusion`` and ``dot``: matmuls;
``copy_bitcast_fusion``: transposes; the rest element-wise); last ``{"kind": "summary"}``: the step's process
CPU time split into user and system (system time is the kernel faulting in the step's temporary buffer:
benchmarks/README.md), minor faults, XLA's temporary buffer size, FLOPs, the sum of the op times.
``--hlo PATH`` also writes the optimised HLO text (as ``XLA_FLAGS=--xla_dump_to`` would, for this one program).
See benchmarks/README.md.
"""

from __future__ import annotations

import collections
import gzip
import json
import re
import resource
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.train_step import BENCH_TASKS, random_batch
from experiments import cli
from jaxgest import argtypes
from jaxgest.devices import cpu
from jaxgest.training import steps

_INSTR = re.compile(r"\s+(?:ROOT )?%?([\w.\-]+) = (\S+) ")
_OP_NAME = re.compile(r'op_name="([^"]+)"')


def hlo_ops(hlo_text: str) -> dict[str, tuple[str, str]]:
    """instruction name -> (result shape, op_name metadata) for every instruction of the optimised HLO."""
    out = {}
    for line in hlo_text.splitlines():
        m = _INSTR.match(line)
        if m:
            op = _OP_NAME.search(line)
            out.setdefault(m.group(1), (m.group(2), op.group(1) if op else ""))
    return out


def op_times(trace_dir: Path, steps: int) -> dict[str, float]:
    """op name -> microseconds in its fastest traced step, from the Perfetto trace ``jax.profiler`` wrote."""
    (path,) = list(trace_dir.rglob("*perfetto_trace.json.gz"))[:1]
    events = json.load(gzip.open(path))
    events = events["traceEvents"] if isinstance(events, dict) else events
    per: dict[str, list[float]] = collections.defaultdict(list)
    for e in events:
        if e.get("ph") == "X" and not e["name"].startswith(("$", "ThunkExecutor", "PjitFunction", "Common")):
            per[e["name"]].append(float(e.get("dur", 0.0)))
    out = {}
    for name, durations in per.items():
        k, r = divmod(len(durations), steps)
        out[name] = (
            min(sum(durations[i * k : (i + 1) * k]) for i in range(steps)) if k and not r else sum(durations) / steps
        )
    return out


def module_key(op_name: str) -> str:
    """'F' / 'B' (forward / backward) and the module path of an op_name, block indices dropped."""
    backward = "transpose(" in op_name
    parts = [p for p in op_name.split("/")[1:] if not p.startswith(("jvp(", "transpose(", "checkpoint"))]
    return ("B " if backward else "F ") + re.sub(r"block\d+", "blockN", "/".join(parts[:3]))


def main(argv: list[str] | None = None) -> list[dict]:
    p = cli.parser("benchmarks.profile_step", __doc__, show_defaults=True)
    p.add_argument("--model", default="stgcn", choices=sorted(BENCH_TASKS), help="recogniser at the bench shapes")
    p.add_argument("--batch_size", "--batch", dest="batch", type=argtypes.positive_int, default=16, help="batch size")
    p.add_argument("--steps", type=argtypes.positive_int, default=3, help="traced steps (each op: its fastest)")
    p.add_argument("--top", type=argtypes.positive_int, default=30, help="slowest ops listed")
    p.add_argument("--hlo", type=Path, default=None, help="write the optimised HLO text here")
    args = p.parse_args(argv)
    setup = cpu.configure(enable=True, host_devices=1)
    task, streams, classes, cfg = BENCH_TASKS[args.model](args.batch, "float32")
    host = random_batch(streams, args.batch, classes)
    batch = {k: jnp.asarray(v) for k, v in host.items()}
    tx = steps.make_optimizer(cfg)
    state = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, tx)
    weights = jax.tree_util.tree_map(jnp.asarray, task.weights)
    step = cpu.jit(steps.make_train_step(task, tx, cfg.freeze), donate_argnums=0)
    compiled = step.lower(state, batch, weights).compile()
    hlo = compiled.as_text()
    if args.hlo is not None:
        args.hlo.write_text(hlo)
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    state, _ = step(state, batch, weights)
    jax.block_until_ready(state)
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    state, _ = step(state, batch, weights)
    jax.block_until_ready(state)
    wall, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    with tempfile.TemporaryDirectory() as tmp:
        with jax.profiler.trace(tmp, create_perfetto_trace=True):
            for _ in range(args.steps):
                state, _ = step(state, batch, weights)
                jax.block_until_ready(state)
        times = op_times(Path(tmp), args.steps)
    ops = hlo_ops(hlo)
    total = sum(times.values())
    lines: list[dict] = []
    for name, us in sorted(times.items(), key=lambda kv: -kv[1])[: args.top]:
        shape, op = ops.get(name, ("", ""))
        lines.append({"kind": "op", "name": name, "shape": shape, "op_name": op, "ms": us / 1e3})
    by_module: dict[str, float] = collections.defaultdict(float)
    by_kind: dict[str, float] = collections.defaultdict(float)
    for name, us in times.items():
        by_module[module_key(ops.get(name, ("", ""))[1])] += us
        by_kind[re.sub(r"[._]\d+$", "", name)] += us
    for kind, table in (("module", by_module), ("category", by_kind)):
        for key, us in sorted(table.items(), key=lambda kv: -kv[1]):
            if us >= 0.005 * total:
                lines.append({"kind": kind, "key": key, "ms": us / 1e3, "share": us / total})
    memory = compiled.memory_analysis()
    lines.append(
        {
            "kind": "summary",
            "model": args.model,
            "batch": args.batch,
            "step_s": wall,
            "user_s": r1.ru_utime - r0.ru_utime,
            "system_s": r1.ru_stime - r0.ru_stime,
            "minor_faults": r1.ru_minflt - r0.ru_minflt,
            "temp_mb": memory.temp_size_in_bytes / 1e6 if memory else None,
            "flops_per_sample": float(cost.get("flops", float("nan"))) / args.batch if cost else None,
            "ops_ms": total / 1e3,
            "glibc_tunables": setup["glibc_tunables"],
        }
    )
    for line in lines:
        print(json.dumps(line))
    return lines


if __name__ == "__main__":
    cli.entry(main)  # under the training CLIs' huge-page malloc (jaxgest.devices.cpu.reexec_with_hugepages)
