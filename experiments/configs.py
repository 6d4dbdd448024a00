"""The one place where CLI flags become frozen configs (model, TrainConfig, DataConfig) and a Task.

Generic over the model registry (``jaxgest.models``): every registered model's own flags are
added once (``FLAGS`` of its spec, which imports no JAX: building the parser and ``--help`` stay
fast; JAX loads in ``build``), a flag that the chosen ``--model`` does not have is an
error naming both, and ``build(args)`` converts the flags once into an ``Experiment``. Nothing
here branches on a model's name. A flag's default: ``experiments.settings``; ``--config``: ``experiments.config_file``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from experiments import multistream, settings
from jaxgest import argtypes, models
from jaxgest.data import synthetic
from jaxgest.data.pipeline import DataConfig, layout_hint
from jaxgest.data.reader import read_manifest
from jaxgest.errors import UserError
from jaxgest.training import config as budget_lib
from jaxgest.training.config import CROPS, OPTIMIZERS, SCHEDULES, TrainConfig

if TYPE_CHECKING:
    from jaxgest.models.task import Task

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
    budget: dict[str, Any] | None = None  # the budget rule's inputs and outputs (run.json ``budget``)


# --------------------------------------------------------------------------- flags


def _model_flags() -> dict[str, list[tuple[str, models.Flag]]]:
    """flag name -> [(model, Flag)] over every registered model."""
    out: dict[str, list[tuple[str, models.Flag]]] = {}
    for name in models.names():
        for flag in models.spec(name).FLAGS:
            out.setdefault(flag.name, []).append((name, flag))
    return out


def _devices_text() -> str:
    """--host_devices's default: models.default_host_devices."""
    per_core = [m for m in models.names() if models.spec(m).DEVICE_PER_CORE]
    return f"one per core for {', '.join(per_core)} when the batch divides over them, else 1" if per_core else "1"


def add_flags(p: argparse.ArgumentParser) -> None:
    """Flags shared by train / sweep: model (each model's own), data, loop."""
    p.add_argument(
        "--config",
        default=None,
        metavar="RUN_DIR|FILE",
        help="take the flags of a run (RUN_DIR or RUN_DIR/run.json: repeat it; a sweep's directory too) "
        "or of a JSON file "
        '{"flag": value, ...}; a flag given on the command line wins (a new --model drops the '
        "file's model flags, --epochs its --steps) (default: none)",
    )
    p.add_argument(
        "--recipe",
        default="default",
        choices=sorted(settings.RECIPES),
        help="named settings for every flag not given: 'thesis' (the Kim & Reiter recipe, exactly: docs/THESIS.md) or "
        "'default' (the measured winner, docs/RECIPES.md) (default: %(default)s)",
    )
    _add_model_flags(p)
    _add_data_flags(p)
    _add_training_flags(p)


def _add_model_flags(p: argparse.ArgumentParser) -> None:
    """--model, and every registered model's own flags (another model's flag is an error: model_options)."""
    g = p.add_argument_group(
        "model", "flags after --model belong to the models named in their help; another model's flag is an error"
    )
    g.add_argument(
        "--model", default="restcn", choices=models.names(), help="recogniser to train (default: %(default)s)"
    )
    for _name, owners in _model_flags().items():
        flag = owners[0][1]
        names = [m for m, _ in owners]
        kw: dict[str, Any] = {
            "default": argparse.SUPPRESS,
            "help": f"{flag.help} (models {', '.join(names)}; default: {settings.default_help(_name, names)})",
        }
        if flag.type is bool:
            kw["action"] = "store_true"
        else:
            kw.update(type=flag.type, metavar=flag.metavar, choices=flag.choices)
        g.add_argument(flag.option, **kw)
    g.add_argument(
        "--freeze",
        default=None,
        metavar="PREFIX,...",
        help="comma-separated parameter path prefixes that do not train, e.g. net3d or net3d/unit0 "
        "(default: the model's; hallucination with --init_3d: net3d)",
    )


