"""A run directory's persistent parts: run.json (the record) and the orbax checkpoints of its state.

    WORKDIR/run.json        model/train/data configs, classes, input normalisers, loss weights
    WORKDIR/checkpoints/    orbax CheckpointManager: the TrainState (one run's, or a sweep's S stacked)

    WORKDIR/checkpoint_digests.json   sha256 of every kept checkpoint's files, written after each save
    WORKDIR/.lock           held (fcntl) by the run using the directory: a second run on it is refused

Restoring validates the tree structure and every shape and dtype against the model (orbax can
restore a mismatched tree silently) and says which leaf differs. The latest checkpoint is verified
against its digest first; one that is unreadable or fails verification is reported and the newest
good one is restored instead.

In a process group (``jaxgest.devices.distributed``) every process saves and restores through orbax (the
host copy of the replicated state is written once); process 0 holds the lock for the group,
records the digests and moves failed checkpoints aside.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from jaxgest import serialize as record_lib
from jaxgest.data import pipeline as data_lib
from jaxgest.data.shards import atomic_write_json
from jaxgest.devices import distributed
from jaxgest.errors import UserError
from jaxgest.models.base import InitRun, InitRunError
from jaxgest.models.task import Params, Task
from jaxgest.training import steps
from jaxgest.training.steps import TrainConfig, TrainState

RUN_RECORD = "run.json"
DIGESTS = "checkpoint_digests.json"
LOCK = ".lock"
SET_ASIDE = "checkpoints-failed"  # where checkpoints that failed verification or restore are moved


class CheckpointMismatchError(UserError):
    """A checkpoint in the workdir does not fit the model being trained."""


class RunDirectoryError(UserError):
    """A directory that is not (or not yet) the run it is used as."""


class CheckpointWriteError(UserError):
    """A checkpoint that cannot be written (a full disk): the earlier ones are kept."""


class CheckpointCorruptError(CheckpointMismatchError):
    """A checkpoint whose files no longer match the digest recorded when it was saved."""


# --------------------------------------------------------------------------- run.json


def read_run(workdir: str | Path, name: str = RUN_RECORD) -> dict[str, Any]:
    """WORKDIR/run.json (or ``name``, e.g. sweep.json): the configs, classes and normalisers of a run."""
    path = Path(workdir) / name
    if not path.exists():
        raise RunDirectoryError(f"{path}: not a jaxgest run directory (no {name})")
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, RecursionError, json.JSONDecodeError) as e:
        hint = " (empty or cut short: a run killed while writing it; delete the workdir or use another)"
        raise RunDirectoryError(f"{path}: unreadable run record: {e}{hint}") from e
    if not isinstance(record, dict) or not {"task", "train_config", "data_config", "normalizers"} <= set(record):
        raise RunDirectoryError(f"{path}: not a run record (needs task, train_config, data_config, normalizers)")
    _check_normalizers(record["normalizers"], path)
    return record


def read_init_run(run: InitRun, num_classes: int | None = None) -> dict[str, Any]:
    """The run.json of ``run``, checked to be usable for its parts: a ``run.task`` run of one stream, ``run.stream``,
    and of ``num_classes`` classes (where given)."""
    try:
        record = read_run(run.workdir)
    except UserError as e:
        raise InitRunError(f"{run.flag} {run.workdir}: {e}") from e
    if record.get("task") != run.task:
        raise InitRunError(
            f"{run.flag} {run.workdir}: is a {record.get('task')!r} run; a {run.task!r} run is needed (--backbone)"
        )
    run_streams = tuple(record["data_config"]["streams"])
    if run_streams != (run.stream,):
        raise InitRunError(
            f"{run.flag} {run.workdir}: trained on stream {run_streams}, this run's stream there is {run.stream!r}"
        )
    if num_classes is not None and record["model_config"]["num_classes"] != num_classes:
        raise InitRunError(
            f"{run.flag} {run.workdir}: has {record['model_config']['num_classes']} classes, the dataset {num_classes}"
        )
    return record


def _check_normalizers(normalizers: Any, path: Path) -> None:
    """Every stream's mean and std: equal-length lists of finite numbers, std > 0
    (a NaN would reach every probability)."""
    if not isinstance(normalizers, dict):
        raise RunDirectoryError(f"{path}: 'normalizers' must be {{stream: {{mean, std}}}}")
    for stream, d in normalizers.items():
        try:
            mean, std = (np.asarray(d[k], np.float64) for k in ("mean", "std"))
        except (KeyError, TypeError, ValueError):
            raise RunDirectoryError(
                f"{path}: normalizers.{stream} must hold lists 'mean' and 'std' of numbers"
            ) from None
        if (
            mean.ndim != 1
            or mean.shape != std.shape
            or not np.isfinite(mean).all()
            or not (np.isfinite(std) & (std > 0)).all()
        ):
            raise RunDirectoryError(
                f"{path}: normalizers.{stream}: 'mean' and 'std' must be equal-length lists of finite "
                "numbers, std > 0 (NaN, inf or 0 found: the run record was edited or damaged)"
            )


def train_config_of(record: dict[str, Any]) -> TrainConfig:
    """The run's TrainConfig (fields a run.json predates take their defaults)."""
    return record_lib.from_dict(TrainConfig, record["train_config"], what="run.json train_config")


