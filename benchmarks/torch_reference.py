"""PyTorch reference implementations, used only as the speed peer in benchmarks.

These mirror the networks of docs/THESIS.md at the benchmark shapes, so a JAX train
step can be timed side by side with the equivalent eager PyTorch step on the
same machine, in the same run.  They are not part of the project.

    python benchmarks/torch_reference.py --model restcn --batch 64 --steps 10

(add --compile for torch.compile) prints one JSON line: {"model", "batch", "steps", "samples_per_s", "step_ms", ...}.
``--device cuda`` runs it on the GPU (timed between ``torch.cuda.synchronize()`` calls), ``--dtype bfloat16``
under ``torch.autocast`` (bfloat16 matmuls and convolutions, float32 parameters, as jaxgest's ``--dtype``).
Install the peer with:  pip install torch==2.13.0   (CPU build)
"""

import argparse
import contextlib
import json
import math
import resource
import time
from collections.abc import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F


def same_pad(length: int, kernel: int, stride: int) -> tuple[int, int]:
    """TensorFlow/Keras 'same' padding: output length ceil(length / stride)."""
    out = math.ceil(length / stride)
    total = max((out - 1) * stride + kernel - length, 0)
    return total // 2, total - total // 2


class Unit(nn.Module):
    """Pre-activation residual unit: BN -> ReLU -> Dropout -> Conv1D (+ shortcut)."""

    def __init__(self, cin, cout, stride, kernel=8, dropout=0.5):
        super().__init__()
        self.bn = nn.BatchNorm1d(cin, momentum=0.01, eps=1e-3)
        self.drop = nn.Dropout(dropout)
        self.conv = nn.Conv1d(cin, cout, kernel, stride=stride)
        self.short = nn.Conv1d(cin, cout, 1, stride=stride) if cin != cout else None
        self.kernel, self.stride = kernel, stride

    def forward(self, x):
        h = self.drop(F.relu(self.bn(x)))
        h = self.conv(F.pad(h, same_pad(h.shape[-1], self.kernel, self.stride)))
        s = x if self.short is None else self.short(x)
        return s + h


class ResTCN(nn.Module):
    """Res-TCN of Kim & Reiter (2017): stem conv, 9 residual units, BN-ReLU, GAP, dense."""

    def __init__(self, features=150, classes=60, kernel=8, dropout=0.5):
        super().__init__()
        self.stem = nn.Conv1d(features, 64, kernel)
        plan = [(64, 64, 1)] * 3 + [
            (64, 128, 2),
            (128, 128, 1),
            (128, 128, 1),
            (128, 256, 2),
            (256, 256, 1),
            (256, 256, 1),
        ]
        self.units = nn.Sequential(*[Unit(a, b, s, kernel, dropout) for a, b, s in plan])
        self.bn = nn.BatchNorm1d(256, momentum=0.01, eps=1e-3)
        self.head = nn.Linear(256, classes)
        self.kernel = kernel

    def features(self, x):  # x: (B, T, F) -> (B, 256, T/4) before pooling
        x = x.transpose(1, 2)
        x = self.stem(F.pad(x, same_pad(x.shape[-1], self.kernel, 1)))
        return F.relu(self.bn(self.units(x)))

    def forward(self, x):
        return self.head(self.features(x).mean(-1))


def l1_penalty(model, weight=1e-4):
    return weight * sum(m.weight.abs().sum() for m in model.modules() if isinstance(m, nn.Conv1d))


class LSTMClassifier(nn.Module):
    """One-layer LSTM with a per-frame softmax head (online recognition)."""

    def __init__(self, features=100, hidden=128, classes=9):
        super().__init__()
        self.lstm = nn.LSTM(features, hidden, batch_first=True)
        self.head = nn.Linear(hidden, classes)

    def forward(self, x):
        return self.head(self.lstm(x)[0])


class Hallucination(nn.Module):
    """2D, hallucination and 3D Res-TCN streams trained with the six-term loss."""

    def __init__(self, classes=60, dropout=0.5):
        super().__init__()
        self.net2d, self.hal = ResTCN(100, classes, dropout=dropout), ResTCN(100, classes, dropout=dropout)
        self.net3d = ResTCN(150, classes, dropout=dropout)

    def loss(self, x2d, x3d, y, w=(5.0, 1.0, 1.0, 1.0, 2.0, 2.0)):
        f2, fh, f3 = self.net2d.features(x2d), self.hal.features(x2d), self.net3d.features(x3d)
        l2, lh, l3 = (n.head(f.mean(-1)) for n, f in ((self.net2d, f2), (self.hal, fh), (self.net3d, f3)))
        # the 3D activations are the target (jaxgest's detach_3d): the hallucination term moves the hal stream only
        hal = (torch.sigmoid(fh) - torch.sigmoid(f3.detach())).pow(2).sum(dim=(1, 2)).mean()
        ce = F.cross_entropy
        return (
            w[0] * hal
            + w[1] * ce(l2, y)
            + w[2] * ce(lh, y)
            + w[3] * ce(l3, y)
            + w[4] * ce((lh + l2) / 2, y)
            + w[5] * ce((l2 + l3) / 2, y)
        )