def _add_data_flags(p: argparse.ArgumentParser) -> None:
    """Where the data comes from and how it becomes features."""
    g = p.add_argument_group("data")
    g.add_argument(
        "--data",
        default=SYNTHETIC,
        metavar="synthetic|DIR",
        help="'synthetic' (built-in, built and cached on first use) or a shard dataset directory "
        "(default: %(default)s)",
    )
    g.add_argument(
        "--synthetic_samples",
        type=argtypes.positive_int,
        default=synthetic.NUM_SAMPLES,
        metavar="N",
        help="size of the built-in synthetic set (default: %(default)s)",
    )
    g.add_argument(
        "--synthetic_seed",
        type=int,
        default=0,
        metavar="S",
        help="seed of the built-in synthetic set (default: %(default)s)",
    )
    streams = ", ".join(f"{m} {','.join(models.spec(m).STREAMS)}" for m in models.names())
    g.add_argument(
        "--stream",
        default=None,
        help=f"input stream(s), comma-separated (default: the model's, {streams}; a dataset with one stream: that one)",
    )
    g.add_argument(
        "--train_split",
        default=None,
        metavar="SPLIT",
        help="default: xsub_train, else train, else the dataset's first *train split",
    )
    g.add_argument(
        "--test_split", default=None, metavar="SPLIT", help="default: xsub_test, else test, else the first *test split"
    )
    g.add_argument(
        "--val_split",
        default=None,
        metavar="SPLIT",
        help="a split for validation (reduce-on-plateau, the best checkpoint, a sweep's ranking); 'test': the test "
        "split, labelled so in the results (default: none: carved out of the training split by --val_fraction, "
        "and where that is 0, as in recipe thesis, the test split)",
    )
    g.add_argument(
        "--val_fraction",
        type=argtypes.fraction,
        default=None,
        metavar="F",
        help=settings.with_default(
            "val_fraction",
            "fraction of the training split held out for validation: whole subjects when the samples have a "
            "subject field, else per class; seeded by --val_seed",
        ),
    )
    g.add_argument(
        "--val_by",
        default=settings.field_default(DataConfig, "val_by"),
        choices=["auto", "subject", "class"],
        help=settings.with_default("val_by", "how to carve it"),
    )
    g.add_argument(
        "--val_seed",
        type=int,
        default=settings.field_default(DataConfig, "val_seed"),
        metavar="S",
        help=settings.with_default("val_seed", "seed of the carved validation split"),
    )
    g.add_argument(
        "--frames",
        type=int,
        default=None,
        metavar="T",
        help="pad/crop every sequence to T frames (default: the dataset manifest's info.frames, the longest if "
        f"it is a [min, max] range; else {TrainConfig.frames})",
    )
    g.add_argument(
        "--no_standardize",
        dest="standardize",
        action="store_false",
        default=None,
        help="feed the features without the dataset-wide per-feature standardisation",
    )
    g.add_argument(
        "--standardize",
        dest="standardize",
        action="store_true",
        default=None,
        help=settings.with_default("standardize", "standardise every feature with the training split's mean and std"),
    )
    g.add_argument(
        "--center",
        default=None,
        choices=["none", "sample", "frame"],
        help=settings.with_default(
            "center", "centre each sample on its root joint: its mean over the sample, or per frame"
        ),
    )
    g.add_argument(
        "--body_rotate",
        dest="body_rotate",
        action="store_true",
        default=None,
        help=settings.with_default(
            "body_rotate", "rotate each sample into its body frame (3D: up and side bones; 2D: shoulders horizontal)"
        ),
    )
    g.add_argument("--no_body_rotate", dest="body_rotate", action="store_false", default=None, help="do not")
    g.add_argument(
        "--body_scale",
        dest="body_scale",
        action="store_true",
        default=None,
        help=settings.with_default("body_scale", "divide each sample by its scale bone's mean length"),
    )
    g.add_argument("--no_body_scale", dest="body_scale", action="store_false", default=None, help="do not")
    g.add_argument(
        "--layout",
        default=None,
        metavar="NAME",
        help="joint layout of the stream (NTU25, MSR20, BODY_25, COCO, OPENPOSE50, HAND21) for the normalisation "
        "and flip (default: the manifest's layout hint, else by joint count)",
    )
    g.add_argument(
        "--root",
        type=argtypes.nonnegative_int,
        default=None,
        metavar="J",
        help="root joint index (default: the layout's)",
    )
    for bone in ("up", "side", "scale"):
        g.add_argument(
            f"--{bone}_bone",
            default=None,
            metavar="A,B",
            help=f"the {bone} bone, from joint A to B (default: the layout's)",
        )
    g.add_argument(
        "--modality",
        default=settings.field_default(DataConfig, "modality"),
        type=multistream.modality_flag,
        metavar="M[,M...]",
        help=settings.with_default(
            "modality",
            "the input as joints, bones (joint minus parent), joint motion (next frame minus this one) or "
            "bone motion (joint, bone, motion, bone_motion), after the normalisation; several, comma-separated "
            "(experiments.train only): one run per modality in WORKDIR/<modality>/ and their score fusion "
            "in WORKDIR (--fusion_weights)",
        ),
    )
    g.add_argument(
        "--parents",
        default=None,
        metavar="P0,P1,...",
        help="kinematic tree for bones when no known layout has the stream's joints: parents[j] = the joint j "
        "hangs from, the root its own parent (default: the layout's)",
    )
    g.add_argument(
        "--align_3d",
        action="store_true",
        help=settings.with_default(
            "align_3d",
            "rotate (T, M, 25, 3) NTU-25 3D streams into each sample's body-centred frame, the usual NTU "
            "view normalisation (jaxgest.skeleton.layouts.align_view)",
        ),
    )


