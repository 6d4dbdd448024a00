"""``--config RUN_DIR|FILE``: a finished run's flags (its run.json, a sweep's sweep.json) or a JSON file's, under
the command line's (a flag given there wins)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

from experiments import settings
from experiments.configs import FlagError
from jaxgest import models
from jaxgest.data.pipeline import DataConfig
from jaxgest.errors import UserError
from jaxgest.training.config import TrainConfig


class ConfigError(UserError):
    """A --config file that is unreadable, or holds a flag that does not exist or does not parse."""


_UNSET = object()
# run.json's train_config fields that no flag sets: what the CLI gives them (TrainConfig's defaults, then the model's)
NON_FLAG_FIELDS = (
    "eval_batch_size",
    "momentum",
    "nesterov",
    "final_lr_fraction",
    "decay_factor",
    "plateau_factor",
    "min_learning_rate",
    "keep_checkpoints",
    "best_checkpoint",
    "augment",
)
# (flag given on the command line, flag of the file it replaces)
REPLACES = (
    ("epochs", "steps"),
    ("steps", "epochs"),
    ("epochs", "min_steps"),
    ("val_fraction", "val_split"),
    ("grid", "setting"),
    ("setting", "grid"),
)


def _joined(values: Any) -> str:
    return ",".join(str(v) for v in values)


def flags_from_record(record: dict[str, Any], source: str) -> dict[str, Any]:
    """run.json -> {flag: value}: the flags that rebuild its model, data and training configs (``source`` names it)."""
    from jaxgest import serialize as record_lib

    refit = record.get("refit")
    if (
        isinstance(refit, dict) and "train_config" in refit
    ):  # a refit's run.json: the command asked for selection + refit
        record = {
            **record,
            "train_config": refit["train_config"],
            "data_config": refit.get("data_config", record.get("data_config")),
        }
    try:
        spec = models.spec(record["task"])
        data = record_lib.from_dict(DataConfig, record["data_config"], what=f"{source} data_config")
        train = record_lib.from_dict(TrainConfig, record["train_config"], what=f"{source} train_config")
        model = spec.record_flags(record["model_config"] or {}, record.get("weights") or {})
    except UserError as e:
        raise ConfigError(f"{source}: {e}") from e
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError(f"{source}: not a complete run record ({type(e).__name__}: {e})") from e
    expected = {**dataclasses.asdict(TrainConfig()), **spec.TRAIN_DEFAULTS}
    odd = [
        f"{k}={getattr(train, k)!r} (the CLI's: {expected[k]!r})"
        for k in NON_FLAG_FIELDS
        if k != "augment" and getattr(train, k) != expected[k]
    ]
    default = type(train.augment)()  # the fields no flag sets must have their defaults
    flagged = {"ops", *settings.AUGMENT_FIELDS.values()}
    if dataclasses.replace(train.augment, **{f: getattr(default, f) for f in flagged}) != default:
        odd.append(f"augment ranges {dataclasses.asdict(train.augment)} (the CLI's: the defaults)")
    if odd:
        raise ConfigError(
            f"{source}: the run's train_config has values that no flag sets: {'; '.join(odd)}; "
            f"it was not made by experiments.train, repeat it from Python"
        )
    bone = lambda b: None if b is None else _joined(b)  # noqa: E731
    return {
        "model": record["task"],
        **model,
        "data": data.path,
        "stream": _joined(data.streams),
        "train_split": data.train_split,
        "test_split": data.test_split,
        "val_split": data.val_split,
        "val_fraction": data.val_fraction,
        "val_by": data.val_by,
        "val_seed": data.val_seed,
        "standardize": data.standardize,
        "align_3d": data.align_3d,
        "center": data.center,
        "body_rotate": data.rotate,
        "body_scale": data.scale,
        "layout": data.layout,
        "root": data.root,
        "up_bone": bone(data.up_bone),
        "side_bone": bone(data.side_bone),
        "scale_bone": bone(data.scale_bone),
        "modality": data.modality,
        "parents": None if data.parents is None else _joined(data.parents),
        "steps": train.steps,
        "batch_size": train.batch_size,
        "frames": train.frames,
        "seed": train.seed,
        "optimizer": train.optimizer,
        "learning_rate": train.learning_rate,
        "weight_decay": train.weight_decay,
        "schedule": train.schedule,
        "warmup_steps": train.warmup_steps,
        "decay_steps": _joined(train.decay_steps),
        "clip_norm": train.clip_norm or None,
        "plateau_patience": train.plateau_patience,
        "plateau_patience_epochs": train.plateau_patience_epochs or None,
        "augment": _joined(train.augment.ops) or "none",
        "augment_pairing": settings.AS_FLAG["augment_pairing"](train.augment.paired),
        "freeze": _joined(train.freeze),
        "eval_every": train.eval_every,
        "log_every": train.log_every,
        "data_parallel": train.data_parallel,
        "test_clips": train.test_clips,
        "crop": train.crop,
        "early_stop_patience": train.early_stop_patience,
        "refit": settings.AS_FLAG["refit"](train.refit),
        "min_steps": 0,
    }


def read_config(path: str | Path, settings: bool = False) -> dict[str, Any]:
    """--config's flags: a run directory or its run.json (``flags_from_record``), or a JSON object {flag: value}.

    A sweep's directory or sweep.json gives its run's flags, and with ``settings`` (experiments.sweep) its
    settings as ``--setting`` values.
    """
    path = Path(path)
    if path.is_dir():
        path = path / (
            "sweep.json" if (path / "sweep.json").exists() and not (path / "run.json").exists() else "run.json"
        )
    try:
        value = json.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--config {path}: no such file (a run directory holds run.json)") from None
    except (OSError, UnicodeDecodeError, RecursionError, json.JSONDecodeError) as e:
        raise ConfigError(f"--config {path}: not a readable JSON file: {e}") from e
    if not isinstance(value, dict):
        raise ConfigError(f"--config {path}: expected a JSON object of flags or a run.json, got {type(value).__name__}")
    if {"task", "train_config", "data_config"} <= set(value):
        flags = flags_from_record(value, f"--config {path}")
        if settings and isinstance(value.get("settings"), list):  # a sweep's record
            flags["setting"] = [",".join(f"{k}={v!r}" for k, v in dict(one).items()) for one in value["settings"]]
        return flags
    return value


def _action(p: argparse.ArgumentParser, key: str, source: str) -> argparse.Action:
    option = "--" + key.removeprefix("--")
    for action in p._actions:
        if option in action.option_strings and option not in ("--config", "--help"):
            return action
    raise ConfigError(
        f"--config {source}: {key!r} is not a flag of {p.prog}; flags are named as on the command line "
        f'without \'--\', e.g. {{"learning_rate": 0.01, "stream": "x2d"}}'
    )


def _tokens(p: argparse.ArgumentParser, key: str, value: Any, action: argparse.Action, source: str) -> list[str]:
    """One flag of the file as command-line tokens ([] for a value that means 'not given')."""
    option = "--" + key.removeprefix("--")
    if action.nargs == 0:  # a switch: --standardize, or its --no_ form for false
        if not isinstance(value, bool):
            raise ConfigError(f"--config {source}: {key!r} is a switch: true or false, got {value!r}")
        if action.const is value:
            return [option]
        other = [
            o
            for a in p._actions
            if a.dest == action.dest and a.nargs == 0 and a.const is value
            for o in a.option_strings
        ]
        return other[:1]  # none: false is the default of a plain switch
    if value is None:
        return []
    if isinstance(value, list):
        if not isinstance(action, argparse._AppendAction):
            raise ConfigError(f"--config {source}: {key!r} takes one value, got a list")
        return [t for v in value for t in (option, str(v))]
    if isinstance(value, (dict, bool)):
        raise ConfigError(f"--config {source}: {key!r} takes a value, got {json.dumps(value)}")
    return [option, str(value)]


def _given(p: argparse.ArgumentParser, argv: list[str]) -> set[str]:
    """The dests that ``argv`` sets (argparse fills in a default only where the namespace has no value)."""
    # an appending or counting action adds to what it finds: None, which it also takes for "nothing yet"
    adds = (argparse._AppendAction, argparse._AppendConstAction, argparse._CountAction)
    unset = {a.dest: None if isinstance(a, adds) else _UNSET for a in p._actions if a.dest != argparse.SUPPRESS}
    ns = p.parse_args(argv, argparse.Namespace(**unset))
    return {k for k, v in vars(ns).items() if v is not unset.get(k, _UNSET)}


def config_argv(p: argparse.ArgumentParser, config: str, argv: list[str]) -> list[str]:
    """The command line ``argv`` under the flags of ``--config`` (those the command line gives are left out)."""
    flags, source = read_config(config, settings=any("--setting" in a.option_strings for a in p._actions)), str(config)
    given = _given(p, argv)
    keys = {key: _action(p, key, source) for key in flags}
    file_model = flags.get("model")
    if "model" in given and file_model is not None:  # another model: the file's model flags are not its own
        cli_model = p.parse_args(argv).model
        if cli_model != file_model and file_model in models.names():
            drop = {f.name for f in models.spec(file_model).FLAGS}
            keys = {k: a for k, a in keys.items() if a.dest not in drop}
    file_dests = {a.dest for a in keys.values()}
    replaced = {old for new, old in REPLACES if new in given and old in file_dests}
    tokens = [
        t
        for key, action in keys.items()
        if action.dest not in given | replaced
        for t in _tokens(p, key, flags[key], action, source)
    ]

    def refuse(message: str):
        raise ConfigError(f"--config {source}: {message}")

    error, p.error = p.error, refuse  # the file's own flags parse alone first, so that an error names the file
    try:
        p.parse_args(tokens)
    finally:
        p.error = error
    return tokens + list(argv)


def parse_args(p: argparse.ArgumentParser, argv: list[str] | None = None) -> argparse.Namespace:
    """``p.parse_args(argv)``; with ``--config`` under that file's flags. A bad file: one 'error:' line, exit 1."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = p.parse_args(argv)
    if args.config is None:
        return args
    try:
        args = p.parse_args(config_argv(p, args.config, argv))
    except UserError as e:
        sys.exit(f"error: {e}")
    return args


def check_workdir(args: argparse.Namespace, workdir: str) -> None:
    """A run repeated from --config RUN_DIR needs a workdir of its own (the default may be RUN_DIR itself)."""
    if args.config is None or args.workdir is not None:
        return
    source = Path(args.config)
    source = source if source.is_dir() else source.parent
    if Path(workdir).resolve() == source.resolve():
        raise FlagError(
            f"--config {args.config}: the default --workdir {workdir} is that run's own directory; "
            f"pass --workdir for the new run (or leave out --config to resume it)"
        )
