"""The cost of augmentation inside the train step: the same step without and with it, in one process; one JSON line.

    python -m benchmarks.augment_step   # Res-TCN, MSR Action3D shape (T 80, 1 x 20 x 3), batch 32
    python -m benchmarks.augment_step --frames 300 --points 2,25,3 --batch 64   # NTU-25 shape

Rounds alternate the plain and the augmenting step (``--rounds`` of ``--steps`` each) so a shared
machine's load falls on both alike; the medians of the rounds are compared. Fields: plain_step_ms,
augmented_step_ms (--augment ops, default the 3D default rotate,scale), all_ops_step_ms (every op),
ratio and ratio_all_ops (augmented / plain), cpu_ms of each, load (os.getloadavg at the start).
"""

from __future__ import annotations

import argparse
import json
import os

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks.train_step import random_batch, time_step
from jaxgest import argtypes
from jaxgest.devices import cpu
from jaxgest.models import res_tcn
from jaxgest.skeleton import layouts as skeleton
from jaxgest.training import augment, steps


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch", type=argtypes.positive_int, default=32)
    p.add_argument("--frames", type=argtypes.positive_int, default=80)
    p.add_argument(
        "--points", default="1,20,3", metavar="M,J,D", help="per-frame points (default: %(default)s, MSR Action3D)"
    )
    p.add_argument("--classes", type=argtypes.positive_int, default=20)
    p.add_argument("--augment", default="rotate,scale", help="ops of the augmented step (default: %(default)s)")
    p.add_argument("--steps", type=argtypes.positive_int, default=10)
    p.add_argument("--rounds", type=argtypes.positive_int, default=5)
    args = p.parse_args(argv)
    load = os.getloadavg()
    cpu.configure()
    shape = tuple(int(v) for v in args.points.split(","))
    f = int(np.prod(shape))
    task = res_tcn.task(res_tcn.ResTCNConfig(num_classes=args.classes), "x")
    cfg = steps.TrainConfig(batch_size=args.batch, frames=args.frames)
    host = random_batch({"x": (args.frames, f)}, args.batch, args.classes)
    batch = {k: jnp.asarray(v) for k, v in host.items()}
    tx = steps.make_optimizer(cfg)
    state0 = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, tx)
    layout = skeleton.infer_layout("x", shape[1])
    mirror = skeleton.mirror_map(layout) if layout is not None else None
    geometry = {"x": augment.StreamGeometry(shape, mirror, np.zeros(f, np.float32), np.ones(f, np.float32))}
    all_ops = augment.OPS if mirror is not None else tuple(o for o in augment.OPS if o != "flip")
    variants = {"plain": None, "augmented": tuple(args.augment.split(",")), "all_ops": all_ops}
    fns = {
        name: cpu.jit(
            steps.make_train_step(task, tx, (), ops and augment.make_augment(augment.AugmentConfig(ops=ops), geometry)),
            donate_argnums=0,
        )
        for name, ops in variants.items()
    }
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in fns}
    states = {name: jax.tree_util.tree_map(jnp.copy, state0) for name in fns}
    for _ in range(args.rounds):
        for name, fn in fns.items():
            seconds, states[name], usage = time_step(fn, states[name], batch, task.weights, args.steps, warmup=1)
            times[name].append((seconds, usage["cpu_ms"]))
    med = {name: float(np.median([t for t, _ in v])) for name, v in times.items()}
    cpu_ms = {name: float(np.median([c for _, c in v])) for name, v in times.items()}
    out = {
        "model": "restcn",
        "batch": args.batch,
        "frames": args.frames,
        "points": list(shape),
        "augment": variants["augmented"],
        "all_ops": list(all_ops),
        "plain_step_ms": 1e3 * med["plain"],
        "augmented_step_ms": 1e3 * med["augmented"],
        "all_ops_step_ms": 1e3 * med["all_ops"],
        "ratio": med["augmented"] / med["plain"],
        "ratio_all_ops": med["all_ops"] / med["plain"],
        "plain_cpu_ms": cpu_ms["plain"],
        "augmented_cpu_ms": cpu_ms["augmented"],
        "all_ops_cpu_ms": cpu_ms["all_ops"],
        "cores": len(os.sched_getaffinity(0)),
        "load": [round(v, 2) for v in load],
        "device": str(jax.devices()[0].device_kind),
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