def _add_training_flags(p: argparse.ArgumentParser) -> None:
    """The budget, the optimiser and schedule, the augmentation, evaluation and devices."""
    g = p.add_argument_group("training")
    g.add_argument(
        "--steps",
        type=argtypes.positive_int,
        default=None,
        help=settings.with_default(
            "steps", "training steps; --steps or --epochs replaces the recipe's budget (docs/RECIPES.md)"
        ),
    )
    g.add_argument(
        "--epochs",
        type=argtypes.positive_float,
        default=None,
        metavar="E",
        help=settings.with_default(
            "epochs",
            "training budget in epochs of the training split left after carving the validation; given, "
            "it has no floor unless --min_steps is given too",
        ),
    )
    g.add_argument(
        "--min_steps",
        type=argtypes.nonnegative_int,
        default=None,
        metavar="N",
        help=settings.with_default("min_steps", "the budget's floor: a small set trains at least N steps (0: none)"),
    )
    g.add_argument(
        "--batch_size",
        type=argtypes.positive_int,
        default=None,
        metavar="B",
        help=settings.with_default("batch_size", "training batch size"),
    )
    g.add_argument(
        "--early_stop_patience",
        type=argtypes.nonnegative_int,
        default=None,
        metavar="STEPS",
        help=settings.with_default(
            "early_stop_patience",
            "stop when neither the validation accuracy nor its loss improved for STEPS steps, and end on "
            "the best-validation checkpoint; 0: off",
        ),
    )
    g.add_argument(
        "--refit",
        default=None,
        choices=["auto", "on", "off"],
        help=settings.with_default(
            "refit",
            "with a carved validation: train on the rest (WORKDIR/select/) for its step count, then again on the "
            f"whole training split for as many epochs, which is the result; auto: on below {budget_lib.REFIT_BELOW} "
            "training clips",
        ),
    )
    g.add_argument(
        "--seed",
        type=argtypes.seed,
        default=TrainConfig.seed,
        help=settings.with_default("seed", "seed of initialisation, data order and dropout"),
    )
    g.add_argument(
        "--optimizer",
        default=None,
        choices=OPTIMIZERS,
        help=settings.with_default("optimizer", "the optimiser"),
    )
    g.add_argument(
        "--schedule",
        default=None,
        choices=SCHEDULES,
        help=settings.with_default(
            "schedule",
            "learning-rate schedule: reduce-on-plateau, per-step cosine, step decay at --decay_steps, constant",
        ),
    )
    g.add_argument(
        "--warmup_steps",
        type=argtypes.nonnegative_int,
        default=None,
        metavar="N",
        help=settings.with_default("warmup_steps", "linear warmup steps"),
    )
    g.add_argument(
        "--decay_steps",
        type=argtypes.step_list,
        default=None,
        metavar="S,S",
        help=settings.with_default("decay_steps", "step schedule: steps where the learning rate is multiplied by 0.1"),
    )
    g.add_argument(
        "--clip_norm",
        type=argtypes.positive_float,
        default=None,
        metavar="N",
        help=settings.with_default("clip_norm", "clip gradients to this global norm"),
    )
    g.add_argument(
        "--plateau_patience",
        type=argtypes.positive_int,
        default=None,
        metavar="N",
        help=settings.with_default("plateau_patience", "evaluations without improvement before x0.1"),
    )
    g.add_argument(
        "--plateau_patience_epochs",
        type=argtypes.positive_float,
        default=None,
        metavar="E",
        help=settings.with_default("plateau_patience_epochs", "the same patience in epochs instead"),
    )
    g.add_argument(
        "--augment",
        default=None,
        metavar="OPS",
        help=settings.with_default(
            "augment",
            "augmentation inside the train step: comma-separated from rotate, scale, shear, translate, jitter, "
            "crop_resize, joint_drop, flip; 'default' (3D: rotate,scale; 2D: rotate,scale,translate,joint_drop) or "
            "'none'",
        ),
    )
    g.add_argument(
        "--augment_pairing",
        default=None,
        choices=("projected", "independent"),
        help=settings.with_default(
            "augment_pairing",
            "a 2D stream that is the projection of a 3D one (the hallucination net's x2d with x3d): 'projected' "
            "augments it by the projection of the 3D stream's transform (one transform per sample), 'independent' "
            "gives each stream its own draws",
        ),
    )
    g.add_argument(
        "--learning_rate",
        "--lr",
        type=argtypes.positive_float,
        default=None,
        metavar="LR",
        help=settings.with_default("learning_rate", "initial learning rate, cut x0.1 on plateau"),
    )
    g.add_argument(
        "--weight_decay",
        type=argtypes.nonnegative_float,
        default=None,
        help=settings.with_default("weight_decay", "L2 weight decay (adamw: decoupled)"),
    )
    g.add_argument(
        "--eval_every",
        type=argtypes.positive_int,
        default=TrainConfig.eval_every,
        metavar="N",
        help=settings.with_default("eval_every", "evaluate + checkpoint every N steps"),
    )
    g.add_argument(
        "--crop",
        default=None,
        choices=CROPS,
        help="a training sequence longer than --frames: a random / first / middle window of --frames frames, "
        "or uniform: one frame at a random place in each of --frames equal segments (PYSKL's "
        "UniformSample: the whole sequence at a lower frame rate; evaluation then takes the segments' "
        "middles, --test_clips other places) (default: "
        f"{settings.default_help('crop')})",
    )
    g.add_argument(
        "--test_clips",
        type=argtypes.positive_int,
        default=TrainConfig.test_clips,
        metavar="N",
        help=settings.with_default(
            "test_clips",
            "multi-clip testing: average each test sample's class probabilities over N uniformly placed "
            "windows of --frames frames (a sequence that fits is seen whole, once); a protocol difference, "
            "recorded in results.json; the validation evaluations use one",
        ),
    )
    g.add_argument(
        "--log_every",
        type=argtypes.positive_int,
        default=TrainConfig.log_every,
        metavar="N",
        help=settings.with_default("log_every", "append to metrics.jsonl every N steps"),
    )
    g.add_argument("--data_parallel", action="store_true", help="shard each batch over all devices (jax.sharding Mesh)")
    g.add_argument(
        "--host_devices",
        type=argtypes.positive_int,
        default=None,
        metavar="N",
        help="on CPU: split the machine into N XLA devices and shard each batch over them (implies "
        "--data_parallel); faster for the LSTM on an idle multi-core machine, slower beside other work (default: "
        f"{_devices_text()})",
    )
    g.add_argument("--no_progress", action="store_true", help="no progress bar")