def data_config_of(record: dict[str, Any]) -> data_lib.DataConfig:
    """The run's DataConfig (fields a run.json predates take their defaults)."""
    return record_lib.from_dict(data_lib.DataConfig, record["data_config"], what="run.json data_config")


def normalizers_of(record: dict[str, Any]) -> dict[str, data_lib.Normalizer]:
    return {s: data_lib.Normalizer.from_dict(d) for s, d in record["normalizers"].items()}


# --------------------------------------------------------------------------- the run directory


@contextlib.contextmanager
def workdir_lock(workdir: str | Path) -> Iterator[Path]:
    """Create ``workdir`` if needed and hold WORKDIR/.lock while the block runs; a second holder is refused.

    In a process group process 0 holds it for the group: the others go on only when it got it, and
    raise its refusal otherwise (a second group, or a single run, on the same workdir).
    """
    if distributed.process_count() == 1:
        with _lock_file(workdir):
            yield Path(workdir)
        return
    with contextlib.ExitStack() as held:
        error = None
        if distributed.is_primary():
            try:
                held.enter_context(_lock_file(workdir))
            except RunDirectoryError as e:
                error = e
        got = distributed.broadcast_flag(error is None)
        if error is not None:
            raise error
        if not got:
            raise RunDirectoryError(
                f"--workdir {workdir}: process 0 could not lock it (in use by another run, or "
                "not writable: see process 0's error)"
            )
        yield Path(workdir)


