"""The one place where CLI flags become frozen configs (model, TrainConfig, DataConfig) and a Task.

Generic over the model registry (``jaxgest.models``): every registered model's own flags are
added once (``FLAGS`` of its module), a flag that the chosen ``--model`` does not have is an
error naming both, and ``build(args)`` converts the flags once into an ``Experiment``. Nothing
here branches on a model's name.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jaxgest import argtypes, models
from jaxgest.data import DataConfig, read_manifest
from jaxgest.errors import UserError
from jaxgest.steps import TrainConfig
from jaxgest.task import Task

SYNTHETIC = "synthetic"


class FlagError(UserError):
    """A flag or flag value that does not fit the chosen model or dataset."""


@dataclasses.dataclass(frozen=True)
class Experiment:
    """What the flags describe: the Task, its data and training configs, and a stage-wise init hook (or None)."""

    task: Task
    data: DataConfig
    train: TrainConfig
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None


# --------------------------------------------------------------------------- flags


def _model_flags() -> dict[str, list[tuple[str, models.Flag]]]:
    """flag name -> [(model, Flag)] over every registered model."""
    out: dict[str, list[tuple[str, models.Flag]]] = {}
    for name in models.names():
        for flag in models.get(name).FLAGS:
            out.setdefault(flag.name, []).append((name, flag))
    return out


def _fmt(value: Any) -> str:
    return "off" if value is False else "none" if value is None else f"'{value}'" if value == "" else str(value)


def _per_model_default(field: str) -> str:
    """'hallucination 0.001, lstm 0.001, restcn 0.01': a TrainConfig field's default for each model."""
    base = getattr(TrainConfig(), field)
    values = {m: models.get(m).train_defaults(models.get(m).Config()).get(field, base) for m in models.names()}
    return ", ".join(f"{m} {v}" for m, v in values.items())


def add_flags(p: argparse.ArgumentParser) -> None:
    """Flags shared by train / sweep: model (each model's own), data, loop."""
    g = p.add_argument_group("model", "flags after --model belong to the models named in their help; another model's flag is an error")
    g.add_argument("--model", default="restcn", choices=models.names(), help="recogniser to train (default: %(default)s)")
    for name, owners in _model_flags().items():
        flag = owners[0][1]
        defaults = ", ".join(f"{m} {_fmt(f.default)}" for m, f in owners)
        kw: dict[str, Any] = {"default": argparse.SUPPRESS, "help": f"{flag.help} (models {', '.join(m for m, _ in owners)}; default: {defaults})"}
        if flag.type is bool:
            kw["action"] = "store_true"
        else:
            kw.update(type=flag.type, metavar=flag.metavar, choices=flag.choices)
        g.add_argument(flag.option, **kw)
    g.add_argument("--freeze", default=None, metavar="PREFIX,...",
                   help="comma-separated parameter path prefixes that do not train, e.g. net3d or net3d/unit0 "
                        "(default: the model's; hallucination with --init_3d: net3d)")

    g = p.add_argument_group("data")
    g.add_argument("--data", default=SYNTHETIC, metavar="synthetic|DIR",
                   help="'synthetic' (built-in, built and cached on first use) or a shard dataset directory (default: %(default)s)")
    g.add_argument("--synthetic_samples", type=argtypes.positive_int, default=1800, metavar="N", help="size of the built-in synthetic set (default: %(default)s)")
    g.add_argument("--synthetic_seed", type=int, default=0, metavar="S", help="seed of the built-in synthetic set (default: %(default)s)")
    streams = ", ".join(f"{m} {','.join(models.get(m).STREAMS)}" for m in models.names())
    g.add_argument("--stream", default=None,
                   help=f"input stream(s), comma-separated (default: the model's, {streams}; a dataset with one stream: that one)")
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
                        "view normalisation (jaxgest.skeleton.align_view; default: off)")

    g = p.add_argument_group("training")
    g.add_argument("--steps", type=argtypes.positive_int, default=800, help="training steps (default: %(default)s, the quick start)")
    g.add_argument("--batch_size", type=argtypes.positive_int, default=64, metavar="B", help="training batch size (default: %(default)s)")
    g.add_argument("--seed", type=int, default=0, help="seed of initialisation, data order and dropout (default: %(default)s)")
    g.add_argument("--optimizer", default=None, choices=["sgd", "adam"], help=f"default per model: {_per_model_default('optimizer')}")
    g.add_argument("--lr", type=argtypes.positive_float, default=None,
                   help=f"initial learning rate, cut x0.1 on plateau (default per model: {_per_model_default('learning_rate')})")
    g.add_argument("--weight_decay", type=argtypes.nonnegative_float, default=None, help=f"default per model: {_per_model_default('weight_decay')}")
    g.add_argument("--eval_every", type=argtypes.positive_int, default=200, metavar="N", help="evaluate + checkpoint every N steps (default: %(default)s)")
    g.add_argument("--log_every", type=argtypes.positive_int, default=50, metavar="N", help="append to metrics.jsonl every N steps (default: %(default)s)")
    g.add_argument("--data_parallel", action="store_true", help="shard each batch over all devices (jax.sharding Mesh)")
    g.add_argument("--host_devices", type=argtypes.positive_int, default=None, metavar="N",
                   help="on CPU: split the machine into N XLA devices and shard each batch over them (implies "
                        "--data_parallel) (default: one per core for the LSTM when the batch divides, else 1)")
    g.add_argument("--no_progress", action="store_true", help="no progress bar")