def host_devices(args: argparse.Namespace) -> int:
    """--host_devices, or its default: one XLA device per core for a model that declares ``DEVICE_PER_CORE``."""
    if args.host_devices is not None:
        if args.host_devices < 1:
            raise FlagError(f"--host_devices must be >= 1, got {args.host_devices}")
        return args.host_devices
    batch = args.batch_size if args.batch_size is not None else 64  # the rule's batch is a power of two >= 16
    return 1 if args.data_parallel else models.default_host_devices(args.model, batch)


def model_options(args: argparse.Namespace) -> dict[str, Any]:
    """The chosen model's flag values (its defaults where not given); another model's flag is a FlagError."""
    spec = models.spec(args.model)
    own = {f.name for f in spec.FLAGS}
    foreign = sorted(n for n in _model_flags() if n not in own and hasattr(args, n))
    if foreign:
        raise FlagError(
            f"--{foreign[0]} is not a flag of --model {args.model} "
            f"(its flags: {', '.join(f.option for f in spec.FLAGS)})"
        )
    return {f.name: getattr(args, f.name, f.default) for f in spec.FLAGS}


# --------------------------------------------------------------------------- data


def resolve_data_path(args: argparse.Namespace) -> Path:
    """The dataset directory; builds (once) and caches the synthetic set."""
    if args.data == SYNTHETIC:
        return synthetic.ensure_dataset(
            num_samples=args.synthetic_samples, seed=args.synthetic_seed, progress=not args.no_progress
        )
    path = Path(args.data)
    if not (path / "manifest.json").exists():
        raise FlagError(
            f"--data {path}: not a dataset directory (no manifest.json); convert with python -m data_prep.*"
        )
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


