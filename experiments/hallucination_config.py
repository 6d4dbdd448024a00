"""Flags -> the hallucination Task, its rebuild from run.json, and staged initialisation from Res-TCN runs.

Registered in experiments/configs.py (MODEL_BUILDERS / RECORD_BUILDERS / INIT_BUILDERS["hallucination"]).
Staged training (DESIGN.md section 2)::

    python -m experiments.train --model restcn --stream x2d --workdir runs/r2d      # stage 1, 2D
    python -m experiments.train --model restcn --stream x3d --workdir runs/r3d      # stage 1, 3D
    python -m experiments.train --model hallucination --init_2d runs/r2d --init_3d runs/r3d --workdir runs/hal

``--init_2d`` sets net2d *and* hal from the 2D run, ``--init_3d`` sets net3d; the streams take
the runs' architectures. ``--freeze`` defaults to ``net3d`` when ``--init_3d`` is given (nothing
otherwise: without init runs all three streams train from scratch, in one stage). A stream that
is frozen whole also runs in inference mode while training (BN running averages, no dropout),
so its parameters *and* batch statistics stay bit for bit as restored.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp

from jaxgest import data as data_lib
from jaxgest import losses, skeleton, train
from jaxgest.models import hallucination, res_tcn


class InitRunError(ValueError):
    """An --init_2d / --init_3d workdir that cannot initialise this hallucination run."""


def parse_assignments(text: str, flag: str = "--loss_weights") -> dict[str, float]:
    """'a=5,b=1' -> {'a': 5.0, 'b': 1.0}."""
    from jaxgest import sweep

    return sweep.parse_setting(text, flag)


def loss_weights_from_flag(text: str) -> losses.LossWeights:
    """--loss_weights 'a=5,p=2' on top of the defaults (a=5, b=g=d=1, p=e=2)."""
    return losses.as_loss_weights({**losses.LossWeights()._asdict(), **parse_assignments(text)})


def _restcn_config(model_config: dict[str, Any]) -> res_tcn.ResTCNConfig:
    mc = dict(model_config)
    mc["units"] = tuple(tuple(u) for u in mc["units"])
    return res_tcn.ResTCNConfig(**mc)


def read_init_run(workdir: str, flag: str, stream: str, num_classes: int | None = None) -> dict[str, Any]:
    """The run.json of a Res-TCN run, checked to be usable as the ``stream`` net of this run."""
    try:
        record = train.read_run(workdir)
    except FileNotFoundError as e:
        raise InitRunError(f"{flag} {workdir}: {e}") from e
    if record.get("task") != "restcn":
        raise InitRunError(f"{flag} {workdir}: is a {record.get('task')!r} run; a Res-TCN run is needed")
    run_streams = tuple(record["data_config"]["streams"])
    if run_streams != (stream,):
        raise InitRunError(f"{flag} {workdir}: trained on stream {run_streams}, this run's stream there is {stream!r}")
    if num_classes is not None and record["model_config"]["num_classes"] != num_classes:
        raise InitRunError(f"{flag} {workdir}: has {record['model_config']['num_classes']} classes, the dataset {num_classes}")
    return record


def freeze_from_flags(args: argparse.Namespace) -> tuple[str, ...]:
    """--freeze, or its default: the 3D stream when it comes trained from --init_3d, else nothing."""
    if args.freeze is not None:
        return tuple(f for f in args.freeze.split(",") if f)
    return ("net3d",) if args.init_3d else ()


def build_task(args: argparse.Namespace, num_classes: int, streams: tuple[str, ...], features: dict[str, int]) -> train.Task:
    """MODEL_BUILDERS['hallucination']: the three streams' configs (from the init runs where given) and the weights."""
    if len(streams) != 2:
        raise ValueError(f"--stream: the hallucination net reads a 2D and a 3D stream, e.g. x2d,x3d; got {streams}")

    def stream_config(workdir: str | None, flag: str, stream: str) -> res_tcn.ResTCNConfig:
        if workdir:
            cfg = _restcn_config(read_init_run(workdir, flag, stream, num_classes)["model_config"])
            # the run fixes the architecture; dropout and the compute dtype do not change the parameters
            cfg = dataclasses.replace(cfg, dtype=args.dtype)
            return cfg if args.dropout is None else dataclasses.replace(cfg, dropout=args.dropout)
        return res_tcn.ResTCNConfig(
            num_classes=num_classes, dropout=0.5 if args.dropout is None else args.dropout,
            split_residual=args.split_residual, dtype=args.dtype,
        )

    freeze = freeze_from_flags(args)
    cfg = hallucination.HallucinationConfig(
        net2d=stream_config(args.init_2d, "--init_2d", streams[0]),
        net3d=stream_config(args.init_3d, "--init_3d", streams[1]),
        hal_layer=args.hal_layer,
        hal_reduction=getattr(args, "hal_reduction", "frame_mean"),
        inference_streams=tuple(s for s in hallucination.STREAMS if s in freeze),
        freeze=freeze,
        init_2d=str(Path(args.init_2d).absolute()) if args.init_2d else None,
        init_3d=str(Path(args.init_3d).absolute()) if args.init_3d else None,
    )
    return hallucination.task(cfg, streams, loss_weights_from_flag(args.loss_weights))