@contextlib.contextmanager
def _lock_file(workdir: str | Path) -> Iterator[Path]:
    """WORKDIR/.lock held by this process (fcntl), the holder's pid in it."""
    workdir = Path(workdir)
    if workdir.exists() and not workdir.is_dir():
        raise RunDirectoryError(f"--workdir {workdir} is a file, not a directory")
    try:
        workdir.mkdir(parents=True, exist_ok=True)
        if not os.access(workdir, os.W_OK | os.X_OK):  # a .lock left there would still open
            raise PermissionError(13, "Permission denied (read-only)")
        fd = os.open(workdir / LOCK, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as e:
        raise RunDirectoryError(f"--workdir {workdir}: cannot create or write it: {e.strerror}") from e
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise RunDirectoryError(
                f"--workdir {workdir} is in use by another run (pid {holder}); wait for it "
                "to finish or use another --workdir"
            ) from None
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        except OSError as e:
            raise RunDirectoryError(f"--workdir {workdir} is not writable: {e.strerror}") from e
        yield workdir
    finally:
        os.close(fd)  # releases the lock


# --------------------------------------------------------------------------- checkpoints


def manager(workdir: Path, keep: int, *, set_aside: bool = False):
    """The orbax CheckpointManager of WORKDIR/checkpoints.

    When orbax cannot open the directory (a step's metadata is damaged) that is one error line; with
    ``set_aside`` (a run that resumes) the steps that fail their digest are moved out and it tries again.
    """
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    directory = (Path(workdir) / "checkpoints").absolute()
    try:
        return ocp.CheckpointManager(directory, options=options)
    except Exception as e:  # orbax reads every step's metadata when it opens the directory
        bad = [
            s
            for s, want in _read_digests_at(Path(workdir)).items()
            if (directory / s).is_dir() and _step_digest(directory / s) != want
        ]
        if bad and set_aside:
            aside = Path(workdir) / SET_ASIDE
            if distributed.is_primary():  # every process found the same steps bad; one moves them
                aside.mkdir(exist_ok=True)
                for step in bad:
                    os.replace(directory / step, _free_name(aside, step))
                print(
                    f"warning: {directory}: checkpoint {', '.join(bad)} failed its digest and was moved to {aside}",
                    file=sys.stderr,
                )
            distributed.barrier("checkpoint: set aside before opening")
            return manager(workdir, keep)
        where = f"checkpoint {', '.join(bad)} fails its digest" if bad else "a checkpoint's metadata is damaged"
        raise CheckpointCorruptError(
            f"{directory}: orbax cannot open the checkpoints ({_one_line(e)}): {where}; "
            f"move that step directory out of {directory} to resume from an older one"
        ) from e


def _one_line(e: BaseException, limit: int = 300) -> str:
    """The first line of an exception's message, cut to ``limit`` characters (tensorstore appends its spec)."""
    why = str(e).splitlines()[0] if str(e) else type(e).__name__
    return why if len(why) <= limit else why[:limit] + " ..."


def _step_digest(step_dir: Path) -> str:
    """sha256 over a checkpoint directory's files (relative paths and bytes, in sorted order)."""
    h = hashlib.sha256()
    for f in sorted(p for p in step_dir.rglob("*") if p.is_file()):
        h.update(str(f.relative_to(step_dir)).encode() + b"\0")
        with open(f, "rb") as fh:
            h.update(hashlib.file_digest(fh, "sha256").digest())
    return h.hexdigest()


def _digests_path(mgr) -> Path:
    return Path(mgr.directory).parent / DIGESTS


def _read_digests(mgr) -> dict[str, str]:
    return _read_digests_at(Path(mgr.directory).parent)


def _read_digests_at(workdir: Path) -> dict[str, str]:
    try:
        digests = json.loads((workdir / DIGESTS).read_text())
    except (OSError, ValueError):
        return {}  # none yet (or a run from before digests): checkpoints are then restored unverified
    return digests if isinstance(digests, dict) else {}


_WRITE_FAILURES = ("Failed writing", "Failed to write", "No space left", "Disk quota", "Read-only file system")


def save(mgr, state: TrainState, step: int) -> None:
    """Write ``state`` (one run's, or stacked) as checkpoint ``step``, wait for it, and record its digest.

    In a process group every process calls it with the same (replicated) state; orbax writes the
    host copy once (process 0) and process 0 records the digest before any process goes on.
    """
    import orbax.checkpoint as ocp

    try:
        mgr.save(step, args=ocp.args.StandardSave(jax.device_get(state)), force=True)
        mgr.wait_until_finished()
    except (OSError, ValueError) as e:  # a full disk, a quota, a directory gone read-only
        if not isinstance(e, OSError) and not any(w in str(e) for w in _WRITE_FAILURES):
            raise  # tensorstore reports a failed write as a ValueError; any other one is a bug
        kept = [s for s in mgr.all_steps() if s != step]
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e).rsplit(": ", 1)[-1][:120]
        raise CheckpointWriteError(
            f"{mgr.directory}: cannot write checkpoint {step}: {why}; "
            + (f"checkpoint {max(kept)} is kept" if kept else "no earlier checkpoint")
            + ": free space and give the same command to resume"
        ) from e
    if distributed.is_primary():
        kept = {str(s) for s in mgr.all_steps()}
        digests = {k: v for k, v in _read_digests(mgr).items() if k in kept}
        digests[str(step)] = _step_digest(Path(mgr.directory) / str(step))
        atomic_write_json(_digests_path(mgr), digests)
    distributed.barrier(f"checkpoint: step {step} recorded")