def default_frames(manifest: dict[str, Any]) -> tuple[int, str]:
    """T when --frames is not given, and why: the manifest's ``info.frames`` hint (int, or the max of [min, max]; the
    built-in synthetic set has one), else TrainConfig's."""
    hint = manifest.get("info", {}).get("frames")
    count = lambda v: type(v) is int and v >= 1  # not bool, not float
    if count(hint):
        return hint, "the manifest's info.frames"
    if isinstance(hint, list) and len(hint) == 2 and all(map(count, hint)) and hint[0] <= hint[1]:
        return hint[1], f"the longest of the manifest's info.frames {hint}"
    return TrainConfig.frames, "the default for real data, as in Kim & Reiter"


def resolve_streams(args: argparse.Namespace, manifest: dict[str, Any], path: Path) -> tuple[str, ...]:
    """--stream, or the model's default streams, checked against the dataset (its only stream where it has one)."""
    available = list(manifest["streams"])
    if args.stream:
        streams = tuple(s for s in args.stream.split(",") if s)
    else:
        streams = tuple(models.spec(args.model).STREAMS)
        # a confidence stream (info.confidence: {stream: its confidences}) rides beside its points: not an input
        aux = set((manifest.get("info", {}).get("confidence") or {}).values())
        inputs = [s for s in available if s not in aux]
        if len(inputs) == 1 and len(streams) == 1 and streams[0] not in available:
            print(f"stream {inputs[0]!r} (the dataset's only one)", file=sys.stderr)
            return (inputs[0],)
    missing = [s for s in streams if s not in available]
    if missing:
        given = "--stream" if args.stream else f"--model {args.model}'s default streams"
        raise FlagError(
            f"{given}: {path / 'manifest.json'} has no stream {', '.join(map(repr, missing))}; "
            f"its streams: {', '.join(available)} (pass --stream)"
        )
    return streams