def make_step(name, batch, compile_loss=False, device="cpu", dtype="float32"):
    torch.manual_seed(0)
    if name == "restcn":
        model = ResTCN().to(device)
        x, y = torch.randn(batch, 300, 150, device=device), torch.randint(0, 60, (batch,), device=device)
        loss = lambda: F.cross_entropy(model(x), y) + l1_penalty(model)
        opt = torch.optim.SGD(model.parameters(), lr=0.01, momentum=0.9, nesterov=True)
    elif name == "lstm":
        model = LSTMClassifier().to(device)
        x, y = torch.randn(batch, 64, 100, device=device), torch.randint(0, 9, (batch, 64), device=device)
        loss = lambda: F.cross_entropy(model(x).reshape(-1, 9), y.reshape(-1))
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    elif name == "hallucination":
        model = Hallucination().to(device)
        x2, x3 = torch.randn(batch, 300, 100, device=device), torch.randn(batch, 300, 150, device=device)
        y = torch.randint(0, 60, (batch,), device=device)
        loss = lambda: model.loss(x2, x3, y)
        opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9, weight_decay=5e-4)
    else:
        raise SystemExit(f"unknown model {name!r}")
    return peer_step(model, opt, loss, compile_loss, device, dtype)


def on_device(device: str) -> None:
    """Refuse a device this torch cannot use, in one line."""
    if device == "cuda" and not torch.cuda.is_available():
        raise SystemExit("--device cuda: this torch sees no CUDA device (the CPU build, or no GPU)")


def peer_step(model, opt, loss, compile_loss: bool, device: str, dtype: str) -> Callable[[], torch.Tensor]:
    """One optimiser step of ``loss`` (a closure over the model's inputs, moved to ``device`` with the model
    and its optimiser state) under autocast to ``dtype``; torch.compile'd if asked."""
    model.train()
    if compile_loss:
        loss = torch.compile(loss)
    cast = torch.autocast(device_type=device, dtype=torch.bfloat16) if dtype == "bfloat16" else contextlib.nullcontext()

    def step():
        opt.zero_grad(set_to_none=True)
        with cast:
            value = loss()
        value.backward()
        opt.step()
        return value

    return step


def time_steps(step: Callable[[], torch.Tensor], steps: int, warmup: int, device: str) -> dict[str, float]:
    """samples/s-independent timings of ``steps`` steps after ``warmup``: wall seconds per step and the process's
    CPU time and minor faults per step (on CUDA between ``torch.cuda.synchronize()`` calls)."""
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    for _ in range(warmup):
        step()
    sync()
    r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
    for _ in range(steps):
        step()
    sync()
    dt, r1 = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
    return {
        "seconds": dt,
        "cpu_ms": 1e3 * ((r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)) / steps,
        "minor_faults_per_step": (r1.ru_minflt - r0.ru_minflt) / steps,
    }


def add_peer_args(ap: argparse.ArgumentParser) -> None:
    """The flags every peer takes: batch, steps, warm-up, compile, device, dtype."""
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--compile", action="store_true", help="torch.compile the forward and loss")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the step runs")
    ap.add_argument(
        "--dtype", choices=["float32", "bfloat16"], default="float32", help="autocast dtype of the step's compute"
    )


def record(args: argparse.Namespace, timing: dict[str, float], **extra) -> dict:
    """The peer's JSON line."""
    return {
        "impl": "torch-compile" if args.compile else "torch-eager",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "model": args.model,
        "batch": args.batch,
        "steps": args.steps,
        "device": torch.cuda.get_device_name() if args.device == "cuda" else "cpu",
        "dtype": args.dtype,
        **extra,
        "samples_per_s": args.steps * args.batch / timing["seconds"],
        "step_ms": 1e3 * timing["seconds"] / args.steps,
        "cpu_ms": timing["cpu_ms"],  # process CPU time per step, as benchmarks.train_step's
        "minor_faults_per_step": timing["minor_faults_per_step"],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=["restcn", "lstm", "hallucination"], default="restcn")
    add_peer_args(ap)
    args = ap.parse_args()
    on_device(args.device)
    step = make_step(args.model, args.batch, args.compile, args.device, args.dtype)
    print(json.dumps(record(args, time_steps(step, args.steps, args.warmup, args.device))))


if __name__ == "__main__":
    main()
