"""A run directory's persistent parts: run.json (the record) and the orbax checkpoints of its state.

    WORKDIR/run.json        model/train/data configs, classes, input normalisers, loss weights
    WORKDIR/checkpoints/    orbax CheckpointManager: the TrainState (one run's, or a sweep's S stacked)

Restoring validates the tree structure and every shape and dtype against the model (orbax can
restore a mismatched tree silently) and says which leaf differs.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from jaxgest import data as data_lib
from jaxgest import record as record_lib
from jaxgest import steps
from jaxgest.errors import UserError
from jaxgest.steps import TrainConfig, TrainState
from jaxgest.task import Params, Task

RUN_RECORD = "run.json"


class CheckpointMismatchError(UserError):
    """A checkpoint in the workdir does not fit the model being trained."""


class RunDirectoryError(UserError):
    """A directory that is not (or not yet) the run it is used as."""


# --------------------------------------------------------------------------- run.json


def read_run(workdir: str | Path, name: str = RUN_RECORD) -> dict[str, Any]:
    """WORKDIR/run.json (or ``name``, e.g. sweep.json): the configs, classes and normalisers of a run."""
    path = Path(workdir) / name
    if not path.exists():
        raise RunDirectoryError(f"{path}: not a jaxgest run directory (no {name})")
    try:
        record = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise RunDirectoryError(f"{path}: unreadable run record: {e}") from e
    if not isinstance(record, dict) or not {"task", "train_config", "data_config", "normalizers"} <= set(record):
        raise RunDirectoryError(f"{path}: not a run record (needs task, train_config, data_config, normalizers)")
    return record


def train_config_of(record: dict[str, Any]) -> TrainConfig:
    """The run's TrainConfig (fields a run.json predates take their defaults)."""
    return record_lib.from_dict(TrainConfig, record["train_config"], what="run.json train_config")


def data_config_of(record: dict[str, Any]) -> data_lib.DataConfig:
    """The run's DataConfig (fields a run.json predates take their defaults)."""
    return record_lib.from_dict(data_lib.DataConfig, record["data_config"], what="run.json data_config")


def normalizers_of(record: dict[str, Any]) -> dict[str, data_lib.Normalizer]:
    return {s: data_lib.Normalizer.from_dict(d) for s, d in record["normalizers"].items()}


# --------------------------------------------------------------------------- checkpoints


def manager(workdir: Path, keep: int):
    """The orbax CheckpointManager of WORKDIR/checkpoints."""
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager((Path(workdir) / "checkpoints").absolute(), options=options)


def save(mgr, state: TrainState, step: int) -> None:
    """Write ``state`` (one run's, or stacked) as checkpoint ``step`` and wait for it."""
    import orbax.checkpoint as ocp

    mgr.save(step, args=ocp.args.StandardSave(jax.device_get(state)), force=True)
    mgr.wait_until_finished()


def restore(mgr, target: TrainState, step: int | None = None) -> TrainState:
    """Restore into the structure of ``target``, checking tree structure and every shape/dtype."""
    import orbax.checkpoint as ocp

    step = mgr.latest_step() if step is None else step
    target_host = jax.device_get(target)
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target_host)
    try:
        restored = mgr.restore(step, args=ocp.args.StandardRestore(abstract))
    except Exception as e:  # orbax raises several types for a mismatched tree
        raise CheckpointMismatchError(f"{mgr.directory}/{step}: cannot restore into this model: {e}") from e
    want, got = jax.tree_util.tree_structure(target_host), jax.tree_util.tree_structure(restored)
    if want != got:
        raise CheckpointMismatchError(f"{mgr.directory}/{step}: tree structure differs from the model's")
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(target_host), jax.tree_util.tree_leaves(restored)):
        if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise CheckpointMismatchError(
                f"{mgr.directory}/{step}: {jax.tree_util.keystr(path)} is {np.shape(b)} {np.asarray(b).dtype}, "
                f"model wants {np.shape(a)} {np.asarray(a).dtype}"
            )
    return jax.tree_util.tree_map(jnp.asarray, restored)


def stack(trees: list[Any]) -> Any:
    """S pytrees of the same structure -> one pytree with a leading S axis (stacked on the host: no per-shape compiles)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in jax.device_get(xs)])), *trees)


def template_state(task: Task, record: dict[str, Any], settings: int | None = None) -> TrainState:
    """A fresh state of the run's model and optimizer (S stacked copies for a sweep): what a checkpoint restores into."""
    cfg = train_config_of(record)
    example = steps.example_batch({s: len(record["normalizers"][s]["mean"]) for s in task.streams}, cfg.frames)
    state = steps.create_state(task, steps.init_variables(task, example, cfg.seed), cfg, steps.make_optimizer(cfg))
    return state if settings is None else stack([state] * settings)


def restore_state(
    task: Task, workdir: str | Path, record: dict[str, Any] | None = None, step: int | None = None, *, settings: int | None = None
) -> TrainState:
    """The state of a run's latest (or given) checkpoint, validated against ``task``'s model (``settings``: a sweep's S)."""
    workdir = Path(workdir)
    record = record or read_run(workdir)
    state = template_state(task, record, settings)
    mgr = manager(workdir, train_config_of(record).keep_checkpoints)
    try:
        if mgr.latest_step() is None:
            raise RunDirectoryError(f"{workdir / 'checkpoints'}: no checkpoint")
        return restore(mgr, state, step)
    finally:
        mgr.close()


def params_sha256(params: Params) -> str:
    """Digest of the parameters (paths, shapes, dtypes, bytes): equal across identical runs."""
    h = hashlib.sha256()
    for path, leaf in sorted(traverse_util.flatten_dict(jax.device_get(params)).items()):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(steps.path_str(path).encode())
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()