# --------------------------------------------------------------------------- the experiment


def _parents(text: str | None) -> tuple[int, ...] | None:
    if text is None:
        return None
    try:
        parents = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise FlagError(f"--parents: expected joint indices separated by commas, got {text!r}") from None
    if not parents or min(parents) < 0:
        raise FlagError(f"--parents: expected non-negative joint indices, got {text!r}")
    return parents


def _pair(text: str | None, flag: str) -> tuple[int, int] | None:
    if text is None:
        return None
    try:
        a, b = (int(v) for v in text.split(","))
    except ValueError:
        raise FlagError(f"--{flag} takes two joint indices A,B, got {text!r}") from None
    return a, b


def augment_ops(text: str, dims: set[int]) -> tuple[str, ...]:
    """--augment's ops: 'none', 'default' (per stream kind) or a comma-separated list."""
    from jaxgest.training import augment

    if text == "none":
        return ()
    if text == "default":
        return augment.default_ops(dims)
    ops = tuple(o for o in text.split(",") if o)
    unknown = [o for o in ops if o not in augment.OPS]
    if unknown:
        raise FlagError(f"--augment: unknown {unknown} (known: {', '.join(augment.OPS)}, or default / none)")
    return ops


def _one_modality(text: str) -> str:
    """A run's one modality; several are experiments.train's multi-stream command, not one run's."""
    names = multistream.parse_modalities(text)
    if len(names) > 1:
        raise FlagError(
            f"--modality {text}: several modalities train one run each: give them to experiments.train "
            "(it fuses them), or one modality here"
        )
    return names[0]


def training_sizes(data_cfg: DataConfig) -> tuple[int, int, bool]:
    """(clips of the training split, clips left after carving the validation, whether a validation was carved)."""
    from jaxgest.data import pipeline as data_lib
    from jaxgest.data import reader

    ds = reader.open_dataset(data_cfg.path, verify=False)
    train_idx = ds.split_indices(data_cfg.train_split)
    full = len(train_idx)
    if data_cfg.val_split is None and data_cfg.val_fraction > 0:
        val_idx, _ = data_lib.carve_validation(ds, train_idx, data_cfg)
        train_idx = train_idx[~np.isin(train_idx, val_idx)]
    return full, len(train_idx), len(train_idx) < full


def budget(args: argparse.Namespace, data_cfg: DataConfig) -> tuple[budget_lib.Budget, bool]:
    """The run's budget (``budget_lib.budget_rule`` of the clips it trains on; a given flag wins) and whether it refits.

    Without --steps, --epochs or a recipe's either: TrainConfig's steps.
    """
    full, carved, validated = training_sizes(data_cfg)
    refit = args.refit == "on" or (args.refit == "auto" and full < budget_lib.REFIT_BELOW)
    refit = refit and validated  # nothing to select on, or the whole split already trains
    validates = validated or (data_cfg.val_split is not None and data_cfg.val_split != data_cfg.test_split)
    given = getattr(args, "given_budget", {})
    steps = args.steps if args.steps is not None else None if args.epochs is not None else TrainConfig.steps
    # a given --epochs is that many epochs: the recipe's floor stays out unless --min_steps is given too
    floor = 0 if "epochs" in given and "min_steps" not in given else args.min_steps or 0
    b = budget_lib.budget_rule(
        carved,
        epochs=args.epochs,
        min_steps=floor,
        steps=steps,
        batch_size=args.batch_size,
        warmup_steps=args.warmup_steps,
        eval_every=args.eval_every,
        early_stop=validates and args.early_stop_patience is None,
    )
    if args.early_stop_patience is not None:
        b = dataclasses.replace(b, early_stop_patience=args.early_stop_patience if validates else 0)
    b = dataclasses.replace(b, given=tuple(sorted(given)), why=_why(b, given, refit, full))
    return b, refit


