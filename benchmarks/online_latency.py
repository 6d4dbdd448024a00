"""Per-frame latency of the streaming LSTM step (jitted, donated carry); prints one JSON line.

    python -m benchmarks.online_latency                       # 1 x 128, F=100, K=9, 10,000 frames
    python -m benchmarks.online_latency --workdir runs/lstm   # a trained run's model and normaliser

Times ``state, probs = rec.step(state, x_F); np.asarray(probs)`` per frame (host features in,
host probabilities out: what the online CLI does per frame) after ``--warmup`` frames, with
synchronous CPU dispatch as the online CLI uses it (``--async_dispatch``: JAX's default).
Fields: p50_ms, p99_ms, max_ms, mean_ms, frames, hidden, layers, synchronous_dispatch, device. Target (DESIGN.md
section 5): p99 <= 0.5 ms on CPU.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from jaxgest import data, online
from jaxgest.models import lstm


def random_recogniser(hidden: int, layers: int, features: int, classes: int, seed: int = 0) -> online.Recogniser:
    """A freshly initialised model (latency does not depend on the weights' values)."""
    cfg = lstm.LSTMConfig(num_classes=classes, hidden=hidden, layers=layers)
    variables = jax.jit(lstm.LSTM(cfg).init)(jax.random.key(seed), jnp.zeros((1, 2, features)), jnp.ones((1, 2)))
    return online.Recogniser.create(cfg, variables["params"], data.Normalizer.identity(features), stream="x")


def measure(rec: online.Recogniser, frames: int, warmup: int, seed: int = 0) -> list[float]:
    """Seconds per frame of the step, host to host."""
    x_TF = np.random.default_rng(seed).standard_normal((warmup + frames, rec.num_features)).astype(np.float32)
    state, times = rec.init_state(), []
    for t in range(warmup + frames):
        t0 = time.perf_counter()
        state, probs = rec.step(state, x_TF[t])
        np.asarray(probs)
        times.append(time.perf_counter() - t0)
    return times[warmup:]


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default=None, help="a trained LSTM run (default: a random 1 x 128 model)")
    p.add_argument("--hidden", type=int, default=128)
    p.add_argument("--layers", type=int, default=1)
    p.add_argument("--features", type=int, default=100)
    p.add_argument("--classes", type=int, default=9)
    p.add_argument("--frames", type=int, default=10_000)
    p.add_argument("--warmup", type=int, default=500)
    p.add_argument("--async_dispatch", action="store_true", help="keep JAX's default asynchronous CPU dispatch")
    args = p.parse_args(argv)
    sync = False if args.async_dispatch else online.synchronous_dispatch()
    rec = online.load_recogniser(args.workdir) if args.workdir else random_recogniser(args.hidden, args.layers, args.features, args.classes)
    rec.warm_up()
    summary = online.latency_summary(measure(rec, args.frames, args.warmup))
    out = {"impl": "jax", "jax": jax.__version__, "benchmark": "online_latency", "frames": summary.pop("n"), **summary,
           "hidden": rec.config.hidden, "layers": rec.config.layers, "features": rec.num_features,
           "steps_compiled": rec.step._cache_size(), "synchronous_dispatch": sync, "device": str(jax.devices()[0].device_kind), "platform": jax.default_backend()}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
