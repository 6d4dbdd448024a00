"""Per-frame latency of the streaming LSTM step, JAX and the ONNX export in the same run; one JSON line each.

    python -m benchmarks.online_latency                       # 1 x 128, F=100, K=9, 10,000 frames
    python -m benchmarks.online_latency --workdir runs/lstm   # a trained run's model and normaliser
    flock /tmp/jaxgest_bench.lock python -m benchmarks.online_latency   # one benchmark at a time on a shared machine

Times ``state, probs = rec.step(state, x_F); np.asarray(probs)`` per frame (host features in,
host probabilities out: what the online CLI does per frame) after ``--warmup`` frames, for
the jitted JAX step (donated carry, synchronous CPU dispatch as the online CLI uses it;
``--async_dispatch``: JAX's default) and for the same parameters exported by
``jaxgest.serving.export.lstm_step_graph`` in onnxruntime (one thread, as ``jaxgest.serving.onnx_runtime``). With
the export extra installed it also times the Res-TCN forward of one ``--window``-frame window
(B = 1, thesis architecture F=150, K=60, random weights) in JAX (jitted) and onnxruntime.
With ``--stgcn`` also ST-GCN++ at the NTU shape: one window (B = 1) and a ``--stgcn_batch`` batch.
Lines: {"benchmark": "online_latency" | "restcn_window" | "stgcn_window" | "stgcn_forward",
"impl": "jax" | "onnxruntime", p50_ms, p99_ms, max_ms, mean_ms, frames (timed calls), ..., loadavg_1m}.
Target (docs/TARGETS.md): online step p99 <= 0.5 ms on CPU, for both.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxgest import argtypes
from jaxgest.data import pipeline as data
from jaxgest.devices import cpu
from jaxgest.models import lstm, res_tcn
from jaxgest.runs import checkpoint
from jaxgest.serving import classifier as inference
from jaxgest.serving import command_filter as commands
from jaxgest.serving import streaming as online


def random_lstm(
    hidden: int, layers: int, features: int, classes: int, seed: int = 0
) -> tuple[lstm.LSTMConfig, Any, data.Normalizer]:
    """A freshly initialised model (latency does not depend on the weights' values)."""
    cfg = lstm.LSTMConfig(num_classes=classes, hidden=hidden, layers=layers)
    variables = jax.jit(lstm.LSTM(cfg).init)(jax.random.key(seed), jnp.zeros((1, 2, features)), jnp.ones((1, 2)))
    return cfg, variables["params"], data.Normalizer.identity(features)


def trained_lstm(workdir: str) -> tuple[lstm.LSTMConfig, Any, data.Normalizer]:
    record, task, variables = inference.restore(workdir)
    if record["task"] != lstm.NAME:
        raise SystemExit(f"error: {workdir}: a {record['task']!r} run; the benchmark needs an LSTM run")
    return task.config, variables["params"], checkpoint.normalizers_of(record)[record["data_config"]["streams"][0]]


def onnx_recogniser(cfg: lstm.LSTMConfig, params: Any, norm: data.Normalizer):
    """The exported step of the same model in onnxruntime, as ``jaxgest.serving.onnx_runtime`` runs it."""
    from jaxgest.serving import export
    from jaxgest.serving import onnx_runtime as runtime

    graph = export.lstm_step_graph(cfg, {"params": jax.tree_util.tree_map(np.asarray, params)}, norm)
    meta = {
        "classes": [str(k) for k in range(cfg.num_classes)],
        "stream": "x",
        "num_features": len(norm.mean_F),
        "state_shape": [cfg.layers, 2, 1, cfg.hidden],
    }
    return runtime.OnnxRecogniser(meta, runtime.session(graph.SerializeToString(), threads=1))


def measure(rec: Any, frames: int, warmup: int, seed: int = 0) -> list[float]:
    """Seconds per frame of the step, host to host."""
    x_TF = np.random.default_rng(seed).standard_normal((warmup + frames, rec.num_features)).astype(np.float32)
    state, times = rec.init_state(), []
    for t in range(warmup + frames):
        t0 = time.perf_counter()
        state, probs = rec.step(state, x_TF[t])
        np.asarray(probs)
        times.append(time.perf_counter() - t0)
    return times[warmup:]


def measure_calls(fn: Callable[[], Any], calls: int, warmup: int) -> list[float]:
    """Seconds per call of ``fn`` (which returns host arrays) after ``warmup`` calls."""
    times = []
    for _ in range(warmup + calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return times[warmup:]


def restcn_window(window: int, calls: int, warmup: int) -> list[dict]:
    """JAX and onnxruntime forward of one (1, window, 150) window through the thesis Res-TCN (K=60)."""
    from jaxgest.serving import export
    from jaxgest.serving import onnx_runtime as runtime

    cfg = res_tcn.ResTCNConfig(num_classes=60)
    variables = jax.jit(res_tcn.ResTCN(cfg).init)(jax.random.key(0), jnp.zeros((1, window, 150)), jnp.ones((1, window)))
    norm = data.Normalizer.identity(150)
    x = np.random.default_rng(0).standard_normal((1, window, 150)).astype(np.float32)
    mask = np.ones((1, window), np.float32)
    predict = res_tcn.predictor(cfg, variables)
    session = runtime.session(
        export.restcn_graph(cfg, jax.tree_util.tree_map(np.asarray, variables), norm).SerializeToString()
    )
    impls = {
        "jax": lambda: np.asarray(predict(x, mask)),
        "onnxruntime": lambda: session.run(["probs"], {"x": x, "mask": mask})[0],
    }
    return [
        {
            "benchmark": "restcn_window",
            "impl": name,
            "window": window,
            "features": 150,
            "classes": 60,
            **_summary(measure_calls(fn, calls, warmup)),
        }
        for name, fn in impls.items()
    ]


def stgcn_window(window: int, calls: int, warmup: int, batch: int) -> list[dict]:
    """JAX and onnxruntime forward of ST-GCN++ at the NTU shape (2 x 25 x 3, K=60): one (1, window) window
    (the live latency) and a (batch, window) batch (samples per second, the offline throughput)."""
    from jaxgest.models import st_gcn
    from jaxgest.serving import export
    from jaxgest.serving import onnx_runtime as runtime

    cfg = st_gcn.STGCNConfig()
    f = cfg.persons * cfg.joints * cfg.coords
    variables = jax.jit(st_gcn.STGCN(cfg).init)(jax.random.key(0), jnp.zeros((1, window, f)), jnp.ones((1, window)))
    session = runtime.session(
        export.stgcn_graph(
            cfg, jax.tree_util.tree_map(np.asarray, variables), data.Normalizer.identity(f)
        ).SerializeToString()
    )
    predict = st_gcn.predictor(cfg, variables)
    lines = []
    for b, name in ((1, "stgcn_window"), (batch, "stgcn_forward")):
        x = np.random.default_rng(0).standard_normal((b, window, f)).astype(np.float32)
        mask = np.ones((b, window), np.float32)
        impls = {
            "jax": lambda: np.asarray(predict(x, mask)),
            "onnxruntime": lambda: session.run(["probs"], {"x": x, "mask": mask})[0],
        }
        for impl, fn in impls.items():
            summary = _summary(measure_calls(fn, calls, warmup))
            lines.append(
                {
                    "benchmark": name,
                    "impl": impl,
                    "batch": b,
                    "window": window,
                    "features": f,
                    "classes": 60,
                    "samples_per_s": b / summary["p50_ms"] * 1e3,
                    **summary,
                }
            )
    return lines


def _summary(seconds: list[float]) -> dict:
    s = commands.latency_summary(seconds)
    return {"frames": s.pop("n"), **s, "loadavg_1m": os.getloadavg()[0]}


def main(argv: list[str] | None = None) -> list[dict]:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workdir", default=None, help="a trained LSTM run (default: a random 1 x 128 model)")
    p.add_argument("--hidden", type=argtypes.positive_int, default=128)
    p.add_argument("--layers", type=argtypes.positive_int, default=1)
    p.add_argument("--features", type=argtypes.positive_int, default=100)
    p.add_argument("--classes", type=argtypes.positive_int, default=9)
    p.add_argument("--frames", type=argtypes.positive_int, default=10_000)
    p.add_argument("--warmup", type=argtypes.nonnegative_int, default=500)
    p.add_argument("--window", type=argtypes.positive_int, default=300, help="Res-TCN window length (frames)")
    p.add_argument(
        "--window_calls", type=argtypes.positive_int, default=50, help="timed Res-TCN forwards per implementation"
    )
    p.add_argument(
        "--stgcn",
        action="store_true",
        help="also ST-GCN++ at the NTU shape (2 x 25 x 3, K=60): one --window window (B = 1) and a "
        "--stgcn_batch batch, JAX and onnxruntime (lines stgcn_window, stgcn_forward with samples_per_s)",
    )
    p.add_argument("--stgcn_batch", type=argtypes.positive_int, default=16, help="ST-GCN++ throughput batch")
    p.add_argument("--stgcn_calls", type=argtypes.positive_int, default=10, help="timed ST-GCN++ forwards per line")
    p.add_argument("--no_onnx", action="store_true", help="the JAX step only (no export extra needed)")
    p.add_argument("--async_dispatch", action="store_true", help="keep JAX's default asynchronous CPU dispatch")
    args = p.parse_args(argv)
    sync = False if args.async_dispatch else cpu.synchronous_dispatch()
    model = (
        trained_lstm(args.workdir)
        if args.workdir
        else random_lstm(args.hidden, args.layers, args.features, args.classes)
    )
    cfg = model[0]
    recs = {"jax": online.JaxRecogniser.create(*model, stream="x")}
    if not args.no_onnx:
        recs["onnxruntime"] = onnx_recogniser(*model)
    common = {
        "hidden": cfg.hidden,
        "layers": cfg.layers,
        "features": len(model[2].mean_F),
        "jax": jax.__version__,
        "synchronous_dispatch": sync,
        "device": str(jax.devices()[0].device_kind),
        "platform": jax.default_backend(),
    }
    lines = []
    for name, rec in recs.items():
        rec.warm_up()
        lines.append(
            {"benchmark": "online_latency", "impl": name, **_summary(measure(rec, args.frames, args.warmup)), **common}
        )
    lines[0]["steps_compiled"] = recs["jax"].step._cache_size()
    if not args.no_onnx:
        lines += restcn_window(args.window, args.window_calls, max(3, args.window_calls // 10))
        if args.stgcn:
            lines += stgcn_window(args.window, args.stgcn_calls, 2, args.stgcn_batch)
    for line in lines:
        print(json.dumps(line), flush=True)
    return lines


if __name__ == "__main__":
    main()