def _why(b: budget_lib.Budget, given: dict[str, str], refit: bool, full: int) -> str:
    """The budget line, with the source of every value that is not the rule's (e.g. ``batch 32 (--batch_size)``)."""
    src = lambda n: f" ({given[n]})" if n in given else ""  # noqa: E731
    if b.epochs is None:
        how = f"{b.steps:,} steps{src('steps')}"
    else:
        by_epochs = max(1, math.ceil(b.epochs * b.train_samples / b.batch_size))
        how = f"{b.epochs:g} epochs{src('epochs')} x {b.train_samples:,} clips / batch {b.batch_size} = {by_epochs:,}"
        how = f"{b.steps:,} steps = max({how}, floor {b.min_steps:,})" if b.min_steps else f"{b.steps:,} steps = {how}"
    line = (
        f"budget: {how}; batch {b.batch_size}{src('batch_size')} ({b.steps_per_epoch:,} steps an epoch); "
        f"warmup {b.warmup_steps:,}{src('warmup_steps')}; "
    )
    line += (
        f"early stop after {b.early_stop_patience:,} steps without validation gain{src('early_stop_patience')}"
        if b.early_stop_patience
        else "no early stop"
    )
    if refit:
        line += f"; refit on all {full:,} training clips for as many epochs (--refit off: not)"
    return line


def named_graph(layout: str | None, manifest: dict[str, Any], stream: str) -> str | None:
    """The layout named for ``stream`` (--layout, else the manifest's hint), which is also its graph's name.

    A graph model's ``--graph auto`` otherwise goes by the stream's name and joint count, which takes
    a researcher's 25-point OpenPose arrays for NTU-25; the spatial normalisation reads the same name.
    """
    return layout_hint(manifest, stream) if layout is None else layout


def inferred_layout_line(
    args: argparse.Namespace, manifest: dict[str, Any], ds: Any, stream: str, options: dict[str, Any]
) -> str | None:
    """One line naming the layout (and a graph model's graph) that jaxgest took for ``stream`` when nothing named
    them (no --layout, no manifest hint), and how to name others; None when they were named or there are none."""
    from jaxgest.data import pipeline as data_lib
    from jaxgest.skeleton import layouts as skeleton

    if args.layout is not None or layout_hint(manifest, stream) is not None or stream == "openpose":
        return None
    layout = data_lib.stream_layout(ds, stream)
    if layout is None:
        return None
    shape = data_lib.point_shape(ds, stream)
    ref = layout.ref
    root = f"; root {layout.joints[ref.root]}" if ref is not None and ref.root is not None else ""
    line = (
        f"layout of {stream!r}: {layout.name} (taken from its {shape[1]} joints{root}; another: --layout "
        f"{'|'.join(n for n in skeleton.LAYOUTS if n != layout.name)})"
    )
    if options.get("graph") == "auto" and options.get("graph_parents") is None:
        line += "; the graph model's graph too (another: --graph, or --graph_parents)"
    return line