def restore(mgr, target: TrainState, step: int | None = None, *, set_aside: bool = False) -> TrainState:
    """Restore checkpoint ``step`` (None: the newest good one) into the structure of ``target``, verified.

    With ``step`` None a checkpoint that fails its digest or cannot be read is reported on stderr and
    the next older one is tried; when none restores, the newest one's error is raised. ``set_aside``
    (a run that resumes and will save those steps again): the failed newer ones are moved out.
    """
    if step is not None:
        _verify(mgr, step)
        return _restore_step(mgr, target, step)
    steps_desc = sorted(mgr.all_steps(), reverse=True)
    first_error: UserError | None = None
    for i, s in enumerate(steps_desc):
        intact = False
        try:
            intact = _verify(mgr, s)
            state = _restore_step(mgr, target, s)
        except UserError as e:
            if isinstance(e, CheckpointMismatchError) and not isinstance(e, CheckpointCorruptError) and intact:
                raise  # the files are as saved: the model differs, an older checkpoint would not fit either
            first_error = first_error or e
            if i + 1 < len(steps_desc) and distributed.is_primary():
                print(f"warning: {e}; trying checkpoint {steps_desc[i + 1]}", file=sys.stderr)
            continue
        if i:
            if set_aside:
                _set_aside(mgr, steps_desc[:i])
            where = f"; the newer ones are in {Path(mgr.directory).parent / SET_ASIDE}" if set_aside else ""
            if distributed.is_primary():
                print(f"warning: restored checkpoint {s}, the newest good one{where}", file=sys.stderr)
        return state
    if first_error is None:
        raise RunDirectoryError(f"{mgr.directory}: no checkpoint")
    raise first_error


def _set_aside(mgr, bad_steps: list[int]) -> None:
    """Move checkpoints that failed out of the manager's directory (the resumed run saves those steps again)."""
    aside = Path(mgr.directory).parent / SET_ASIDE
    if distributed.is_primary():  # a process group: process 0 moves, every process reloads after it
        aside.mkdir(exist_ok=True)
        for step in bad_steps:
            os.replace(Path(mgr.directory) / str(step), _free_name(aside, str(step)))
    distributed.barrier("checkpoint: set aside")
    mgr.reload()


def _free_name(directory: Path, name: str) -> Path:
    """``directory/name``, or ``name.1``, ``name.2``, ... when taken."""
    target, k = directory / name, 0
    while target.exists():
        k += 1
        target = directory / f"{name}.{k}"
    return target


def _verify(mgr, step: int) -> bool:
    """True when checkpoint ``step`` matches its recorded digest, False when none is recorded; else an error."""
    want = _read_digests(mgr).get(str(step))
    if want is None:
        return False
    if _step_digest(Path(mgr.directory) / str(step)) != want:
        raise CheckpointCorruptError(
            f"{mgr.directory}/{step}: checkpoint files differ from their digest in "
            f"{_digests_path(mgr)} (corrupt or modified)"
        )
    return True


def _restore_step(mgr, target: TrainState, step: int) -> TrainState:
    """Checkpoint ``step`` restored and checked against ``target``'s tree structure, shapes and dtypes."""
    import orbax.checkpoint as ocp

    target_host = jax.device_get(target)
    abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, target_host)
    try:
        restored = mgr.restore(step, args=ocp.args.StandardRestore(abstract))
    except Exception as e:  # orbax raises several types for a mismatched tree
        raise CheckpointMismatchError(
            f"{mgr.directory}/{step}: cannot restore into this model (a checkpoint of "
            f"another model, or unreadable): {_one_line(e)}"
        ) from e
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
    """S pytrees of the same structure -> one pytree with a leading S axis (stacked on the host:
    no per-shape compiles)."""
    return jax.tree_util.tree_map(
        lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in jax.device_get(xs)])), *trees
    )


def template_state(task: Task, record: dict[str, Any], settings: int | None = None) -> TrainState:
    """A fresh state of the run's model and optimizer (S stacked copies for a sweep):
    what a checkpoint restores into."""
    cfg = train_config_of(record)
    example = steps.example_batch({s: len(record["normalizers"][s]["mean"]) for s in task.streams}, cfg.frames)
    state = steps.create_state(task, steps.init_variables(task, example, cfg.seed), cfg, steps.make_optimizer(cfg))
    return state if settings is None else stack([state] * settings)


def restore_state(
    task: Task,
    workdir: str | Path,
    record: dict[str, Any] | None = None,
    step: int | None = None,
    *,
    settings: int | None = None,
) -> TrainState:
    """The state of a run's latest (or given) checkpoint, validated against ``task``'s model (``settings``:
    a sweep's S)."""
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
