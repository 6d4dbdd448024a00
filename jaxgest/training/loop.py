"""The training loop: one loop for a single run and for a sweep of S loss-weight settings.

A ``Program`` says what the loop runs: the pure steps of ``jaxgest.training.steps`` over one state
(``single_program``), or the same steps vmapped over S stacked states (``jaxgest.training.sweep``).
Everything else (data, resume, evaluation, reduce-on-plateau, checkpoints, logging, timing)
is this module's ``fit``, written once: one loop of named sections whose own state is a value
(``LoopState``) that pure helpers take and return (``after_evaluation``: divergence, the best
checkpoint, the early stop), the side effects in the section helpers below it. It writes::

    WORKDIR/run.json        model/train/data configs, classes, input normalisers (sweep.json for a sweep)
    WORKDIR/metrics.jsonl   one JSON object per log or eval event (with "setting": k in a sweep)
    WORKDIR/checkpoints/    orbax CheckpointManager: the state (params, batch stats, optimizer, plateau, step)
    WORKDIR/results.json    final test metrics, throughput, params_sha256
    WORKDIR/predictions.npz every test sample's id, label and predictions
    WORKDIR/select/         with refit (TrainConfig.refit): the selection run on the training split less its
                            carved validation, whose step count the final run in WORKDIR trains for

In a process group (``jaxgest.devices.distributed``) every process runs ``fit`` on its share of each
global batch (a mesh of all devices of all processes), every process gets the same metrics and
predictions, and process 0 alone writes these files (docs/DISTRIBUTED.md).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgest import serialize as record_lib
from jaxgest.data import pipeline as data_lib
from jaxgest.data import reader, shards
from jaxgest.devices import cpu, distributed, memory
from jaxgest.devices import mesh as mesh_lib
from jaxgest.errors import TrainingInterrupted, UserError
from jaxgest.evaluation import metrics as metrics_lib
from jaxgest.models.task import Task
from jaxgest.runs import checkpoint
from jaxgest.runs import metrics_log as runlog
from jaxgest.runs import plots as report
from jaxgest.training import augment as augment_lib
from jaxgest.training import steps
from jaxgest.training.config import eval_crop
from jaxgest.training.steps import TrainConfig, TrainState


class NonFiniteLossError(UserError, FloatingPointError):
    """Training produced a NaN/inf loss; the last good checkpoint is kept."""


class ResumeMismatchError(UserError):
    """A workdir that holds another experiment than the one asked for."""


@contextlib.contextmanager
def _stop_requests(enabled: bool):
    """While training: the first SIGTERM / SIGINT only asks the loop to stop (``[signum]``), a second acts at once.

    Off in a process group, where JAX's preemption handler takes SIGTERM and the processes agree on the
    step to stop at (``distributed.preempted``), and outside the main thread (no handlers there).
    """
    asked: list[int] = []
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield asked
        return

    def on_signal(signum, frame):
        if asked:  # the second one: the signal's own behaviour
            signal.signal(signum, old[signum])
            if signum == signal.SIGINT:
                raise KeyboardInterrupt
            signal.raise_signal(signum)
            return
        asked.append(signum)
        print(
            f"\n{signal.Signals(signum).name}: stopping after this step, with a checkpoint (again: at once)",
            file=sys.stderr,
        )

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield asked
    finally:
        for s, h in old.items():
            signal.signal(s, h)


# --------------------------------------------------------------------------- programs


@dataclasses.dataclass(frozen=True)
class Program:
    """What the loop runs: ``train_step(state, batch, weights) -> (state, metrics)`` and ``eval_step``
    over one state (``settings`` None) or over S stacked states sharing each batch (``settings`` S)."""

    train_step: Callable
    eval_step: Callable
    settings: int | None = None


def single_program(
    task: Task, tx: optax.GradientTransformation, freeze: tuple[str, ...], augment: Callable | None = None
) -> Program:
    """The steps of one run (``augment``: inside the train step, see ``jaxgest.training.augment``)."""
    return Program(steps.make_train_step(task, tx, freeze, augment), steps.make_eval_step(task))


def augmentation(
    cfg: TrainConfig, data: data_lib.PreparedData, streams: tuple[str, ...], modality: str = "joint"
) -> Callable | None:
    """The run's ``augment(batch, key)`` over ``streams`` (None without ops): geometry and normalisers from ``data``.

    Bones and motion are differences of points: a translation does not move them, so ``translate``
    is left out for them (rotation, scale, shear, flip, crops, jitter and drops apply as to joints).
    """
    if not cfg.augment.ops:
        return None
    if modality != "joint" and "translate" in cfg.augment.ops:
        cfg = dataclasses.replace(
            cfg, augment=dataclasses.replace(cfg.augment, ops=tuple(op for op in cfg.augment.ops if op != "translate"))
        )
        if not cfg.augment.ops:
            return None
    # a 2D stream that is the projection of a 3D one (x2d, x3d) is augmented by the projection of its transform
    pair = (
        augment_lib.pairs({s: data.point_shapes.get(s) for s in streams}, {s: data.train[s].values for s in streams})
        if cfg.augment.paired
        else {}
    )
    geometry = {
        s: augment_lib.StreamGeometry(
            data.point_shapes.get(s),
            data.mirrors.get(s),
            data.normalizers[s].mean_F,
            data.normalizers[s].std_F,
            pair.get(s),
        )
        for s in streams
    }
    return augment_lib.make_augment(cfg.augment, geometry)


def unstack(tree: Any, k: int) -> Any:
    """Setting ``k`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def _per_setting(tree: Any, settings: int | None) -> list[Any]:
    """[tree] for one run; [setting 0, ..., setting K-1] of a stacked tree."""
    return [tree] if settings is None else [unstack(tree, i) for i in range(settings)]


# --------------------------------------------------------------------------- evaluation


def _pair_of(k: str, preds: dict[str, Any]) -> bool:
    """``k`` is one half of a ``<name>/correct`` + ``<name>/count`` pair of per-sample sums in ``preds``."""
    return (k.endswith("/correct") and f"{k[:-8]}/count" in preds) or (
        k.endswith("/count") and f"{k[:-6]}/correct" in preds
    )


def _head_metrics(
    loss_sum: float, weight_sum: float, preds: dict[str, np.ndarray], labels: np.ndarray, ce_sum: float | None = None
) -> dict[str, float]:
    """Loss (and its cross-entropy ``ce``) and the accuracy of every head;
    a ``<name>/correct`` + ``<name>/count`` pair pools its sums."""
    metrics = {"loss": float(loss_sum) / max(weight_sum, 1.0), "samples": int(weight_sum)}
    if ce_sum is not None:
        metrics["ce"] = float(ce_sum) / max(weight_sum, 1.0)
    if steps.SCORES in preds:  # the primary prediction's class scores (N, K): top-5 and mean per-class accuracy
        m = metrics_lib.classification_metrics(preds[steps.SCORES], labels)
        metrics["top5"], metrics["mean_class"] = m["top5"], m["mean_class"]
    for k, p in preds.items():
        if k == steps.SCORES:
            continue
        if _pair_of(k, preds):
            if k.endswith("/correct"):
                metrics[f"accuracy/{k[:-8]}"] = float(p.sum() / max(preds[f"{k[:-8]}/count"].sum(), 1.0))
        else:
            metrics[f"accuracy/{k}"] = float((p == labels).mean()) if len(labels) else 0.0
    return metrics


def evaluate(
    eval_step: Callable,
    state: TrainState,
    streams: dict[str, reader.Ragged],
    labels: np.ndarray,
    weights: Any,
    *,
    batch_size: int,
    frames: int,
    mesh: jax.sharding.Mesh | None = None,
    settings: int | None = None,
    progress: bool = False,
    clips: int = 1,
    primary: str | None = None,
    crop: str = "start",
) -> tuple[Any, dict[str, np.ndarray]]:
    """Loss and accuracy of every prediction head over every sample (last batch padded and masked).

    Returns (metrics, predictions): predictions[name] is (N,) in sample order ((S, N) for S
    stacked ``settings``, whose metrics are then a list of S dicts); predictions["scores"], where
    the task has ``scores_fn``, the primary prediction's class probabilities (N, K) ((S, N, K)),
    which add ``top5`` and ``mean_class`` (mean per-class accuracy) to the metrics. A pair of float outputs
    ``<name>/correct`` and ``<name>/count`` (per-sample sums, e.g. over frames) gives
    ``accuracy/<name>`` = sum(correct) / sum(count) instead.

    ``crop``: how a sequence longer than ``frames`` is cut, ``start`` (its first frames) or ``uniform``
    (one frame of each of ``frames`` equal segments, their middles: ``data.frame_indices``), the
    evaluation of a run trained with that crop (``train_config.eval_crop``).

    ``clips`` > 1: multi-clip testing. Every sample is evaluated on ``clips`` clips, uniformly placed
    windows of ``frames`` frames (``data.clip_start``) or, with ``crop`` uniform, ``clips`` offsets
    within the segments (a sequence that fits in ``frames`` is one clip, seen whole), and its class
    probabilities are averaged over them; the ``primary`` prediction is the
    argmax of the average (top-5 and mean per-class accuracy read the average too). The loss and
    cross-entropy are the mean over the clips, another head's prediction is its majority vote over
    the clips (the lowest class on a tie), and a ``correct``/``count`` pair sums over the clips.

    In a process group each process builds its rows of every batch (``mesh`` of all devices) and
    ``eval_step`` must return replicated outputs (``jit(..., out_shardings=data.replicated(mesh))``):
    every sample counts once and every process gets the same numbers.
    """
    from tqdm.auto import tqdm

    if clips < 1:
        raise ValueError(f"clips must be >= 1, got {clips}")
    rows = mesh_lib.process_rows(batch_size, mesh)
    total = data_lib.num_eval_batches(len(labels), batch_size)
    bar = tqdm(
        total=total * clips,
        desc="evaluate" if clips == 1 else f"evaluate ({clips} clips)",
        unit="batch",
        disable=not progress,
        leave=False,
    )
    passes = []
    for clip in range(clips):
        loss_sum, weight_sum, ce_sum, preds = np.zeros(() if settings is None else (settings,)), 0.0, None, {}
        batches = data_lib.eval_batches(
            streams,
            labels,
            batch_size=batch_size,
            frames=frames,
            rows=rows,
            crop=crop,
            clip=None if clips == 1 else (clip, clips),
        )
        for i, batch in enumerate(batches):
            out = jax.device_get(eval_step(state, mesh_lib.shard_batch(batch, mesh), weights))
            valid = data_lib.eval_positions(len(labels), batch_size, i * batch_size)[1]  # of the whole (global) batch
            loss_sum = loss_sum + np.asarray(out.pop("loss_sum"), np.float64)
            if "ce_sum" in out:
                ce_sum = (0.0 if ce_sum is None else ce_sum) + np.asarray(out.pop("ce_sum"), np.float64)
            weight_sum += float(np.asarray(out.pop("weight_sum")).reshape(-1)[0])
            for k, v in out.items():
                preds.setdefault(k, []).append(np.asarray(v)[..., valid])
            bar.update()
        preds = {k: np.concatenate(v, axis=-1) for k, v in preds.items()}
        if steps.SCORES in preds:  # (K, N) -> (N, K), (S, K, N) -> (S, N, K)
            preds[steps.SCORES] = np.swapaxes(preds[steps.SCORES], -1, -2)
        passes.append((loss_sum, ce_sum, weight_sum, preds))
    bar.close()
    loss_sum, ce_sum, weight_sum, preds = passes[0] if clips == 1 else _average_clips(passes, primary)
    if settings is None:
        return _head_metrics(loss_sum, weight_sum, preds, labels, ce_sum), preds
    return [
        _head_metrics(
            loss_sum[i], weight_sum, {k: v[i] for k, v in preds.items()}, labels, None if ce_sum is None else ce_sum[i]
        )
        for i in range(settings)
    ], preds


def _average_clips(passes: list[tuple], primary: str | None) -> tuple:
    """One evaluation's (loss_sum, ce_sum, weight_sum, predictions) from those of its clips (``evaluate``)."""
    loss_sum = np.mean([p[0] for p in passes], axis=0)
    ce_sum = None if passes[0][1] is None else np.mean([p[1] for p in passes], axis=0)
    out: dict[str, np.ndarray] = {}
    for k, first in passes[0][3].items():
        stack = np.stack([p[3][k] for p in passes])  # (clips, ..., N[, K])
        if k == steps.SCORES:
            out[k] = stack.mean(0)
        elif _pair_of(k, passes[0][3]):
            out[k] = stack.sum(0)
        elif np.issubdtype(first.dtype, np.integer):  # majority vote over the clips
            votes = (stack[..., None] == np.arange(int(stack.max()) + 1)).sum(0)
            out[k] = votes.argmax(-1).astype(first.dtype)
        else:
            out[k] = stack.mean(0)
    if primary is not None and steps.SCORES in out:
        out[primary] = out[steps.SCORES].argmax(-1).astype(passes[0][3][primary].dtype)
    return loss_sum, ce_sum, passes[0][2], out


# --------------------------------------------------------------------------- run records


def run_record(
    task: Task,
    train_cfg: TrainConfig,
    data_cfg: data_lib.DataConfig,
    data: data_lib.PreparedData,
    weights: Any = None,
    extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """run.json: what evaluation, resume and staged training read back (``extra``: e.g. the budget rule's record)."""
    return {
        **record_lib.jsonable(extra or {}),
        "task": task.name,
        "model_config": record_lib.jsonable(task.config) if dataclasses.is_dataclass(task.config) else None,
        "train_config": record_lib.jsonable(train_cfg),
        "data_config": record_lib.jsonable(data_cfg),
        "classes": data.classes,
        "normalizers": record_lib.jsonable({s: n.to_dict() for s, n in data.normalizers.items()}),
        "weights": record_lib.jsonable(jax.device_get(task.weights if weights is None else weights)),
        "validation": record_lib.jsonable(data.validation),
        "provenance": runlog.provenance(),  # argv, git commit, versions, host, start time: not compared on resume
    }


# data_parallel: same values; test_clips: the final evaluation only (a finished run resumed with another re-tests)
RESUMABLE_FIELDS = frozenset({"steps", "eval_every", "log_every", "keep_checkpoints", "data_parallel", "test_clips"})


def check_resume_record(path: Path, record: dict[str, Any]) -> None:
    """A workdir may be resumed (and extended with more steps) only by the same experiment."""
    old = record_lib.jsonable(
        checkpoint.read_run(Path(path).parent, Path(path).name)
    )  # a run.json of float32 noise too
    # a field that a run.json predates counts as its default (the run was made with it)
    old["data_config"] = record_lib.jsonable(checkpoint.data_config_of(old))
    old["train_config"] = record_lib.jsonable(checkpoint.train_config_of(old))
    record = {**record, "train_config": record_lib.jsonable(checkpoint.train_config_of(record))}
    if "validation" in record:  # a run.json from before the carved validation: its validation was the test split
        old.setdefault("validation", record["validation"])
    # a cosine schedule spans `steps`: such a run resumes only to the same number of steps
    resumable = RESUMABLE_FIELDS - {"steps"} if record["train_config"].get("schedule") == "cosine" else RESUMABLE_FIELDS
    # the budget and refit notes say how train_config came about (it is compared): a run.json may predate them
    strip = lambda r: {**r, "train_config": {k: v for k, v in r["train_config"].items() if k not in resumable},
                       "normalizers": None, "provenance": None, "budget": None, "refit": None}  # fmt: skip
    if strip(old) != strip(record):
        diff = runlog.record_diff(strip(old), strip(record))
        shown = "; ".join(diff[:8]) + (f"; and {len(diff) - 8} more" if len(diff) > 8 else "")
        raise ResumeMismatchError(
            f"{path}: workdir holds a different experiment (run.json -> this command: {shown}); "
            "use a new --workdir, or repeat the run with --config"
        )


MetricsLog = runlog.MetricsLog  # metrics.jsonl (with times) and TensorBoard events beside it


# --------------------------------------------------------------------------- the loop's state and its decisions
# What the loop carries from step to step and what an evaluation decides: pure functions (no JAX call, no file),
# of Python values. ``fit`` below does the side effects (steps, logs, checkpoints) around them.


@dataclasses.dataclass(frozen=True)
class LoopRules:
    """What the loop decides by, fixed for a run (from its TrainConfig, its validation and its settings)."""

    steps: int
    log_every: int
    eval_every: int
    primary: str  # the head whose validation accuracy chooses the best checkpoint and the early stop
    patience: int = 0  # early stop: no validation gain in this many steps (0: off)
    keep_best: bool = False  # keep the best-validation checkpoint (WORKDIR/best/)

    def logs_at(self, done: int) -> bool:
        """Whether the loop logs after ``done`` steps (every ``log_every`` and at the last)."""
        return done % self.log_every == 0 or done == self.steps

    def evaluates_at(self, done: int) -> bool:
        """Whether the loop evaluates after ``done`` steps (every ``eval_every`` and at the last)."""
        return done % self.eval_every == 0 or done == self.steps


Evaluation = tuple[int, float, float]  # (step, validation accuracy of the primary head, validation loss)


@dataclasses.dataclass(frozen=True)
class LoopState:
    """The loop's own state beside the TrainState: a value that each section takes and returns anew."""

    step: int  # the steps done
    diverged: tuple[int | None, ...] = (None,)  # per setting: the step its loss stopped being finite
    history: tuple[Evaluation, ...] = ()  # the evaluations the early stop reads (patience > 0 only)
    best: dict[str, Any] | None = None  # best.json: the best-validation checkpoint's step, val_accuracy, val_loss
    new_best: bool = False  # the last evaluation chose a new best: the loop saves its checkpoint
    val: tuple[dict[str, float], ...] = ()  # the last evaluation's metrics, one per setting
    stopped_at: int | None = None  # the step of an early stop
    pending: tuple[int, Any] | None = None  # (step, metrics still on device): the train log line not written yet


def plateaued(evals: Sequence[Evaluation], patience: int) -> bool:
    """Whether the last of the (step, validation accuracy, validation loss) evaluations comes ``patience`` steps or
    more after the last one that raised the best accuracy or lowered the best loss (the first counts as a gain)."""
    if patience <= 0 or not evals:
        return False
    gain, best_acc, best_loss = evals[0][0], evals[0][1], evals[0][2]
    for step, acc, loss in evals[1:]:
        if acc > best_acc or loss < best_loss:
            gain = step
        best_acc, best_loss = max(best_acc, acc), min(best_loss, loss)
    return evals[-1][0] - gain >= patience


def early_stop(history: Sequence[Evaluation], step: int, rules: LoopRules) -> int | None:
    """``step`` if the run stops there: before its last step, with no validation gain in ``rules.patience`` steps."""
    return step if step < rules.steps and plateaued(history, rules.patience) else None


def best_choice(
    best: dict[str, Any] | None, step: int, metrics: dict[str, float], primary: str
) -> dict[str, Any] | None:
    """The best-validation record after the evaluation ``metrics`` at ``step``: this one where its accuracy beats
    ``best``'s, else ``best``."""
    acc = metrics.get(f"accuracy/{primary}")
    if acc is not None and (best is None or acc > best["val_accuracy"]):
        return {"step": step, "val_accuracy": acc, "val_loss": metrics["loss"]}
    return best


def diverged_after(diverged: tuple[int | None, ...], losses: Any, step: int) -> tuple[int | None, ...]:
    """``diverged`` after the ``losses`` (one per setting) of ``step``: a setting keeps the first non-finite step."""
    values = np.atleast_1d(np.asarray(losses, np.float64))
    return tuple(step if d is None and not math.isfinite(v) else d for d, v in zip(diverged, values))


def after_evaluation(loop: LoopState, val: Sequence[dict[str, float]], rules: LoopRules) -> LoopState:
    """The loop state after the evaluation ``val`` (one metrics dict per setting) at ``loop.step``: divergence, the
    evaluations the early stop reads, the best-validation choice and the early stop (the last two: one run only)."""
    step, first = loop.step, val[0]
    acc = first.get(f"accuracy/{rules.primary}")
    history = loop.history + ((step, acc, first["loss"]),) if rules.patience and acc is not None else loop.history
    best = best_choice(loop.best, step, first, rules.primary) if rules.keep_best else loop.best
    return dataclasses.replace(
        loop,
        diverged=diverged_after(loop.diverged, [m["loss"] for m in val], step),
        history=history,
        best=best,
        new_best=best is not loop.best,
        val=tuple(val),
        stopped_at=early_stop(history, step, rules),
    )


def resumed_loop(
    start: int, history: Sequence[Evaluation], best: dict[str, Any] | None, settings: int | None, rules: LoopRules
) -> LoopState:
    """The loop state at step ``start`` (0, or a checkpoint's): a run that had plateaued there stops at once, as the
    uninterrupted run did."""
    return LoopState(
        start, (None,) * (settings or 1), tuple(history), best, stopped_at=early_stop(history, start, rules)
    )


# --------------------------------------------------------------------------- the loop


@dataclasses.dataclass
class Fitted:
    """What ``fit`` hands back: the final state and data, the test evaluation, and how the run went."""

    state: TrainState
    data: data_lib.PreparedData
    test_metrics: list[dict[str, float]]  # one per setting (one for a single run)
    predictions: dict[str, np.ndarray]  # (N,) or (S, N)
    resumed_from: int | None
    samples_per_s: float | None  # summed over settings; None when too few steps were timed
    diverged: list[int | None]  # per setting: the step its loss stopped being finite
    devices: list[str]
    val_metrics: list[dict[str, float]] = dataclasses.field(default_factory=list)  # the last evaluation's, per setting
    best: dict[str, Any] | None = None  # one run: the best-validation checkpoint's step, val and test metrics
    stopped_at: int | None = None  # one run: the step of an early stop (the state is then the best checkpoint's)
    settings_per_process: int | None = None  # a sweep whose settings are split over a process group: this one's share


@dataclasses.dataclass(frozen=True)
class _Run:
    """What the loop's sections work with, fixed once set up: config, data, devices, compiled steps, files."""

    cfg: TrainConfig
    plateau_cfg: TrainConfig  # cfg with its plateau patience in evaluations (_plateau_config)
    workdir: Path
    data: data_lib.PreparedData
    val_name: str  # the validation split, as the eval lines of metrics.jsonl name it
    mesh: jax.sharding.Mesh | None
    group: bool  # a process group (jaxgest.devices.distributed)
    primary: bool  # this process writes the files (process 0 of a group)
    settings: int | None  # S stacked settings of a sweep; None: one run
    train_step: Callable
    eval_step: Callable
    weights: Any  # placed on the mesh
    mgr: Any  # WORKDIR/checkpoints/
    best_mgr: Any  # WORKDIR/best/ (one run with best_checkpoint), else None
    log: Any  # metrics.jsonl (_NoLog in a process other than 0)

    def close(self) -> None:
        """The log (its TensorBoard writer's thread) and the checkpoint managers (their orbax threads)."""
        self.log.close()
        self.mgr.close()
        if self.best_mgr is not None:
            self.best_mgr.close()


def _holding_workdir(fit_fn: Callable[..., Fitted]) -> Callable[..., Fitted]:
    """``fit`` with WORKDIR/.lock held (jaxgest.runs.checkpoint.workdir_lock): one run per workdir at a time."""

    @functools.wraps(fit_fn)
    def locked(task: Task, data_cfg: data_lib.DataConfig, train_cfg: TrainConfig, workdir: str | Path, *args, **kw):
        with checkpoint.workdir_lock(workdir):
            return fit_fn(task, data_cfg, train_cfg, workdir, *args, **kw)

    return locked


@_holding_workdir
def fit(
    task: Task,
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    workdir: str | Path,
    make_program: Callable[[optax.GradientTransformation, Callable | None], Program],
    weights: Any,
    *,
    record: Callable[[data_lib.PreparedData], dict[str, Any]],
    record_name: str = checkpoint.RUN_RECORD,
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    progress: bool = True,
    desc: str = "train",
) -> Fitted:
    """Train ``make_program(tx)`` on ``data_cfg``, evaluating and checkpointing; resume if ``workdir`` holds the run.

    ``make_program(tx, augment)`` builds the steps (``augment`` None without augmentation);
    ``weights`` are the loss weights the program's steps take (stacked for S settings);
    ``record(data)`` is the run record written to ``record_name``; ``init_params`` may replace
    freshly initialised variables (stage-wise training). One run stops on a non-finite loss; a
    setting of a sweep that diverges is marked and the others go on.
    """
    from tqdm.auto import tqdm

    workdir = Path(workdir)
    primary = distributed.is_primary()  # a process group: every process reads the data and the workdir, 0 writes
    progress = progress and primary
    group = distributed.process_count() > 1

    # ---- set up: the data and run.json, the program on its devices, its state (fresh or the latest checkpoint)
    data = _data_and_record(data_cfg, train_cfg, workdir, record, record_name, primary)
    program, state = _first_state(task, data_cfg, train_cfg, data, make_program, init_params)
    k = program.settings
    mesh = _mesh(train_cfg, k, group, primary)
    mgr = checkpoint.manager(workdir, train_cfg.keep_checkpoints, set_aside=True)
    state, resumed_from = _resume(mgr, state)
    start = _step_of(state)
    state = mesh_lib.place(state, mesh)
    settings_here = _settings_here(state, mesh)
    train_step, eval_step = _compiled(program, mesh, group)
    run = _Run(
        cfg=train_cfg,
        plateau_cfg=_plateau_config(train_cfg, len(data.train_labels)),
        workdir=workdir,
        data=data,
        val_name=data.validation.get("split") or data_cfg.test_split,
        mesh=mesh,
        group=group,
        primary=primary,
        settings=k,
        train_step=train_step,
        eval_step=eval_step,
        weights=mesh_lib.place(jax.tree_util.tree_map(jnp.asarray, weights), mesh),
        mgr=mgr,
        log=MetricsLog(workdir / "metrics.jsonl", resume_step=start) if primary else _NoLog(),
        best_mgr=checkpoint.manager(workdir / "best", 1) if k is None and train_cfg.best_checkpoint else None,
    )
    if resumed_from is not None and progress:
        tqdm.write(f"resuming {workdir} from step {resumed_from} of {train_cfg.steps}", file=sys.stderr)  # by the bar
    rules = _rules(task, data_cfg, train_cfg, run)
    history = _eval_history(workdir / "metrics.jsonl", task.primary, start) if rules.patience else []
    loop = resumed_loop(start, history, _best_so_far(run), k, rules)

    # ---- train: metrics stay on device, fetched one log interval behind; every setting sees the same batch
    end = train_cfg.steps if loop.stopped_at is None else start
    batches = data_lib.Prefetch(
        data_lib.train_batches(
            data.train,
            data.train_labels,
            batch_size=train_cfg.batch_size,
            frames=train_cfg.frames,
            seed=train_cfg.seed,
            start_step=start,
            num_steps=max(0, end - start),
            crop=train_cfg.crop,
            rows=mesh_lib.process_rows(train_cfg.batch_size, mesh),
        )
    )  # a process builds only its rows
    bar = tqdm(total=train_cfg.steps, initial=start, desc=desc, unit="step", disable=not progress, dynamic_ncols=True)
    in_flight = cpu.InFlight(2)
    timed_since = None
    stop = contextlib.ExitStack()
    try:
        asked = stop.enter_context(_stop_requests(not group))
        for step in range(start, end):
            # -- a stop request (SIGTERM, Ctrl-C; in a process group, any process's): keep every step done, stop
            if group and not asked and distributed.preempted(step):  # all processes stop at one step
                asked.append(signal.SIGTERM)
            if asked:
                raise _interrupted(run, state, loop, asked[0], bar)
            # -- the train step, never far ahead of the devices (a sharded step can deadlock: jaxgest.devices.cpu)
            batch = mesh_lib.shard_batch(next(batches), mesh)
            if step == start:  # on CPU a step too large for the memory is killed without a word: refuse it here
                memory.check_fits(run.train_step, state, batch, run.weights, batch_size=train_cfg.batch_size)
            state, metrics = run.train_step(state, batch, run.weights)
            in_flight.admit(metrics["loss"])
            if step == start + 1:  # the first step compiles; time from the second on
                jax.block_until_ready(metrics["loss"])
                timed_since = time.perf_counter()
            loop = dataclasses.replace(loop, step=step + 1)
            # -- log: the last interval's metrics (ready by now) are written, this one's wait on device
            if rules.logs_at(loop.step):
                loop = dataclasses.replace(_write_train_log(run, loop, bar), pending=(loop.step, metrics))
            # -- evaluate; then decide: the learning rate (reduce on plateau), best checkpoint, early stop
            if rules.evaluates_at(loop.step):
                loop = _write_train_log(run, loop, bar)
                state, val = _evaluate(run, state, loop.step)
                loop = after_evaluation(loop, val, rules)
                if loop.new_best:
                    _save_best(run, state, loop.best)
                if loop.stopped_at is not None:
                    run.log.write(
                        {"event": "early_stop", "step": loop.step, "patience": rules.patience, "best": loop.best}
                    )
                    bar.update(1)
                    break
            bar.update(1)
        loop = _write_train_log(run, loop, bar)
        jax.block_until_ready(state)
    except BaseException:
        run.close()  # the TensorBoard writer's thread ends with the run, whatever stopped it
        raise
    finally:
        stop.close()
        bar.close()
        batches.close()

    # ---- finish: the result's state (an early stop: the best checkpoint's), test evaluations, the files closed
    if not loop.val and k is None and start == end:  # resumed where it had ended: its last evaluation, as logged
        loop = dataclasses.replace(loop, val=_last_logged_eval(workdir, start))
    samples_per_s = _throughput(timed_since, loop.step - start - 1, train_cfg.batch_size * (k or 1))
    if loop.stopped_at is not None and run.best_mgr is not None and loop.best is not None:
        state = _restore_best(run, state, loop.best["step"])
        if progress:
            tqdm.write(
                f"early stop at step {loop.stopped_at} of {train_cfg.steps} (no validation gain in "
                f"{rules.patience} steps); the result is the best-validation checkpoint, step "
                f"{loop.best['step']}",
                file=sys.stderr,
            )
    host, test, preds = _test(run, state, task, progress)
    run.mgr.close()
    best = _test_best(run, state, task, loop.best)
    if run.best_mgr is not None:
        run.best_mgr.close()
    run.log.close()
    devices = [str(d) for d in (mesh.devices.flat if mesh is not None else jax.devices()[:1])]
    return Fitted(
        host,
        data,
        test,
        preds,
        resumed_from,
        samples_per_s,
        list(loop.diverged),
        devices,
        list(loop.val),
        best,
        loop.stopped_at,
        settings_here,
    )


# --------------------------------------------------------------------------- the loop's sections, in their order


def _data_and_record(
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    workdir: Path,
    record: Callable[[data_lib.PreparedData], dict[str, Any]],
    record_name: str,
    primary: bool,
) -> data_lib.PreparedData:
    """The prepared data (a resumed run keeps its normalisers) and its run record, written once the workdir is
    known to hold no other experiment (``check_resume_record``)."""
    record_path = workdir / record_name
    old_norm = checkpoint.normalizers_of(checkpoint.read_run(workdir, record_name)) if record_path.exists() else None
    # an augmenting step standardises on device, after augmenting: the host hands it raw training features
    data = data_lib.prepare_data(data_cfg, old_norm, standardize_train=not train_cfg.augment.ops)
    rec = record(data)
    if record_path.exists():
        check_resume_record(record_path, rec)
    distributed.barrier("fit: run record read")  # no process reads the old run.json after process 0 replaces it
    if primary:
        shards.atomic_write_bytes(record_path, json.dumps(rec, indent=1).encode())  # a kill leaves no half run.json
    return data


def _first_state(
    task: Task,
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    data: data_lib.PreparedData,
    make_program: Callable,
    init_params: Callable | None,
) -> tuple[Program, TrainState]:
    """The program and its initial state (S copies of one initialisation for a sweep), on the host."""
    bs = train_cfg.batch_size
    data_lib.check_batch_memory(data.train, max(bs, train_cfg.eval_batch_size or bs), train_cfg.frames)
    example = data_lib.make_batch(data.train, data.train_labels, np.arange(1), train_cfg.frames)
    variables = steps.init_variables(task, example, train_cfg.seed)
    if init_params is not None:
        variables = init_params(variables)
    tx = steps.make_optimizer(train_cfg)
    program = make_program(tx, augmentation(train_cfg, data, task.streams, data_cfg.modality))
    state = steps.create_state(task, variables, train_cfg, tx)
    return program, state if program.settings is None else checkpoint.stack([state] * program.settings)


def _mesh(train_cfg: TrainConfig, settings: int | None, group: bool, primary: bool) -> jax.sharding.Mesh | None:
    """The devices: one; a mesh of all (data_parallel, and always in a process group, which shards the batch over
    all its devices); or for a sweep in a process group, each process training its share of the settings."""
    mesh = mesh_lib.data_mesh() if train_cfg.data_parallel or group else None
    if settings is not None and group:
        mesh = mesh_lib.settings_mesh(settings) or mesh
        if primary:
            print(
                f"sweep: {settings} settings over {distributed.process_count()} processes, "
                + (
                    f"{settings // distributed.process_count()} each"
                    if mesh_lib.splits_settings(mesh)
                    else "all of them in every process (the count does not divide over the processes)"
                ),
                file=sys.stderr,
            )
    bs, eval_bs = train_cfg.batch_size, train_cfg.eval_batch_size or train_cfg.batch_size
    if mesh is not None and (bs % mesh.shape["data"] or eval_bs % mesh.shape["data"]):  # split settings: a process's
        raise UserError(f"batch sizes {bs}/{eval_bs} must divide over {mesh.shape['data']} devices")
    return mesh


def _step_of(state: TrainState) -> int:
    """The step of a state (of its first setting: a sweep's settings step together)."""
    return int(np.asarray(jax.device_get(state.step)).reshape(-1)[0])


def _resume(mgr, state: TrainState) -> tuple[TrainState, int | None]:
    """The latest good checkpoint of ``mgr`` (``state``: its template) and its step; ``state`` and None without one."""
    if mgr.latest_step() is None:
        return state, None
    try:
        state = checkpoint.restore(mgr, state, set_aside=True)
    except BaseException:
        mgr.close()  # before the error reaches the CLI: no orbax thread left to fail at exit
        raise
    return state, _step_of(state)  # the newest good one


def _compiled(program: Program, mesh: jax.sharding.Mesh | None, group: bool) -> tuple[Callable, Callable]:
    """The program's (train_step, eval_step), jitted over ``mesh``, the train step donating its state.

    A process group reads the whole state, metrics and predictions on every process: replicated outputs (split
    settings: the state stays split, mesh_lib.gather collects it for a checkpoint).
    """
    whole = {"out_shardings": mesh_lib.replicated(mesh)} if group else {}
    split = mesh_lib.splits_settings(mesh)
    train_out = {"out_shardings": (mesh_lib.settings_sharding(mesh), mesh_lib.replicated(mesh))} if split else whole
    return (
        cpu.jit(mesh_lib.over_settings(program.train_step, mesh), donate_argnums=0, **train_out),
        cpu.jit(mesh_lib.over_settings(program.eval_step, mesh), **whole),
    )


def _settings_here(state: TrainState, mesh: jax.sharding.Mesh | None) -> int | None:
    """The settings this process trains, where a sweep's settings are split over a process group (else None)."""
    if not mesh_lib.splits_settings(mesh):
        return None
    return int(jax.tree_util.tree_leaves(state.params)[0].addressable_shards[0].data.shape[0])


def _rules(task: Task, data_cfg: data_lib.DataConfig, train_cfg: TrainConfig, run: _Run) -> LoopRules:
    """The loop's rules. Early stop: one run with a validation that is not the test split; decided from the logged
    evaluations, so a resumed run stops where the uninterrupted one did (not in a process group: process 0 alone
    has the log)."""
    one = run.settings is None
    patience = train_cfg.early_stop_patience if one and not run.group and run.val_name != data_cfg.test_split else 0
    return LoopRules(
        train_cfg.steps,
        train_cfg.log_every,
        train_cfg.eval_every,
        task.primary,
        patience,
        keep_best=run.best_mgr is not None,
    )


def _best_so_far(run: _Run) -> dict[str, Any] | None:
    """best.json of a resumed run that keeps the best checkpoint (None: none yet)."""
    path = run.workdir / "best" / "best.json"
    return json.loads(path.read_text()) if run.best_mgr is not None and path.exists() else None


def _stop_if_not_finite(run: _Run, losses: Any, step: int, what: str) -> None:
    """One run stops on a non-finite loss, its last good checkpoint kept (a sweep marks the setting: diverged_after)."""
    if run.settings is not None:
        return
    for v in np.atleast_1d(np.asarray(losses, np.float64)):
        if not math.isfinite(v):
            raise NonFiniteLossError(
                f"step {step}: {what} loss is {v}; stopped. {_latest(run.mgr).capitalize()} "
                f"in {run.workdir / 'checkpoints'}"
            )


def _interrupted(run: _Run, state: TrainState, loop: LoopState, signum: int, bar) -> TrainingInterrupted:
    """A stop request before step ``loop.step``: the pending log line and a checkpoint of every step done are
    written (data order and keys are functions of the step: the same command resumes exactly)."""
    _write_train_log(run, loop, bar)
    if run.mgr.latest_step() != loop.step:
        checkpoint.save(run.mgr, mesh_lib.gather(state, run.mesh), loop.step)
    name = signal.Signals(signum).name
    run.log.write({"event": "interrupted", "step": loop.step, "signal": name})
    return TrainingInterrupted(
        f"{name} at step {loop.step} of {run.cfg.steps}: checkpoint saved in {run.workdir}; "
        "give the same command again to resume",
        signum,
        loop.step,
    )


def _write_train_log(run: _Run, loop: LoopState, bar) -> LoopState:
    """``loop`` with its pending train metrics fetched, checked finite and written (metrics.jsonl, the bar)."""
    if loop.pending is None:
        return loop
    step, metrics = loop.pending
    values = {name: np.asarray(v, np.float64) for name, v in jax.device_get(metrics).items()}
    if "learning_rate" in values:  # the step reports the base (plateau-scaled) rate; the schedule multiplies it
        values["learning_rate"] = np.asarray(
            steps.learning_rate_at(run.cfg, values["learning_rate"], step - 1), np.float64
        )
    _stop_if_not_finite(run, values["loss"], step, "training")
    diverged = diverged_after(loop.diverged, values["loss"], step)
    for i, row in enumerate(_per_setting(values, run.settings)):
        run.log.write(
            {"event": "train", "step": step, **_tag(i, run.settings), **{name: float(v) for name, v in row.items()}}
        )
    bar.set_postfix(_postfix(values, diverged, run.settings), refresh=False)
    return dataclasses.replace(loop, pending=None, diverged=diverged)


def _tag(i: int, settings: int | None) -> dict[str, int]:
    """What marks setting ``i``'s lines of metrics.jsonl: nothing for one run."""
    return {} if settings is None else {"setting": i}


def _postfix(values: dict[str, np.ndarray], diverged: tuple[int | None, ...], settings: int | None) -> dict[str, Any]:
    """The progress bar's summary of a train log line."""
    if settings is None:
        return {
            label: f"{float(values[n]):.4g}"
            for n, label in (("loss", "batch loss"), ("accuracy", "batch acc"), ("learning_rate", "lr"))
            if n in values
        }
    # the settings' losses weigh their terms differently: their batch accuracies compare, their losses do not
    best = (
        {"best batch acc": f"{np.nanmax(values['accuracy']):.4g}"}
        if "accuracy" in values
        else {"best ce": f"{np.nanmin(values['ce']):.4g}"}
        if "ce" in values
        else {}
    )
    return {**best, "diverged": sum(d is not None for d in diverged)}


def _evaluate(run: _Run, state: TrainState, step: int) -> tuple[TrainState, list[dict[str, float]]]:
    """The validation metrics at ``step`` (one dict per setting), logged and checkpointed, with the state's learning
    rate reduced where the validation loss plateaued (schedule plateau)."""
    val, _ = evaluate(
        run.eval_step,
        state,
        run.data.val,
        run.data.val_labels,
        run.weights,
        batch_size=run.cfg.eval_batch_size or run.cfg.batch_size,
        frames=run.cfg.frames,
        mesh=run.mesh,
        settings=run.settings,
        crop=eval_crop(run.cfg.crop),
    )
    val = [val] if run.settings is None else val
    val_loss = np.asarray([m["loss"] for m in val]).reshape(np.shape(state.plateau.best))
    _stop_if_not_finite(run, val_loss, step, "validation")
    if run.cfg.schedule == "plateau":
        state = _reduce_on_plateau(run, state, val_loss)
    scale = np.atleast_1d(np.asarray(jax.device_get(mesh_lib.gather(state.plateau.scale, run.mesh))))
    for i, m in enumerate(val):
        lr = steps.learning_rate_at(run.cfg, run.cfg.learning_rate * float(scale[i]), step - 1)
        run.log.write(
            {
                "event": "eval",
                "step": step,
                **_tag(i, run.settings),
                "split": run.val_name,
                **m,
                "learning_rate": float(lr),
            }
        )
    checkpoint.save(run.mgr, mesh_lib.gather(state, run.mesh), step)
    return state, val


def _reduce_on_plateau(run: _Run, state: TrainState, val_loss: np.ndarray) -> TrainState:
    """``state`` with its plateau counters and learning rate after the validation loss (``steps.plateau_update``)."""
    plateau, opt_state = steps.plateau_update(
        jax.device_get(mesh_lib.gather(state.plateau, run.mesh)),
        jax.device_get(mesh_lib.gather(state.opt_state, run.mesh)),
        val_loss,
        run.plateau_cfg,
        run.cfg.learning_rate,
    )
    return state.replace(
        plateau=mesh_lib.place(plateau, run.mesh),
        opt_state=mesh_lib.place(jax.tree_util.tree_map(jnp.asarray, opt_state), run.mesh),
    )


def _save_best(run: _Run, state: TrainState, best: dict[str, Any]) -> None:
    """The best-validation checkpoint, then best.json: a resumed run finds both or the old pair."""
    checkpoint.save(run.best_mgr, state, best["step"])
    run.best_mgr.wait_until_finished()
    if run.primary:
        (run.workdir / "best" / "best.json").write_text(json.dumps(best))


def _last_logged_eval(workdir: Path, upto: int) -> tuple[dict[str, float], ...]:
    """The metrics of the last validation evaluation that metrics.jsonl holds up to step ``upto`` (none: ())."""
    return tuple(
        {key: v for key, v in r.items() if key not in ("event", "step", "split", "learning_rate", "time")}
        for r in _logged_evals(workdir / "metrics.jsonl", upto)[-1:]
    )


def _throughput(timed_since: float | None, timed_steps: int, samples_per_step: int) -> float | None:
    """Training samples a second over the ``timed_steps`` steps after the compile, the clock started at the end of the
    first of them; None (JSON null, not a bare NaN token) when too few ran to time any."""
    if not timed_since or timed_steps <= 1:
        return None
    return (timed_steps - 1) * samples_per_step / (time.perf_counter() - timed_since)


def _restore_best(run: _Run, state: TrainState, step: int) -> TrainState:
    """The best-validation checkpoint of ``step`` (``state``: its template), placed as ``state`` was."""
    return mesh_lib.replicate(checkpoint.restore(run.best_mgr, jax.device_get(state), step), run.mesh)


def _test(
    run: _Run, state: TrainState, task: Task, progress: bool
) -> tuple[TrainState, list[dict[str, float]], dict[str, np.ndarray]]:
    """(the state on the host, test metrics per setting, predictions) of the final evaluation on every test sample,
    logged; predictions.npz holds every test sample's id, label, predicted classes and (where the model has them)
    class scores."""
    test, preds = evaluate(
        run.eval_step,
        state,
        run.data.test,
        run.data.test_labels,
        run.weights,
        batch_size=run.cfg.eval_batch_size or run.cfg.batch_size,
        frames=run.cfg.frames,
        mesh=run.mesh,
        settings=run.settings,
        progress=progress,
        **_test_clips(run, task),
    )
    test = [test] if run.settings is None else test
    host = jax.device_get(mesh_lib.gather(state, run.mesh))
    for i, (m, one) in enumerate(zip(test, _per_setting(host, run.settings))):
        run.log.write({"event": "test", "step": int(one.step), **_tag(i, run.settings), **m})
    if run.primary:
        np.savez(run.workdir / "predictions.npz", ids=run.data.test_ids, labels=run.data.test_labels, **preds)
    return host, test, preds


def _test_clips(run: _Run, task: Task) -> dict[str, Any]:
    """How a test sample is evaluated: its clips, the prediction they average, how a long sequence is cut."""
    return dict(clips=run.cfg.test_clips, primary=task.primary, crop=eval_crop(run.cfg.crop))


def _test_best(run: _Run, state: TrainState, task: Task, best: dict[str, Any] | None) -> dict[str, Any] | None:
    """The best-validation checkpoint's record with its test metrics (logged), where the run kept one."""
    if run.best_mgr is None or best is None:
        return None
    best_test, _ = evaluate(
        run.eval_step,
        _restore_best(run, state, best["step"]),
        run.data.test,
        run.data.test_labels,
        run.weights,
        batch_size=run.cfg.eval_batch_size or run.cfg.batch_size,
        frames=run.cfg.frames,
        mesh=run.mesh,
        **_test_clips(run, task),
    )
    run.log.write({"event": "test_best", "step": best["step"], **best_test})
    return {**best, "test": best_test}


def _logged_evals(path: Path, upto: int) -> list[dict[str, Any]]:
    """The validation evaluations of one run that its metrics.jsonl holds up to step ``upto``."""
    if not path.exists():
        return []
    return [
        r
        for r in report.read_metrics(path)
        if r.get("event") == "eval" and "setting" not in r and isinstance(r.get("step"), int) and r["step"] <= upto
    ]


def _eval_history(path: Path, primary: str, upto: int) -> list[tuple[int, float, float]]:
    """(step, accuracy, loss) of the validation evaluations a run logged up to step ``upto`` (resume: early stop)."""
    return [
        (r["step"], r[f"accuracy/{primary}"], r["loss"])
        for r in _logged_evals(path, upto)
        if f"accuracy/{primary}" in r
    ]


def _latest(mgr) -> str:
    step = mgr.latest_step()
    return "no checkpoint was written yet" if step is None else f"last good checkpoint kept at step {step}"


class _NoLog:
    """The metrics log of a process other than 0 in a process group: process 0 writes the one file."""

    def write(self, record: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


def _plateau_config(cfg: TrainConfig, num_train: int) -> TrainConfig:
    """``cfg`` with a patience in epochs turned into evaluations (at least one)."""
    if cfg.plateau_patience_epochs <= 0:
        return cfg
    evals = math.ceil(cfg.plateau_patience_epochs * num_train / cfg.batch_size / cfg.eval_every)
    return dataclasses.replace(cfg, plateau_patience=max(1, evals))


def accuracies(metrics: dict[str, float]) -> dict[str, float]:
    """{head: accuracy} of an evaluation's metrics."""
    return {k.split("/", 1)[1]: v for k, v in metrics.items() if k.startswith("accuracy/")}


SELECT = "select"  # WORKDIR/select/: the selection run of a refit


def train_and_evaluate(
    task: Task,
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    workdir: str | Path,
    *,
    weights: Any = None,
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    progress: bool = True,
    budget: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Train ``task`` on ``data_cfg``, evaluating and checkpointing; resume from ``workdir`` if it holds the run.

    ``init_params`` may replace freshly initialised variables (stage-wise training); ``budget``: the budget
    rule's record (``train_config.Budget``), kept in run.json. With ``train_cfg.refit`` and a carved
    validation, the run trains first on the training split less the validation (``WORKDIR/select/``, a run
    of its own, early stop included), then on the whole training split for the step count it ran, scaled
    to the same epochs (``refit_config``), which is the result.
    Returns the results dict also written to WORKDIR/results.json.
    """
    workdir = Path(workdir)
    extra = {"budget": budget} if budget is not None else {}
    if not (train_cfg.refit and data_cfg.val_split is None and data_cfg.val_fraction > 0):
        fitted = _fit_one(task, data_cfg, train_cfg, workdir, weights, init_params, progress, extra)
        return _write_results(workdir, _results(task, data_cfg, train_cfg, fitted))
    select = _fit_one(task, data_cfg, train_cfg, workdir / SELECT, weights, init_params, progress, extra)
    selected = _write_results(workdir / SELECT, _results(task, data_cfg, train_cfg, select))
    carved, held_out = len(select.data.train_labels), len(select.data.val_labels)
    ran = select.stopped_at or train_cfg.steps
    refit_cfg = refit_config(train_cfg, ran, carved, held_out)
    refit = {
        "selected_steps": ran,
        "early_stop": select.stopped_at is not None,
        "selection_clips": carved,
        "validation_clips": held_out,
        "train_clips": carved + held_out,
        "steps": refit_cfg.steps,
        "warmup_steps": refit_cfg.warmup_steps,
        "select_workdir": SELECT,
        "validation": select.data.validation,
        # what the command asked (--config WORKDIR repeats it, selection and refit): train_config and
        # data_config above are those of the refit itself
        "train_config": record_lib.jsonable(train_cfg),
        "data_config": record_lib.jsonable(data_cfg),
    }
    if progress:
        print(
            f"refit: {refit_cfg.steps:,} steps on all {carved + held_out:,} training clips = {ran:,} steps of the "
            f"selection run ({'early stop' if select.stopped_at else 'its budget'}) x {carved + held_out} / {carved} "
            f"clips; warmup {refit_cfg.warmup_steps:,}",
            file=sys.stderr,
        )
    whole = dataclasses.replace(data_cfg, val_fraction=0.0)
    fitted = _fit_one(task, whole, refit_cfg, workdir, weights, init_params, progress, {**extra, "refit": refit})
    results = _results(task, whole, refit_cfg, fitted)
    results["validation"] = {
        "split": None,
        "note": f"refit on the whole {data_cfg.train_split} split; its step count "
        f"chosen on the validation of {SELECT}/",
        "selection": select.data.validation,
    }
    results["val_accuracy"] = None
    refit = {k: v for k, v in refit.items() if k not in ("train_config", "data_config")}
    results["refit"] = {
        **refit,
        "selection_results": {
            k: selected[k] for k in ("test_accuracy", "val_accuracy", "best_val", "steps", "test_metrics")
        },
    }
    return _write_results(workdir, results)


def refit_config(cfg: TrainConfig, ran: int, carved: int, held_out: int) -> TrainConfig:
    """The refit's TrainConfig: ``ran`` steps over ``carved`` clips as the same epochs over ``carved + held_out``,
    warmup scaled alike, one evaluation at the end, no early stop, no best checkpoint (no validation is left)."""
    steps_ = max(1, math.ceil(ran * (carved + held_out) / max(1, carved)))
    warmup = round(cfg.warmup_steps * steps_ / cfg.steps)
    return dataclasses.replace(
        cfg,
        steps=steps_,
        warmup_steps=warmup,
        eval_every=steps_,
        early_stop_patience=0,
        best_checkpoint=False,
        refit=False,
    )


def _fit_one(
    task: Task,
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    workdir: Path,
    weights: Any,
    init_params: Callable | None,
    progress: bool,
    extra: dict[str, Any],
) -> Fitted:
    """One ``fit`` of the single-run program."""
    return fit(
        task,
        data_cfg,
        train_cfg,
        workdir,
        lambda tx, augment: single_program(task, tx, train_cfg.freeze, augment),
        task.weights if weights is None else weights,
        record=lambda data: run_record(task, train_cfg, data_cfg, data, extra=extra),
        init_params=init_params,
        progress=progress,
        desc=f"train {task.name}",
    )


def _write_results(workdir: Path, results: dict[str, Any]) -> dict[str, Any]:
    if distributed.is_primary():
        (Path(workdir) / "results.json").write_text(json.dumps(record_lib.jsonable(results), indent=1))
    return results


def _results(task: Task, data_cfg: data_lib.DataConfig, train_cfg: TrainConfig, fitted: Fitted) -> dict[str, Any]:
    """results.json of one fit."""
    (test,) = fitted.test_metrics
    val = fitted.val_metrics[0] if fitted.val_metrics else {}
    best = fitted.best
    return {
        "task": task.name,
        "test_split": data_cfg.test_split,
        "validation": fitted.data.validation,
        "test_accuracy": test[f"accuracy/{task.primary}"],
        "val_accuracy": val.get(f"accuracy/{task.primary}"),
        "best_val": None
        if best is None
        else {
            "step": best["step"],
            "val_accuracy": best["val_accuracy"],
            "test_accuracy": best["test"][f"accuracy/{task.primary}"],
            "test_accuracies": accuracies(best["test"]),
        },
        "early_stop": None
        if fitted.stopped_at is None
        else {
            "step": fitted.stopped_at,
            "of": train_cfg.steps,
            "patience": train_cfg.early_stop_patience,
            "result": "the best-validation checkpoint",
        },
        "test_loss": test["loss"],
        "test_ce": test.get("ce"),
        "test_metrics": {
            "top1": test[f"accuracy/{task.primary}"],
            **{k: test[k] for k in ("top5", "mean_class") if k in test},
        },
        "test_samples": test["samples"],
        "test_clips": train_cfg.test_clips,  # > 1: scores averaged over that many windows per test sample
        "accuracies": accuracies(test),
        "steps": int(fitted.state.step),
        "resumed_from": fitted.resumed_from,
        "train_samples_per_s": fitted.samples_per_s,
        "params_sha256": checkpoint.params_sha256(fitted.state.params),
        "devices": fitted.devices,
        **distributed.describe(),  # a process group: "processes" (nothing for one process)
    }