def build(args: argparse.Namespace) -> Experiment:
    """Flags -> Experiment (Task, DataConfig, TrainConfig, init hook), converted once; ``--recipe`` fills the rest."""
    from jaxgest.data import pipeline as data_lib
    from jaxgest.data import reader
    from jaxgest.training import augment, stages

    args = settings.apply_recipe(args)
    module = models.get(args.model)
    options = model_options(args)
    path = resolve_data_path(args)
    manifest = read_manifest(path)
    splits = list(manifest["splits"])
    test_split = args.test_split or default_split(splits, "test")
    val_split = test_split if args.val_split == "test" and "test" not in splits else args.val_split
    if val_split is not None and val_split not in splits:
        raise FlagError(f"--val_split {val_split!r}: no such split (splits: {', '.join(splits)}; or 'test')")
    data_cfg = DataConfig(
        path=str(path),
        streams=resolve_streams(args, manifest, path),
        train_split=args.train_split or default_split(splits, "train"),
        test_split=test_split,
        val_split=val_split,
        standardize=args.standardize,
        align_3d=args.align_3d,
        center="none" if args.align_3d else args.center,
        rotate=args.body_rotate and not args.align_3d,
        scale=args.body_scale and not args.align_3d,
        layout=args.layout,
        root=args.root,
        up_bone=_pair(args.up_bone, "up_bone"),
        side_bone=_pair(args.side_bone, "side_bone"),
        scale_bone=_pair(args.scale_bone, "scale_bone"),
        modality=_one_modality(args.modality),
        parents=_parents(args.parents),
        val_fraction=args.val_fraction,
        val_by=args.val_by,
        val_seed=args.val_seed,
    )
    ds = reader.open_dataset(path, verify=False)
    dims = {shape[-1] for s in data_cfg.streams if (shape := data_lib.point_shape(ds, s))}
    if options.get("graph") == "auto" and options.get("graph_parents") is None and len(data_cfg.streams) == 1:
        options["graph"] = named_graph(args.layout, manifest, data_cfg.streams[0]) or "auto"
    for stream in data_cfg.streams:
        line = inferred_layout_line(args, manifest, ds, stream, options)
        if line:
            print(line, file=sys.stderr)
    freeze = tuple(f for f in args.freeze.split(",") if f) if args.freeze is not None else None
    frame_shapes = {s: tuple(manifest["streams"][s]["shape"][1:]) for s in data_cfg.streams}
    task = module.build(
        options,
        num_classes=len(manifest["classes"]),
        streams=data_cfg.streams,
        freeze=freeze,
        frame_shapes=frame_shapes,
    )
    overrides = dict(module.train_defaults(task.config))  # and over it every TrainConfig field a flag sets
    overrides.update({f: getattr(args, f) for f in settings.TRAIN_FIELDS if f not in settings.AS_FLAG})  # spelled alike
    overrides.update(  # and those spelled otherwise (refit: the budget's)
        decay_steps=tuple(int(v) for v in (args.decay_steps or "").split(",") if v),
        clip_norm=args.clip_norm or 0.0,
        plateau_patience_epochs=args.plateau_patience_epochs or 0.0,
        augment=augment.AugmentConfig(ops=augment_ops(args.augment, dims), paired=args.augment_pairing == "projected"),
    )
    if freeze is not None:
        overrides["freeze"] = freeze
    frames, why = (args.frames, "--frames") if args.frames is not None else default_frames(manifest)
    if frames < 1:
        raise FlagError(f"--frames must be >= 1, got {frames}")
    print(f"T = {frames} frames ({why})", file=sys.stderr)  # also in WORKDIR/run.json as train_config.frames
    parallel = args.data_parallel or host_devices(args) > 1
    plan, refit = budget(args, data_cfg)
    print(plan.why, file=sys.stderr)  # also in WORKDIR/run.json as budget
    overrides["warmup_steps"] = plan.warmup_steps
    train_cfg = TrainConfig(
        steps=plan.steps,
        batch_size=plan.batch_size,
        frames=frames,
        data_parallel=parallel,
        early_stop_patience=plan.early_stop_patience,
        refit=refit,
        **overrides,
    )
    init = stages.init_hook(module, task.config, data_cfg)  # the model's parts from trained runs, or None
    return Experiment(task, data_cfg, train_cfg, init, budget=dataclasses.asdict(plan))
