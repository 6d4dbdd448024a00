"""The training loop: one loop for a single run and for a sweep of S loss-weight settings.

A ``Program`` says what the loop runs: the pure steps of ``jaxgest.steps`` over one state
(``single_program``), or the same steps vmapped over S stacked states (``jaxgest.sweep``).
Everything else (data, resume, evaluation, reduce-on-plateau, checkpoints, logging, timing)
is this module's ``fit``, written once::

    WORKDIR/run.json        model/train/data configs, classes, input normalisers (sweep.json for a sweep)
    WORKDIR/metrics.jsonl   one JSON object per log or eval event (with "setting": k in a sweep)
    WORKDIR/checkpoints/    orbax CheckpointManager: the state (params, batch stats, optimizer, plateau, step)
    WORKDIR/results.json    final test metrics, throughput, params_sha256
    WORKDIR/predictions.npz every test sample's id, label and predictions
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jaxgest import checkpoint, cpu, report, shards, steps
from jaxgest import data as data_lib
from jaxgest import record as record_lib
from jaxgest.errors import UserError
from jaxgest.steps import TrainConfig, TrainState
from jaxgest.task import Task


class NonFiniteLossError(UserError, FloatingPointError):
    """Training produced a NaN/inf loss; the last good checkpoint is kept."""


class ResumeMismatchError(UserError):
    """A workdir that holds another experiment than the one asked for."""


# --------------------------------------------------------------------------- programs


@dataclasses.dataclass(frozen=True)
class Program:
    """What the loop runs: ``train_step(state, batch, weights) -> (state, metrics)`` and ``eval_step``
    over one state (``settings`` None) or over S stacked states sharing each batch (``settings`` S)."""

    train_step: Callable
    eval_step: Callable
    settings: int | None = None


def single_program(task: Task, tx: optax.GradientTransformation, freeze: tuple[str, ...]) -> Program:
    """The steps of one run."""
    return Program(steps.make_train_step(task, tx, freeze), steps.make_eval_step(task))


def unstack(tree: Any, k: int) -> Any:
    """Setting ``k`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def _per_setting(tree: Any, settings: int | None) -> list[Any]:
    """[tree] for one run; [setting 0, ..., setting K-1] of a stacked tree."""
    return [tree] if settings is None else [unstack(tree, i) for i in range(settings)]


# --------------------------------------------------------------------------- evaluation


def _head_metrics(loss_sum: float, weight_sum: float, preds: dict[str, np.ndarray], labels: np.ndarray) -> dict[str, float]:
    """Loss and the accuracy of every head; a ``<name>/correct`` + ``<name>/count`` pair pools its sums."""
    metrics = {"loss": float(loss_sum) / max(weight_sum, 1.0), "samples": int(weight_sum)}
    for k, p in preds.items():
        if k.endswith("/correct") and f"{k[:-8]}/count" in preds:
            metrics[f"accuracy/{k[:-8]}"] = float(p.sum() / max(preds[f"{k[:-8]}/count"].sum(), 1.0))
        elif not (k.endswith("/count") and f"{k[:-6]}/correct" in preds):
            metrics[f"accuracy/{k}"] = float((p == labels).mean()) if len(labels) else 0.0
    return metrics


def evaluate(
    eval_step: Callable,
    state: TrainState,
    streams: dict[str, data_lib.Ragged],
    labels: np.ndarray,
    weights: Any,
    *,
    batch_size: int,
    frames: int,
    mesh: jax.sharding.Mesh | None = None,
    settings: int | None = None,
    progress: bool = False,
) -> tuple[Any, dict[str, np.ndarray]]:
    """Loss and accuracy of every prediction head over every sample (last batch padded and masked).

    Returns (metrics, predictions): predictions[name] is (N,) in sample order ((S, N) for S
    stacked ``settings``, whose metrics are then a list of S dicts). A pair of float outputs
    ``<name>/correct`` and ``<name>/count`` (per-sample sums, e.g. over frames) gives
    ``accuracy/<name>`` = sum(correct) / sum(count) instead.
    """
    from tqdm.auto import tqdm

    loss_sum, weight_sum, preds = np.zeros(() if settings is None else (settings,)), 0.0, {}
    batches = data_lib.eval_batches(streams, labels, batch_size=batch_size, frames=frames)
    total = data_lib.num_eval_batches(len(labels), batch_size)
    for batch in tqdm(batches, total=total, desc="evaluate", unit="batch", disable=not progress, leave=False):
        out = jax.device_get(eval_step(state, data_lib.shard_batch(batch, mesh), weights))
        valid = batch["weight"] > 0
        loss_sum = loss_sum + np.asarray(out.pop("loss_sum"), np.float64)
        weight_sum += float(np.asarray(out.pop("weight_sum")).reshape(-1)[0])
        for k, v in out.items():
            preds.setdefault(k, []).append(np.asarray(v)[..., valid])
    preds = {k: np.concatenate(v, axis=-1) for k, v in preds.items()}
    if settings is None:
        return _head_metrics(loss_sum, weight_sum, preds, labels), preds
    return [_head_metrics(loss_sum[i], weight_sum, {k: v[i] for k, v in preds.items()}, labels) for i in range(settings)], preds


# --------------------------------------------------------------------------- run records


def run_record(task: Task, train_cfg: TrainConfig, data_cfg: data_lib.DataConfig, data: data_lib.PreparedData,
               weights: Any = None) -> dict[str, Any]:
    """run.json: what evaluation, resume and staged training read back."""
    return {
        "task": task.name,
        "model_config": record_lib.jsonable(task.config) if dataclasses.is_dataclass(task.config) else None,
        "train_config": record_lib.jsonable(train_cfg),
        "data_config": record_lib.jsonable(data_cfg),
        "classes": data.classes,
        "normalizers": {s: n.to_dict() for s, n in data.normalizers.items()},
        "weights": record_lib.jsonable(jax.device_get(task.weights if weights is None else weights)),
    }


RESUMABLE_FIELDS = frozenset({"steps", "eval_every", "log_every", "keep_checkpoints", "data_parallel"})  # data_parallel: same values


def check_resume_record(path: Path, record: dict[str, Any]) -> None:
    """A workdir may be resumed (and extended with more steps) only by the same experiment."""
    old = checkpoint.read_run(Path(path).parent, Path(path).name)
    # a field that a run.json predates counts as its default (the run was made with it)
    old["data_config"] = record_lib.jsonable(checkpoint.data_config_of(old))
    strip = lambda r: {**r, "train_config": {k: v for k, v in r["train_config"].items() if k not in RESUMABLE_FIELDS},
                       "normalizers": None}  # fmt: skip
    if strip(old) != strip(record):
        diff = [k for k in record if strip(old).get(k) != strip(record).get(k)]
        raise ResumeMismatchError(f"{path}: workdir holds a different experiment (differs in {diff}); use a new --workdir")


class MetricsLog:
    """Appends JSON lines to WORKDIR/metrics.jsonl.

    ``resume_step``: the step the run goes on from; lines the killed run wrote after it (they are
    written again) and a torn last line are dropped first, so the log reads as one uninterrupted run.
    """

    def __init__(self, path: Path, resume_step: int = 0):
        self.path = path
        if path.exists():
            kept = [r for r in report.read_metrics(path) if not (isinstance(r.get("step"), int) and r["step"] > resume_step)]
            if len(kept) != len(path.read_text().splitlines()):
                shards.atomic_write_bytes(path, "".join(json.dumps(r) + "\n" for r in kept).encode())

    def write(self, record: dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record_lib.jsonable(record)) + "\n")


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


def _latest(mgr) -> str:
    step = mgr.latest_step()
    return "no checkpoint was written yet" if step is None else f"last good checkpoint kept at step {step}"


def _holding_workdir(fit_fn: Callable[..., "Fitted"]) -> Callable[..., "Fitted"]:
    """``fit`` with WORKDIR/.lock held (jaxgest.checkpoint.workdir_lock): one run per workdir at a time."""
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
    make_program: Callable[[optax.GradientTransformation], Program],
    weights: Any,
    *,
    record: Callable[[data_lib.PreparedData], dict[str, Any]],
    record_name: str = checkpoint.RUN_RECORD,
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    progress: bool = True,
    desc: str = "train",
) -> Fitted:
    """Train ``make_program(tx)`` on ``data_cfg``, evaluating and checkpointing; resume if ``workdir`` holds the run.

    ``weights`` are the loss weights the program's steps take (stacked for S settings);
    ``record(data)`` is the run record written to ``record_name``; ``init_params`` may replace
    freshly initialised variables (stage-wise training). One run stops on a non-finite loss; a
    setting of a sweep that diverges is marked and the others go on.
    """
    from tqdm.auto import tqdm

    workdir = Path(workdir)
    record_path = workdir / record_name
    old_norm = checkpoint.normalizers_of(checkpoint.read_run(workdir, record_name)) if record_path.exists() else None
    data = data_lib.prepare_data(data_cfg, old_norm)
    rec = record(data)
    if record_path.exists():
        check_resume_record(record_path, rec)
    shards.atomic_write_bytes(record_path, json.dumps(rec, indent=1).encode())  # a kill never leaves half a run.json

    # ---- state: init (S copies of one initialisation for a sweep), or resume from the latest checkpoint
    frames, bs = train_cfg.frames, train_cfg.batch_size
    eval_bs = train_cfg.eval_batch_size or bs
    mesh = data_lib.data_mesh() if train_cfg.data_parallel else None
    if mesh is not None and (bs % mesh.size or eval_bs % mesh.size):
        raise UserError(f"batch sizes {bs}/{eval_bs} must divide over {mesh.size} devices")
    data_lib.check_batch_memory(data.train, max(bs, eval_bs), frames)
    example = data_lib.make_batch(data.train, data.train_labels, np.arange(1), frames)
    variables = steps.init_variables(task, example, train_cfg.seed)
    if init_params is not None:
        variables = init_params(variables)
    tx = steps.make_optimizer(train_cfg)
    program = make_program(tx)
    k = program.settings
    state = steps.create_state(task, variables, train_cfg, tx)
    if k is not None:
        state = checkpoint.stack([state] * k)
    mgr = checkpoint.manager(workdir, train_cfg.keep_checkpoints, set_aside=True)
    resumed_from = mgr.latest_step()
    if resumed_from is not None:
        try:
            state = checkpoint.restore(mgr, state, set_aside=True)
        except BaseException:
            mgr.close()  # before the error reaches the CLI: no orbax thread left to fail at exit
            raise
        resumed_from = int(np.asarray(jax.device_get(state.step)).reshape(-1)[0])  # the newest good one
    state = data_lib.replicate(state, mesh)
    weights = data_lib.replicate(jax.tree_util.tree_map(jnp.asarray, weights), mesh)
    train_step = cpu.jit(program.train_step, donate_argnums=0)
    eval_step = cpu.jit(program.eval_step)
    start = int(np.asarray(state.step).reshape(-1)[0])
    log = MetricsLog(workdir / "metrics.jsonl", resume_step=start)
    diverged: list[int | None] = [None] * (k or 1)
    tag = (lambda i: {}) if k is None else (lambda i: {"setting": i})

    def check_finite(loss_S: Any, step: int, what: str) -> None:
        for i, v in enumerate(np.atleast_1d(np.asarray(loss_S, np.float64))):
            if not math.isfinite(v):
                if k is None:
                    raise NonFiniteLossError(f"step {step}: {what} loss is {v}; stopped. {_latest(mgr).capitalize()} "
                                             f"in {workdir / 'checkpoints'}")
                diverged[i] = step if diverged[i] is None else diverged[i]

    def run_eval(state: TrainState, step: int) -> TrainState:
        val, _ = evaluate(eval_step, state, data.val, data.val_labels, weights, batch_size=eval_bs, frames=frames,
                          mesh=mesh, settings=k)
        val = [val] if k is None else val
        val_loss = np.asarray([m["loss"] for m in val]).reshape(np.shape(state.plateau.best))
        check_finite(val_loss, step, "validation")
        plateau, opt_state = steps.plateau_update(jax.device_get(state.plateau), jax.device_get(state.opt_state), val_loss,
                                                  train_cfg, train_cfg.learning_rate)
        state = state.replace(plateau=data_lib.replicate(plateau, mesh),
                              opt_state=data_lib.replicate(jax.tree_util.tree_map(jnp.asarray, opt_state), mesh))
        scale = np.atleast_1d(np.asarray(plateau.scale))
        for i, m in enumerate(val):
            log.write({"event": "eval", "step": step, **tag(i), "split": data_cfg.val_split or data_cfg.test_split, **m,
                       "learning_rate": train_cfg.learning_rate * float(scale[i])})
        checkpoint.save(mgr, state, step)
        return state

    def log_train(step: int, metrics: dict[str, Any]) -> None:
        values = {name: np.asarray(v, np.float64) for name, v in jax.device_get(metrics).items()}
        check_finite(values["loss"], step, "training")
        for i, row in enumerate(_per_setting(values, k)):
            log.write({"event": "train", "step": step, **tag(i), **{name: float(v) for name, v in row.items()}})
        if k is None:
            shown = {n: f"{float(v):.4g}" for n, v in values.items() if n in ("loss", "accuracy", "learning_rate")}
        else:
            shown = {"best loss": f"{np.nanmin(values['loss']):.4g}", "diverged": sum(d is not None for d in diverged)}
        bar.set_postfix(shown, refresh=False)

    # ---- training: metrics stay on device, fetched one log interval behind; every setting sees the same batch
    batches = data_lib.Prefetch(
        data_lib.train_batches(data.train, data.train_labels, batch_size=bs, frames=frames, seed=train_cfg.seed,
                               start_step=start, num_steps=max(0, train_cfg.steps - start), crop=train_cfg.crop)
    )
    bar = tqdm(total=train_cfg.steps, initial=start, desc=desc, unit="step", disable=not progress, dynamic_ncols=True)
    pending: tuple[int, dict] | None = None
    timed_steps, timed_since = 0, None
    try:
        for step in range(start, train_cfg.steps):
            state, metrics = train_step(state, data_lib.shard_batch(next(batches), mesh), weights)
            if step == start + 1:  # the first step compiles; time from the second on
                jax.block_until_ready(metrics["loss"])
                timed_since, timed_steps = time.perf_counter(), 0
            timed_steps += 1
            done = step + 1
            if done % train_cfg.log_every == 0 or done == train_cfg.steps:
                if pending is not None:
                    log_train(*pending)
                pending = (done, metrics)
            if done % train_cfg.eval_every == 0 or done == train_cfg.steps:
                if pending is not None:
                    log_train(*pending)
                    pending = None
                state = run_eval(state, done)
            bar.update(1)
        if pending is not None:
            log_train(*pending)
        jax.block_until_ready(state)
    finally:
        bar.close()
        batches.close()
    elapsed = time.perf_counter() - timed_since if timed_since else float("nan")
    # None (JSON null, not a bare NaN token) when too few steps ran after the compile to time any
    samples_per_s = (timed_steps - 1) * bs * (k or 1) / elapsed if timed_since and timed_steps > 1 else None

    # ---- final evaluation on every test sample
    test, preds = evaluate(eval_step, state, data.test, data.test_labels, weights, batch_size=eval_bs, frames=frames,
                           mesh=mesh, settings=k, progress=progress)
    test = [test] if k is None else test
    host = jax.device_get(state)
    for i, (m, one) in enumerate(zip(test, _per_setting(host, k))):
        log.write({"event": "test", "step": int(one.step), **tag(i), **m})
    np.savez(workdir / "predictions.npz", ids=data.test_ids, labels=data.test_labels, **preds)
    mgr.close()
    devices = [str(d) for d in (mesh.devices.flat if mesh is not None else jax.devices()[:1])]
    return Fitted(host, data, test, preds, resumed_from, samples_per_s, diverged, devices)


def accuracies(metrics: dict[str, float]) -> dict[str, float]:
    """{head: accuracy} of an evaluation's metrics."""
    return {k.split("/", 1)[1]: v for k, v in metrics.items() if k.startswith("accuracy/")}


def train_and_evaluate(
    task: Task,
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    workdir: str | Path,
    *,
    weights: Any = None,
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``task`` on ``data_cfg``, evaluating and checkpointing; resume from ``workdir`` if it holds the run.

    ``init_params`` may replace freshly initialised variables (stage-wise training).
    Returns the results dict also written to WORKDIR/results.json.
    """
    fitted = fit(
        task, data_cfg, train_cfg, workdir, lambda tx: single_program(task, tx, train_cfg.freeze),
        task.weights if weights is None else weights, record=lambda data: run_record(task, train_cfg, data_cfg, data),
        init_params=init_params, progress=progress, desc=f"train {task.name}",
    )
    (test,) = fitted.test_metrics
    results = {
        "task": task.name,
        "test_split": data_cfg.test_split,
        "test_accuracy": test[f"accuracy/{task.primary}"],
        "test_loss": test["loss"],
        "test_samples": test["samples"],
        "accuracies": accuracies(test),
        "steps": int(fitted.state.step),
        "resumed_from": fitted.resumed_from,
        "train_samples_per_s": fitted.samples_per_s,
        "params_sha256": checkpoint.params_sha256(fitted.state.params),
        "devices": fitted.devices,
    }
    (Path(workdir) / "results.json").write_text(json.dumps(record_lib.jsonable(results), indent=1))
    return results