def host_devices(args: argparse.Namespace) -> int:
    """--host_devices, or its default: one XLA device per core for a model that declares ``DEVICE_PER_CORE``."""
    if args.host_devices is not None:
        if args.host_devices < 1:
            raise FlagError(f"--host_devices must be >= 1, got {args.host_devices}")
        return args.host_devices
    from jaxgest import cpu

    per_core = getattr(models.get(args.model), "DEVICE_PER_CORE", False) and not args.data_parallel
    return cpu.devices_per_core(args.batch_size) if per_core else 1


def model_options(args: argparse.Namespace) -> dict[str, Any]:
    """The chosen model's flag values (its defaults where not given); another model's flag is a FlagError."""
    module = models.get(args.model)
    own = {f.name for f in module.FLAGS}
    foreign = sorted(n for n in _model_flags() if n not in own and hasattr(args, n))
    if foreign:
        raise FlagError(f"--{foreign[0]} is not a flag of --model {args.model} "
                        f"(its flags: {', '.join(f.option for f in module.FLAGS)})")
    return {f.name: getattr(args, f.name, f.default) for f in module.FLAGS}


# --------------------------------------------------------------------------- data


def resolve_data_path(args: argparse.Namespace) -> Path:
    """The dataset directory; builds (once) and caches the synthetic set."""
    if args.data == SYNTHETIC:
        from jaxgest import synthetic

        return synthetic.ensure_dataset(num_samples=args.synthetic_samples, seed=args.synthetic_seed, progress=not args.no_progress)
    path = Path(args.data)
    if not (path / "manifest.json").exists():
        raise FlagError(f"--data {path}: not a dataset directory (no manifest.json); convert with python -m data_prep.*")
    return path


def default_split(splits: list[str], kind: str) -> str:
    """xsub_<kind>, else <kind>, else the first split ending in <kind>."""
    for preferred in (f"xsub_{kind}", kind):
        if preferred in splits:
            return preferred
    matches = [s for s in splits if s.endswith(kind)]
    if not matches:
        raise FlagError(f"no *{kind} split in the dataset (splits: {splits}); pass --{kind}_split")
    return matches[0]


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


def resolve_streams(args: argparse.Namespace, manifest: dict[str, Any], path: Path) -> tuple[str, ...]:
    """--stream, or the model's default streams, checked against the dataset (its only stream where it has one)."""
    available = list(manifest["streams"])
    if args.stream:
        streams = tuple(s for s in args.stream.split(",") if s)
    else:
        streams = tuple(models.get(args.model).STREAMS)
        if len(available) == 1 and len(streams) == 1 and streams[0] not in available:
            print(f"stream {available[0]!r} (the dataset's only one)", file=sys.stderr)
            return (available[0],)
    missing = [s for s in streams if s not in available]
    if missing:
        given = "--stream" if args.stream else f"--model {args.model}'s default streams"
        raise FlagError(f"{given}: {path / 'manifest.json'} has no stream {', '.join(map(repr, missing))}; "
                        f"its streams: {', '.join(available)} (pass --stream)")
    return streams


# --------------------------------------------------------------------------- the experiment


def build(args: argparse.Namespace) -> Experiment:
    """Flags -> Experiment (Task, DataConfig, TrainConfig, init hook), converted once."""
    module = models.get(args.model)
    options = model_options(args)
    path = resolve_data_path(args)
    manifest = read_manifest(path)
    splits = list(manifest["splits"])
    data_cfg = DataConfig(
        path=str(path),
        streams=resolve_streams(args, manifest, path),
        train_split=args.train_split or default_split(splits, "train"),
        test_split=args.test_split or default_split(splits, "test"),
        val_split=args.val_split,
        standardize=not args.no_standardize,
        align_3d=args.align_3d,
    )
    freeze = tuple(f for f in args.freeze.split(",") if f) if args.freeze is not None else None
    frame_shapes = {s: tuple(manifest["streams"][s]["shape"][1:]) for s in data_cfg.streams}
    task = module.build(options, num_classes=len(manifest["classes"]), streams=data_cfg.streams, freeze=freeze,
                        frame_shapes=frame_shapes)
    overrides = dict(module.train_defaults(task.config))
    for flag, field in (("optimizer", "optimizer"), ("lr", "learning_rate"), ("weight_decay", "weight_decay")):
        if getattr(args, flag) is not None:
            overrides[field] = getattr(args, flag)
    if freeze is not None:
        overrides["freeze"] = freeze
    frames, why = (args.frames, "--frames") if args.frames is not None else default_frames(manifest, args.data == SYNTHETIC)
    if frames < 1:
        raise FlagError(f"--frames must be >= 1, got {frames}")
    print(f"T = {frames} frames ({why})", file=sys.stderr)  # also in WORKDIR/run.json as train_config.frames
    parallel = args.data_parallel or host_devices(args) > 1
    train_cfg = TrainConfig(steps=args.steps, batch_size=args.batch_size, frames=frames, seed=args.seed,
                            eval_every=args.eval_every, log_every=args.log_every, data_parallel=parallel, **overrides)
    init = getattr(module, "init_params", None)
    return Experiment(task, data_cfg, train_cfg, init(task.config, data_cfg) if init else None)
