"""Stage-wise initialisation: trained runs put into parts of a fresh model (the hallucination net's --init_2d).

A model states which of its parts come from which run (``init_runs(config, streams)`` of its module, the
contract of ``jaxgest.models.base``: ``InitRun`` values). This module reads those runs, checks that each was
trained on this run's data, split and normalisation (its input features and normalisers would differ otherwise),
and gives the hook that the training loop applies to the freshly initialised variables.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from jaxgest import models
from jaxgest import serialize as record_lib
from jaxgest.data import pipeline as data_lib
from jaxgest.data import reader
from jaxgest.models.base import InitRun, InitRunError
from jaxgest.runs import checkpoint
from jaxgest.skeleton import layouts as skeleton

Hook = Callable[[dict[str, Any]], dict[str, Any]]

# the per-sample normalisation and the carved validation (the normalisers' training samples) must match too
SAME_DATA_FIELDS = (
    "center",
    "rotate",
    "scale",
    "layout",
    "root",
    "up_bone",
    "side_bone",
    "scale_bone",
    "val_split",
    "val_fraction",
    "val_by",
    "val_seed",
)


def init_hook(module: Any, config: Any, data_cfg: data_lib.DataConfig) -> Hook | None:
    """The hook that puts ``module.init_runs(config, streams)``'s runs into fresh variables (None: no run)."""
    runs: tuple[InitRun, ...] = tuple(getattr(module, "init_runs", lambda c, s: ())(config, data_cfg.streams))
    if not runs:
        return None
    manifest = reader.open_dataset(data_cfg.path, verify=False).manifest
    records = {}
    for run in runs:
        record = checkpoint.read_init_run(run, len(manifest["classes"]))
        aligned = data_cfg.align_3d and skeleton.alignable(manifest["streams"][run.stream]["shape"])
        check_same_data(record, run, data_cfg, aligned)
        records[run] = record
    frozen = getattr(config, "freeze", ())

    def hook(variables: dict[str, Any]) -> dict[str, Any]:
        for run, record in records.items():
            restored = restore_variables(run.workdir, record)
            for target in run.targets:
                variables = put_part(variables, target, restored, f"{run.flag} {run.workdir}")
        done = [f"{'+'.join(run.targets)} from {run.flag} {run.workdir}" for run in runs]
        taken = {t for run in runs for t in run.targets}
        fresh = [n for n in variables.get("params", {}) if n not in taken]
        done += [f"{'+'.join(fresh)} fresh"] if fresh else []
        print(f"initialised {'; '.join(done)}; frozen: {', '.join(frozen) or 'nothing'}", file=sys.stderr)
        return variables

    return hook


def check_same_data(record: dict[str, Any], run: InitRun, data_cfg: data_lib.DataConfig, align_3d: bool) -> None:
    """The init run's input features and normalisers come from its training split: it must be this run's.

    ``align_3d`` is this run's view alignment of the run's stream (False for a stream it does not apply to).
    """
    flag, workdir = run.flag, run.workdir
    dc = record["data_config"]
    theirs = (dc["train_split"], dc["standardize"], dc.get("align_3d", False))
    ours = (data_cfg.train_split, data_cfg.standardize, align_3d)
    if Path(dc["path"]).resolve() != Path(data_cfg.path).resolve() or theirs != ours:
        raise InitRunError(
            f"{flag} {workdir}: trained on {dc['path']} split {theirs[0]!r} "
            f"(standardize={theirs[1]}, align_3d={theirs[2]}); "
            f"this run uses {data_cfg.path} split {ours[0]!r} (standardize={ours[1]}, align_3d={ours[2]}): "
            "the input features or normalisers would differ"
        )
    old = record_lib.jsonable(checkpoint.data_config_of(record))
    new = record_lib.jsonable(data_cfg)
    differ = {f: (old[f], new[f]) for f in SAME_DATA_FIELDS if old[f] != new[f]}
    if differ:
        raise InitRunError(
            f"{flag} {workdir}: its data config differs in {differ} (that run's, this run's): the input "
            "features or normalisers would differ; train the stage-1 runs with the same flags (e.g. --recipe)"
        )


def restore_variables(workdir: str | Path, record: dict[str, Any]) -> dict[str, Any]:
    """{'params', 'batch_stats'} of a run's latest checkpoint (validated against a fresh net of its config)."""
    state = checkpoint.restore_state(models.task_from_record(record), workdir, record)
    return {"params": state.params, "batch_stats": state.batch_stats}


def put_part(variables: dict[str, Any], part: str, net_vars: dict[str, Any], source: str) -> dict[str, Any]:
    """``variables`` with top-level part ``part`` (e.g. net2d / hal / net3d) replaced by a trained net's
    variables (copied); ``source`` names them in an error."""
    out = {}
    for col, tree in variables.items():
        fresh, new = tree[part], net_vars.get(col, {})
        if jax.tree_util.tree_structure(fresh) != jax.tree_util.tree_structure(new):
            raise InitRunError(f"{source}: its {col} do not have the structure of stream {part}")
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(fresh), jax.tree_util.tree_leaves(new)):
            if a.shape != b.shape:
                raise InitRunError(
                    f"{source}: {col} {part}{jax.tree_util.keystr(path)} is {b.shape}, the stream needs {a.shape}"
                )
        # a copy: net2d and hal start equal but must not share buffers (the train step donates its state)
        out[col] = {**tree, part: jax.tree_util.tree_map(lambda x: jnp.array(x, copy=True), new)}
    return out