def config_from_record(mc: dict[str, Any]) -> hallucination.HallucinationConfig:
    """HallucinationConfig from run.json's model_config (nested dicts, lists for tuples)."""
    return hallucination.HallucinationConfig(
        **{
            **mc,
            "net2d": _restcn_config(mc["net2d"]),
            "net3d": _restcn_config(mc["net3d"]),
            "inference_streams": tuple(mc["inference_streams"]),
            "freeze": tuple(mc["freeze"]),
        }
    )


def task_from_record(record: dict[str, Any]) -> train.Task:
    """RECORD_BUILDERS['hallucination']: the Task of a workdir, from its run.json."""
    return hallucination.task(config_from_record(record["model_config"]), tuple(record["data_config"]["streams"]), record["weights"])


def _check_same_data(
    record: dict[str, Any], flag: str, workdir: str, data_path: Path, train_split: str, standardize: bool, align_3d: bool
) -> None:
    """The init run's input features and normalisers come from its training split: it must be this run's.

    ``align_3d`` is this run's view alignment of its stream (False for a stream it does not apply to).
    """
    dc = record["data_config"]
    theirs = (dc["train_split"], dc["standardize"], dc.get("align_3d", False))
    ours = (train_split, standardize, align_3d)
    if Path(dc["path"]).resolve() != data_path.resolve() or theirs != ours:
        raise InitRunError(
            f"{flag} {workdir}: trained on {dc['path']} split {theirs[0]!r} (standardize={theirs[1]}, align_3d={theirs[2]}); "
            f"this run uses {data_path} split {train_split!r} (standardize={standardize}, align_3d={align_3d}): "
            "the input features or normalisers would differ"
        )


def init_params(args: argparse.Namespace) -> Callable[[dict[str, Any]], dict[str, Any]] | None:
    """INIT_BUILDERS['hallucination']: a hook that puts the trained Res-TCN runs into the fresh variables."""
    if not (args.init_2d or args.init_3d):
        return None
    from experiments import configs

    data_path = configs.resolve_data_path(args)
    manifest = data_lib.open_dataset(data_path, verify=False).manifest
    train_split = args.train_split or configs._default_split(list(manifest["splits"]), "train")
    streams = tuple(args.stream.split(",")) if args.stream else configs.MODEL_STREAM_DEFAULTS["hallucination"]
    runs = {}
    for flag, workdir, stream, targets in (("--init_2d", args.init_2d, streams[0], ("net2d", "hal")), ("--init_3d", args.init_3d, streams[1], ("net3d",))):
        if workdir:
            record = read_init_run(workdir, flag, stream, len(manifest["classes"]))
            aligned = args.align_3d and skeleton.alignable(manifest["streams"][stream]["shape"])
            _check_same_data(record, flag, workdir, data_path, train_split, not args.no_standardize, aligned)
            runs[flag] = (workdir, record, targets)

    def hook(variables: dict[str, Any]) -> dict[str, Any]:
        for flag, (workdir, record, targets) in runs.items():
            restored = restore_restcn(workdir, record)
            for target in targets:
                variables = put_stream(variables, target, restored, f"{flag} {workdir}")
        return variables

    return hook


def restore_restcn(workdir: str, record: dict[str, Any]) -> dict[str, Any]:
    """{'params', 'batch_stats'} of a Res-TCN run's latest checkpoint (validated against a fresh Res-TCN)."""
    from experiments import configs

    state = train.restore_state(configs.task_from_record(record), workdir, record)
    return {"params": state.params, "batch_stats": state.batch_stats}


def put_stream(variables: dict[str, Any], stream: str, restcn_vars: dict[str, Any], source: str) -> dict[str, Any]:
    """``variables`` with stream ``stream`` (net2d / hal / net3d) replaced by a Res-TCN's variables (copied)."""
    out = {}
    for col, tree in variables.items():
        fresh, new = tree[stream], restcn_vars.get(col, {})
        if jax.tree_util.tree_structure(fresh) != jax.tree_util.tree_structure(new):
            raise InitRunError(f"{source}: its {col} do not have the structure of stream {stream}")
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(fresh), jax.tree_util.tree_leaves(new)):
            if a.shape != b.shape:
                raise InitRunError(f"{source}: {col} {stream}{jax.tree_util.keystr(path)} is {b.shape}, the stream needs {a.shape}")
        # a copy: net2d and hal start equal but must not share buffers (the train step donates its state)
        out[col] = {**tree, stream: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), new)}
    return out
