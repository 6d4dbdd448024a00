"""The one place where CLI flags become frozen configs (ModelConfig, TrainConfig, DataConfig) and a Task.

Every experiment script shares these flags; ``build(args)`` converts them once, and
``task_from_record(run_record)`` rebuilds the same Task from a workdir's run.json.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any, Callable

from jaxgest.train import DataConfig, Task, TrainConfig

SYNTHETIC = "synthetic"

# Per-model defaults that differ from TrainConfig's (the Res-TCN recipe).
MODEL_TRAIN_DEFAULTS: dict[str, dict[str, Any]] = {
    "restcn": {},
    "hallucination": {"learning_rate": 1e-3, "nesterov": False, "weight_decay": 5e-4},
    "lstm": {"optimizer": "adam", "learning_rate": 1e-3, "crop": "start"},
}
MODEL_STREAM_DEFAULTS = {"restcn": ("x3d",), "hallucination": ("x2d", "x3d"), "lstm": ("openpose",)}


def _per_model(field: str) -> str:
    """'restcn 0.01, hallucination 0.001, lstm 0.001': a TrainConfig field's default for each model."""
    base = getattr(TrainConfig(), field)
    return ", ".join(f"{m} {MODEL_TRAIN_DEFAULTS[m].get(field, base)}" for m in MODEL_TRAIN_DEFAULTS)


def add_flags(p: argparse.ArgumentParser) -> None:
    """Flags shared by train / sweep: model, data, loop."""
    g = p.add_argument_group("model")
    g.add_argument("--model", default="restcn", choices=sorted(MODEL_STREAM_DEFAULTS), help="recogniser to train (default %(default)s)")
    g.add_argument("--dropout", type=float, default=None, help="dropout rate (default: Res-TCN and hallucination 0.5, LSTM 0)")
    g.add_argument("--l1", type=float, default=1e-4, help="L1 weight on conv kernels, not biases (Res-TCN; default %(default)s)")
    g.add_argument("--split_residual", action="store_true", help="Res-TCN units with two parallel half-width branches")
    g.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"],
                   help="compute dtype; parameters stay float32 (default %(default)s; bfloat16 is for GPUs)")
    g.add_argument("--hidden", type=int, default=128, metavar="H", help="LSTM hidden size (default %(default)s)")
    g.add_argument("--layers", type=int, default=1, metavar="N", help="LSTM layers (default %(default)s)")
    g.add_argument("--loss_weights", default="", metavar="NAME=V,...",
                   help="hallucination loss weights over the defaults a=5,b=1,g=1,d=1,p=2,e=2, e.g. a=10,p=1")
    g.add_argument("--hal_layer", default="final", help="hallucination loss layer: final or unit0..unit8 (default %(default)s)")
    g.add_argument("--hal_reduction", default="frame_mean", choices=["frame_mean", "sum"],
                   help="hallucination loss: squared norm per frame averaged over frames, or summed as the torch "
                        "reference does (default %(default)s)")
    g.add_argument("--init_2d", default=None, metavar="WORKDIR", help="run of a trained 2D Res-TCN: initialises net2d and hal")
    g.add_argument("--init_3d", default=None, metavar="WORKDIR", help="run of a trained 3D Res-TCN: initialises net3d")
    g.add_argument("--freeze", default=None, metavar="PREFIX,...",
                   help="comma-separated parameter path prefixes that do not train, e.g. net3d or net3d/unit0 "
                        "(default: net3d for hallucination with --init_3d, else nothing)")

    g = p.add_argument_group("data")
    g.add_argument("--data", default=SYNTHETIC, metavar="synthetic|DIR",
                   help="'synthetic' (built-in, built and cached on first use) or a shard dataset directory (default %(default)s)")
    g.add_argument("--synthetic_samples", type=int, default=1800, metavar="N", help="size of the built-in synthetic set (default %(default)s)")
    g.add_argument("--synthetic_seed", type=int, default=0, metavar="S", help="seed of the built-in synthetic set (default %(default)s)")
    g.add_argument("--stream", default=None,
                   help="input stream(s), comma-separated (default per model: restcn x3d, hallucination x2d,x3d, lstm openpose)")
    g.add_argument("--train_split", default=None, metavar="SPLIT",
                   help="default: xsub_train, else train, else the dataset's first *train split")
    g.add_argument("--test_split", default=None, metavar="SPLIT", help="default: xsub_test, else test, else the first *test split")
    g.add_argument("--val_split", default=None, metavar="SPLIT", help="split that drives reduce-on-plateau (default: the test split)")
    g.add_argument("--frames", type=int, default=None, metavar="T",
                   help="pad/crop every sequence to T frames (default: the dataset manifest's info.frames, the longest if "
                        "it is a [min, max] range; else 128 for the built-in synthetic set, 300 otherwise)")
    g.add_argument("--no_standardize", action="store_true", help="feed raw features (no per-feature standardisation)")
    g.add_argument("--align_3d", action="store_true",
                   help="rotate (T, M, 25, 3) NTU-25 3D streams into each sample's body-centred frame, the usual NTU "
                        "view normalisation (jaxgest.skeleton.align_view; default off)")

    g = p.add_argument_group("training")
    g.add_argument("--steps", type=int, default=800, help="training steps (default %(default)s: the quick start, ~0.9+ on synthetic xsub)")
    g.add_argument("--batch_size", type=int, default=64, metavar="B", help="training batch size (default %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="seed of initialisation, data order and dropout (default %(default)s)")
    g.add_argument("--optimizer", default=None, choices=["sgd", "adam"], help=f"default per model: {_per_model('optimizer')}")
    g.add_argument("--lr", type=float, default=None,
                   help=f"initial learning rate, cut x0.1 on plateau (default per model: {_per_model('learning_rate')})")
    g.add_argument("--weight_decay", type=float, default=None, help=f"default per model: {_per_model('weight_decay')}")
    g.add_argument("--eval_every", type=int, default=200, metavar="N", help="evaluate + checkpoint every N steps (default %(default)s)")
    g.add_argument("--log_every", type=int, default=50, metavar="N", help="append to metrics.jsonl every N steps (default %(default)s)")
    g.add_argument("--data_parallel", action="store_true", help="shard each batch over all devices (jax.sharding Mesh)")
    g.add_argument("--host_devices", type=int, default=1, metavar="N",
                   help="on CPU: split the machine into N XLA devices and shard each batch over them (implies "
                        "--data_parallel; one per core is fastest for the LSTM, see docs/ONLINE.md) (default %(default)s)")
    g.add_argument("--no_progress", action="store_true", help="no progress bar")


def resolve_data_path(args: argparse.Namespace) -> Path:
    """The dataset directory; builds (once) and caches the synthetic set."""
    if args.data == SYNTHETIC:
        from jaxgest import synthetic

        return synthetic.ensure_dataset(num_samples=args.synthetic_samples, seed=args.synthetic_seed, progress=not args.no_progress)
    path = Path(args.data)
    if not (path / "manifest.json").exists():
        raise SystemExit(f"--data {path}: not a dataset directory (no manifest.json); convert with python -m data_prep.*")
    return path


def _default_split(splits: list[str], kind: str) -> str:
    for preferred in (f"xsub_{kind}", kind):
        if preferred in splits:
            return preferred
    matches = [s for s in splits if s.endswith(kind)]
    if not matches:
        raise SystemExit(f"no *{kind} split in the dataset (splits: {splits}); pass --{kind}_split")
    return matches[0]


def build(args: argparse.Namespace) -> tuple[Task, DataConfig, TrainConfig]:
    """Flags -> (Task, DataConfig, TrainConfig), converted once."""
    path = resolve_data_path(args)
    manifest = json.loads((path / "manifest.json").read_text())
    streams = tuple(args.stream.split(",")) if args.stream else MODEL_STREAM_DEFAULTS[args.model]
    splits = list(manifest["splits"])
    data_cfg = DataConfig(
        path=str(path),
        streams=streams,
        train_split=args.train_split or _default_split(splits, "train"),
        test_split=args.test_split or _default_split(splits, "test"),
        val_split=args.val_split,
        standardize=not args.no_standardize,
        align_3d=args.align_3d,
    )
    overrides = dict(MODEL_TRAIN_DEFAULTS[args.model])
    for flag, field in (("optimizer", "optimizer"), ("lr", "learning_rate"), ("weight_decay", "weight_decay")):
        if getattr(args, flag) is not None:
            overrides[field] = getattr(args, flag)
    if args.freeze is not None:
        overrides["freeze"] = tuple(f for f in args.freeze.split(",") if f)
    frames, why = (args.frames, "--frames") if args.frames is not None else default_frames(manifest, args.data == SYNTHETIC)
    if frames < 1:
        raise SystemExit(f"--frames must be >= 1, got {frames}")
    print(f"T = {frames} frames ({why})", file=sys.stderr)  # also in WORKDIR/run.json as train_config.frames
    train_cfg = TrainConfig(
        steps=args.steps, batch_size=args.batch_size, frames=frames, seed=args.seed, eval_every=args.eval_every,
        log_every=args.log_every, data_parallel=args.data_parallel or args.host_devices > 1, **overrides,
    )
    features = {s: _feature_size(manifest, s) for s in streams}
    task = MODEL_BUILDERS[args.model](args, len(manifest["classes"]), streams, features)
    if args.model == "hallucination" and "freeze" not in overrides:
        train_cfg = dataclasses.replace(train_cfg, freeze=tuple(getattr(task.config, "default_freeze", ())))
    return task, data_cfg, train_cfg


def default_frames(manifest: dict[str, Any], builtin_synthetic: bool) -> tuple[int, str]:
    """T when --frames is not given, and why: the manifest's ``info.frames`` hint (int, or the max of [min, max])."""
    hint = manifest.get("info", {}).get("frames")
    count = lambda v: type(v) is int and v >= 1  # not bool, not float
    if count(hint):
        return hint, "the manifest's info.frames"
    if isinstance(hint, list) and len(hint) == 2 and all(map(count, hint)) and hint[0] <= hint[1]:
        return hint[1], f"the longest of the manifest's info.frames {hint}"
    if builtin_synthetic:
        return 128, "the built-in synthetic set's default"
    return 300, "the default for real data, as in Kim & Reiter"


def _feature_size(manifest: dict[str, Any], stream: str) -> int:
    shape = manifest["streams"][stream]["shape"][1:]
    if stream == "openpose":
        return 100
    n = 1
    for s in shape:
        n *= int(s)
    return n


def _restcn(args: argparse.Namespace, num_classes: int, streams: tuple[str, ...], features: dict[str, int]) -> Task:
    from jaxgest.models import res_tcn

    cfg = res_tcn.ResTCNConfig(
        num_classes=num_classes,
        dropout=0.5 if args.dropout is None else args.dropout,
        split_residual=args.split_residual,
        dtype=args.dtype,
    )
    return res_tcn.task(cfg, streams[0], l1_weight=args.l1)


def _hallucination_config(name: str) -> Callable:
    """A hook of experiments/hallucination_config.py, imported on first use."""
    def call(*a):
        from experiments import hallucination_config

        return getattr(hallucination_config, name)(*a)
    return call


def _lstm_config(name: str) -> Callable:
    """A hook of experiments/lstm_config.py, imported on first use."""
    def call(*a):
        from experiments import lstm_config

        return getattr(lstm_config, name)(*a)
    return call


MODEL_BUILDERS: dict[str, Callable[..., Task]] = {
    "restcn": _restcn, "hallucination": _hallucination_config("build_task"), "lstm": _lstm_config("build_task"),
}


def task_from_record(record: dict[str, Any]) -> Task:
    """Rebuild the Task of a finished or running workdir from its run.json."""
    name = record["task"]
    if name == "restcn":
        from jaxgest.models import res_tcn

        mc = dict(record["model_config"])
        mc["units"] = tuple(tuple(u) for u in mc["units"])
        return res_tcn.task(res_tcn.ResTCNConfig(**mc), record["data_config"]["streams"][0], l1_weight=record["weights"]["l1"])
    if name in RECORD_BUILDERS:
        return RECORD_BUILDERS[name](record)
    raise ValueError(f"run.json names unknown task {name!r}")


RECORD_BUILDERS: dict[str, Callable[[dict[str, Any]], Task]] = {
    "hallucination": _hallucination_config("task_from_record"), "lstm": _lstm_config("task_from_record"),
}

# model name -> function(args) returning an ``init_params(variables) -> variables`` hook or None
INIT_BUILDERS: dict[str, Callable[[argparse.Namespace], Any]] = {"hallucination": _hallucination_config("init_params")}


def init_params_for(args: argparse.Namespace):
    """Stage-wise initialisation hook for train_and_evaluate (e.g. hallucination from trained runs)."""
    builder = INIT_BUILDERS.get(args.model)
    return builder(args) if builder else None
