"""Train state, pure train/eval steps, the training loop, checkpoints and resume.

The loop is generic over a ``Task`` (model + loss + predictions), so Res-TCN, the
hallucination network and the LSTM share one step, one loop and one checkpoint layout:

    WORKDIR/run.json        model/train/data configs, classes, input normalisers (what evaluate needs)
    WORKDIR/metrics.jsonl   one JSON object per log or eval event
    WORKDIR/checkpoints/    orbax CheckpointManager: state (params, batch stats, optimizer, plateau, step)
    WORKDIR/results.json    final test metrics, throughput, params_sha256
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct, traverse_util

from jaxgest import data as data_lib

Batch = dict[str, Any]
Params = Any


class NonFiniteLossError(FloatingPointError):
    """Training produced a NaN/inf loss; the last good checkpoint is kept."""


class CheckpointMismatchError(ValueError):
    """A checkpoint in the workdir does not fit the model being trained."""


# --------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Optimisation and loop settings (defaults: the Res-TCN recipe of DESIGN.md section 2)."""

    steps: int = 2000
    batch_size: int = 64
    eval_batch_size: int = 0  # 0: same as batch_size
    frames: int = 300
    seed: int = 0
    optimizer: str = "sgd"  # sgd | adam
    learning_rate: float = 0.01
    momentum: float = 0.9
    nesterov: bool = True
    weight_decay: float = 0.0
    plateau_factor: float = 0.1
    plateau_patience: int = 10  # evaluations without improvement of the validation loss
    min_learning_rate: float = 1e-4
    eval_every: int = 200
    log_every: int = 50
    keep_checkpoints: int = 2
    crop: str = "random"  # training crop for sequences longer than `frames`: random | start | center
    freeze: tuple[str, ...] = ()  # parameter path prefixes that do not train, e.g. "net3d" or "net3d/unit0"
    data_parallel: bool = False  # shard batches over all devices of a jax.sharding Mesh


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where the data comes from and how it becomes (B, T, F) batches."""

    path: str
    streams: tuple[str, ...]
    train_split: str
    test_split: str
    val_split: str | None = None  # drives reduce-on-plateau; None: the test split
    standardize: bool = True
    align_3d: bool = False  # express (T, M, 25, 3) NTU-25 streams in a body-centred frame (skeleton.align_view)

    def feature_fns(self, ds: data_lib.Dataset) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
        """Per-stream feature functions for ``data_lib.load_split`` (the default ones where empty)."""
        if not self.align_3d:
            return {}
        from jaxgest import skeleton

        aligned = {s for s in self.streams if skeleton.alignable(ds.streams[s]["shape"])}
        if not aligned:
            raise data_lib.DatasetError(
                f"{ds.path / data_lib.MANIFEST}: align_3d needs a (T, M, 25, 3) NTU-25 stream among {list(self.streams)}"
            )
        return {s: skeleton.view_aligned_features for s in aligned}


@dataclasses.dataclass(frozen=True)
class Task:
    """What the generic loop needs from a model family.

    ``model.apply(variables, *[batch[s] for s in streams], batch["mask"], train=...)`` gives
    ``outputs``; ``loss_fn(outputs, batch, params, weights) -> (loss, metrics)``;
    ``predict_fn(outputs, batch) -> {name: (B,) int predictions}``; ``primary`` names the
    prediction reported as ``test_accuracy``; ``weights`` is the default loss-weight pytree.
    """

    name: str
    model: nn.Module
    streams: tuple[str, ...]
    loss_fn: Callable[[Any, Batch, Params, Any], tuple[jax.Array, dict[str, jax.Array]]]
    predict_fn: Callable[[Any, Batch], dict[str, jax.Array]]
    primary: str
    weights: Any
    config: Any = None


# --------------------------------------------------------------------------- state


class Plateau(struct.PyTreeNode):
    """Reduce-on-plateau state, driven by the validation loss at each evaluation."""

    best: jax.Array
    bad_evals: jax.Array
    scale: jax.Array

    @staticmethod
    def create() -> "Plateau":
        return Plateau(jnp.asarray(jnp.inf, jnp.float32), jnp.zeros((), jnp.int32), jnp.ones((), jnp.float32))


class TrainState(struct.PyTreeNode):
    """Everything resume needs, as arrays: step, params, batch stats, optimizer, plateau, key."""

    step: jax.Array
    params: Params
    batch_stats: Any
    opt_state: Any
    plateau: Plateau
    key: jax.Array


def _path_str(path: tuple[str, ...]) -> str:
    return "/".join(path)


def _matches(key: tuple[str, ...], prefix: str) -> bool:
    path, prefix = _path_str(key), prefix.strip("/")
    return path == prefix or path.startswith(prefix + "/")


def partition(params: Params, freeze: tuple[str, ...]) -> tuple[dict, dict]:
    """Split params into (trainable, frozen) flat dicts by path prefix ('net3d', 'net3d/unit0')."""
    flat = traverse_util.flatten_dict(params)
    unknown = [f for f in freeze if not any(_matches(k, f) for k in flat)]
    if unknown:
        raise ValueError(f"freeze {unknown} matches no parameter; top-level names: {sorted({k[0] for k in flat})}")
    frozen = {k for k in flat if any(_matches(k, f) for f in freeze)}
    return {k: v for k, v in flat.items() if k not in frozen}, {k: v for k, v in flat.items() if k in frozen}


def merge(trainable: dict, frozen: dict) -> Params:
    return traverse_util.unflatten_dict({**trainable, **frozen})


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """SGD (Nesterov momentum, decoupled-free L2 weight decay) or Adam; the lr is a hyperparameter
    in the optimizer state so reduce-on-plateau (and a vmapped sweep) can set it per run."""

    def build(learning_rate):
        if cfg.optimizer == "sgd":
            opt = optax.sgd(learning_rate, momentum=cfg.momentum or None, nesterov=cfg.nesterov)
        elif cfg.optimizer == "adam":
            opt = optax.adam(learning_rate)
        else:
            raise ValueError(f"unknown optimizer {cfg.optimizer!r} (sgd, adam)")
        if cfg.weight_decay:
            opt = optax.chain(optax.add_decayed_weights(cfg.weight_decay), opt)
        return opt

    return optax.inject_hyperparams(build)(learning_rate=cfg.learning_rate)


def init_variables(task: Task, example: Batch, seed: int) -> dict[str, Any]:
    """Model variables ({'params', 'batch_stats'?}) from an example batch."""
    inputs = [jnp.asarray(example[s][:1]) for s in task.streams]
    return task.model.init(jax.random.key(seed), *inputs, jnp.asarray(example["mask"][:1]), train=False)


def create_state(task: Task, variables: dict[str, Any], cfg: TrainConfig, tx: optax.GradientTransformation) -> TrainState:
    params = variables["params"]
    trainable, _ = partition(params, cfg.freeze)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=variables.get("batch_stats", {}),
        opt_state=tx.init(trainable),
        plateau=Plateau.create(),
        key=jax.random.key_data(jax.random.key(cfg.seed + 1)),
    )


# --------------------------------------------------------------------------- steps


def _apply(task: Task, params, batch_stats, batch: Batch, *, train: bool, key=None):
    variables = {"params": params}
    if batch_stats:
        variables["batch_stats"] = batch_stats
    inputs = [batch[s] for s in task.streams]
    if train:
        outputs, mutated = task.model.apply(
            variables, *inputs, batch["mask"], train=True, rngs={"dropout": key}, mutable=["batch_stats"]
        )
        return outputs, mutated.get("batch_stats", batch_stats)
    return task.model.apply(variables, *inputs, batch["mask"], train=False), batch_stats


def make_train_step(task: Task, tx: optax.GradientTransformation, freeze: tuple[str, ...] = ()):
    """``train_step(state, batch, weights) -> (state, metrics)``: pure; jit it where it is used."""

    def train_step(state: TrainState, batch: Batch, weights: Any) -> tuple[TrainState, dict[str, jax.Array]]:
        key = jax.random.fold_in(jax.random.wrap_key_data(state.key), state.step)
        trainable, frozen = partition(state.params, freeze)

        def loss_of(trainable_params):
            params = merge(trainable_params, frozen)
            outputs, new_stats = _apply(task, params, state.batch_stats, batch, train=True, key=key)
            loss, metrics = task.loss_fn(outputs, batch, params, weights)
            return loss, (metrics, new_stats)

        (loss, (metrics, new_stats)), grads = jax.value_and_grad(loss_of, has_aux=True)(trainable)
        updates, opt_state = tx.update(grads, state.opt_state, trainable)
        trainable = optax.apply_updates(trainable, updates)
        metrics = {**metrics, "loss": loss, "learning_rate": opt_state.hyperparams["learning_rate"]}
        new_state = state.replace(
            step=state.step + 1, params=merge(trainable, frozen), batch_stats=new_stats, opt_state=opt_state
        )
        return new_state, metrics

    return train_step


def make_eval_step(task: Task):
    """``eval_step(state, batch, weights) -> {"loss_sum", "weight_sum", name: (B,) predictions}``."""

    def eval_step(state: TrainState, batch: Batch, weights: Any) -> dict[str, jax.Array]:
        outputs, _ = _apply(task, state.params, state.batch_stats, batch, train=False)
        loss, _ = task.loss_fn(outputs, batch, state.params, weights)
        w = batch["weight"].sum()
        return {"loss_sum": loss * w, "weight_sum": w, **task.predict_fn(outputs, batch)}

    return eval_step


def plateau_update(plateau: Plateau, opt_state, val_loss: float, cfg: TrainConfig, lr0: float):
    """One evaluation's reduce-on-plateau bookkeeping (host side, between steps)."""
    improved = val_loss < float(plateau.best)
    best = min(val_loss, float(plateau.best))
    bad = 0 if improved else int(plateau.bad_evals) + 1
    scale = float(plateau.scale)
    if bad >= cfg.plateau_patience:
        scale, bad = max(scale * cfg.plateau_factor, cfg.min_learning_rate / lr0), 0
    lr = lr0 * scale
    opt_state.hyperparams["learning_rate"] = jnp.asarray(lr, jnp.asarray(opt_state.hyperparams["learning_rate"]).dtype)
    new = Plateau(jnp.asarray(best, jnp.float32), jnp.asarray(bad, jnp.int32), jnp.asarray(scale, jnp.float32))
    return new, opt_state


# --------------------------------------------------------------------------- data


@dataclasses.dataclass
class PreparedData:
    """In-memory, standardised train and test streams of one experiment."""

    classes: list[str]
    train: dict[str, data_lib.Ragged]
    train_labels: np.ndarray
    test: dict[str, data_lib.Ragged]
    test_labels: np.ndarray
    val: dict[str, data_lib.Ragged]
    val_labels: np.ndarray
    normalizers: dict[str, data_lib.Normalizer]
    test_ids: np.ndarray


def prepare_data(cfg: DataConfig, normalizers: dict[str, data_lib.Normalizer] | None = None) -> PreparedData:
    """Open the dataset, load the splits' streams, fit (or reuse) the per-feature normalisers."""
    ds = data_lib.open_dataset(cfg.path)
    features = cfg.feature_fns(ds)
    train, train_labels, _ = data_lib.load_split(ds, cfg.train_split, cfg.streams, features=features)
    test, test_labels, test_idx = data_lib.load_split(ds, cfg.test_split, cfg.streams, features=features)
    if normalizers is None:
        normalizers = {
            s: data_lib.Normalizer.fit(r) if cfg.standardize else data_lib.Normalizer.identity(r.values.shape[1])
            for s, r in train.items()
        }
    norm = lambda streams: {s: data_lib.normalize(r, normalizers[s]) for s, r in streams.items()}
    train, test = norm(train), norm(test)
    if cfg.val_split and cfg.val_split != cfg.test_split:
        val, val_labels, _ = data_lib.load_split(ds, cfg.val_split, cfg.streams, features=features)
        val = norm(val)
    else:
        val, val_labels = test, test_labels
    return PreparedData(ds.classes, train, train_labels, test, test_labels, val, val_labels, normalizers, ds.ids[test_idx])


# --------------------------------------------------------------------------- devices


def data_mesh() -> jax.sharding.Mesh:
    """A 1-D mesh over every device, axis 'data'."""
    return jax.sharding.Mesh(np.asarray(jax.devices()), ("data",))


def shard_batch(batch: Batch, mesh: jax.sharding.Mesh | None) -> Batch:
    """Put a host batch on device(s): split along B over the mesh's 'data' axis."""
    if mesh is None:
        return {k: jnp.asarray(v) for k, v in batch.items()}
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))
    return {k: jax.device_put(v, sharding) for k, v in batch.items()}


def replicate(tree: Any, mesh: jax.sharding.Mesh | None) -> Any:
    if mesh is None:
        return tree
    return jax.device_put(tree, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))


# --------------------------------------------------------------------------- evaluation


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
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """Loss and accuracy of every prediction head over every sample (last batch padded and masked).

    Returns (metrics, predictions): predictions[name] is (N,) in sample order. A pair of float
    outputs ``<name>/correct`` and ``<name>/count`` (per-sample sums, e.g. over frames) gives
    ``accuracy/<name>`` = sum(correct) / sum(count) instead.
    """
    loss_sum, weight_sum, preds = 0.0, 0.0, {}
    for batch in data_lib.eval_batches(streams, labels, batch_size=batch_size, frames=frames):
        out = jax.device_get(eval_step(state, shard_batch(batch, mesh), weights))
        valid = batch["weight"] > 0
        loss_sum += float(out.pop("loss_sum"))
        weight_sum += float(out.pop("weight_sum"))
        for k, v in out.items():
            preds.setdefault(k, []).append(np.asarray(v)[valid])
    preds = {k: np.concatenate(v) for k, v in preds.items()}
    metrics = {"loss": loss_sum / max(weight_sum, 1.0), "samples": int(weight_sum)}
    for k, p in preds.items():
        if k.endswith("/correct") and f"{k[:-8]}/count" in preds:
            metrics[f"accuracy/{k[:-8]}"] = float(p.sum() / max(preds[f"{k[:-8]}/count"].sum(), 1.0))
        elif not (k.endswith("/count") and f"{k[:-6]}/correct" in preds):
            metrics[f"accuracy/{k}"] = float((p == labels).mean()) if len(labels) else 0.0
    return metrics, preds


# --------------------------------------------------------------------------- checkpoints


def _checkpoint_manager(workdir: Path, keep: int):
    import orbax.checkpoint as ocp

    options = ocp.CheckpointManagerOptions(max_to_keep=keep, create=True)
    return ocp.CheckpointManager((workdir / "checkpoints").absolute(), options=options)


def save_checkpoint(mgr, state: TrainState) -> None:
    import orbax.checkpoint as ocp

    mgr.save(int(state.step), args=ocp.args.StandardSave(jax.device_get(state)), force=True)
    mgr.wait_until_finished()


def restore_checkpoint(mgr, target: TrainState, step: int | None = None) -> TrainState:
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
    for path, a, b in zip(
        jax.tree_util.tree_leaves_with_path(target_host), jax.tree_util.tree_leaves(target_host), jax.tree_util.tree_leaves(restored)
    ):
        if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise CheckpointMismatchError(
                f"{mgr.directory}/{step}: {jax.tree_util.keystr(path[0])} is {np.shape(b)} {np.asarray(b).dtype}, "
                f"model wants {np.shape(a)} {np.asarray(a).dtype}"
            )
    return jax.tree_util.tree_map(jnp.asarray, restored)


def params_sha256(params: Params) -> str:
    """Digest of the parameters (paths, shapes, dtypes, bytes): equal across identical runs."""
    h = hashlib.sha256()
    for path, leaf in sorted(traverse_util.flatten_dict(jax.device_get(params)).items()):
        a = np.ascontiguousarray(np.asarray(leaf))
        h.update(_path_str(path).encode())
        h.update(str((a.shape, a.dtype.str)).encode())
        h.update(a.tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------- the loop


def _jsonable(tree: Any) -> Any:
    return json.loads(json.dumps(tree, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


def _run_record(task: Task, train_cfg: TrainConfig, data_cfg: DataConfig, data: PreparedData) -> dict[str, Any]:
    return {
        "task": task.name,
        "model_config": _jsonable(dataclasses.asdict(task.config)) if dataclasses.is_dataclass(task.config) else None,
        "train_config": _jsonable(dataclasses.asdict(train_cfg)),
        "data_config": _jsonable(dataclasses.asdict(data_cfg)),
        "classes": data.classes,
        "normalizers": {s: n.to_dict() for s, n in data.normalizers.items()},
        "weights": _jsonable(jax.device_get(task.weights)),
    }


def _check_resume_record(path: Path, record: dict[str, Any]) -> None:
    """A workdir may be resumed (and extended with more steps) only by the same experiment."""
    old = json.loads(path.read_text())
    # a field that a run.json predates counts as its default (the run was made with it)
    old["data_config"] = _jsonable(dataclasses.asdict(data_config_of(old)))
    ignore = {"steps", "eval_every", "log_every", "keep_checkpoints"}
    strip = lambda r: {**r, "train_config": {k: v for k, v in r["train_config"].items() if k not in ignore}, "normalizers": None}
    if strip(old) != strip(record):
        diff = [k for k in record if strip(old).get(k) != strip(record).get(k)]
        raise ValueError(f"{path}: workdir holds a different experiment (differs in {diff}); use a new --workdir")


class MetricsLog:
    """Appends JSON lines to WORKDIR/metrics.jsonl."""

    def __init__(self, path: Path):
        self.path = path

    def write(self, record: dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(_jsonable(record)) + "\n")


def train_and_evaluate(
    task: Task,
    data_cfg: DataConfig,
    train_cfg: TrainConfig,
    workdir: str | Path,
    *,
    weights: Any = None,
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Train ``task`` on ``data_cfg``, evaluating and checkpointing; resume from ``workdir`` if it holds a run.

    ``init_params`` may replace freshly initialised variables (stage-wise training).
    Returns the results dict also written to WORKDIR/results.json.
    """
    from tqdm.auto import tqdm

    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    weights = task.weights if weights is None else weights
    run_path = workdir / "run.json"
    old_norm = None
    if run_path.exists():
        old_norm = {s: data_lib.Normalizer.from_dict(d) for s, d in json.loads(run_path.read_text())["normalizers"].items()}
    data = prepare_data(data_cfg, old_norm)
    record = _run_record(task, train_cfg, data_cfg, data)
    if run_path.exists():
        _check_resume_record(run_path, record)
    run_path.write_text(json.dumps(record, indent=1))

    # ---- state: init, or resume from the latest checkpoint
    frames, bs = train_cfg.frames, train_cfg.batch_size
    eval_bs = train_cfg.eval_batch_size or bs
    mesh = data_mesh() if train_cfg.data_parallel else None
    if mesh is not None and (bs % mesh.size or eval_bs % mesh.size):
        raise ValueError(f"batch sizes {bs}/{eval_bs} must divide over {mesh.size} devices")
    example = data_lib.make_batch(data.train, data.train_labels, np.arange(1), frames)
    variables = init_variables(task, example, train_cfg.seed)
    if init_params is not None:
        variables = init_params(variables)
    tx = make_optimizer(train_cfg)
    state = create_state(task, variables, train_cfg, tx)
    mgr = _checkpoint_manager(workdir, train_cfg.keep_checkpoints)
    resumed_from = mgr.latest_step()
    if resumed_from is not None:
        state = restore_checkpoint(mgr, state)
    state = replicate(state, mesh)
    weights = replicate(jax.tree_util.tree_map(jnp.asarray, weights), mesh)
    train_step = jax.jit(make_train_step(task, tx, train_cfg.freeze), donate_argnums=0)
    eval_step = jax.jit(make_eval_step(task))
    log = MetricsLog(workdir / "metrics.jsonl")
    start = int(state.step)

    def run_eval(state: TrainState, step: int) -> TrainState:
        val_metrics, _ = evaluate(eval_step, state, data.val, data.val_labels, weights, batch_size=eval_bs, frames=frames, mesh=mesh)
        if not math.isfinite(val_metrics["loss"]):
            raise NonFiniteLossError(
                f"step {step}: validation loss is {val_metrics['loss']}; last good checkpoint kept at step {mgr.latest_step()} in {workdir}"
            )
        plateau, opt_state = plateau_update(jax.device_get(state.plateau), jax.device_get(state.opt_state), val_metrics["loss"], train_cfg, train_cfg.learning_rate)
        state = state.replace(plateau=replicate(plateau, mesh), opt_state=replicate(jax.tree_util.tree_map(jnp.asarray, opt_state), mesh))
        log.write({"event": "eval", "step": step, "split": data_cfg.val_split or data_cfg.test_split, **val_metrics, "learning_rate": train_cfg.learning_rate * float(plateau.scale)})
        save_checkpoint(mgr, state)
        return state

    # ---- training: metrics stay on device; fetched one log interval behind
    batches = data_lib.Prefetch(
        data_lib.train_batches(data.train, data.train_labels, batch_size=bs, frames=frames, seed=train_cfg.seed,
                               start_step=start, num_steps=max(0, train_cfg.steps - start), crop=train_cfg.crop)
    )
    bar = tqdm(total=train_cfg.steps, initial=start, desc=f"train {task.name}", unit="step", disable=not progress, dynamic_ncols=True)
    pending: tuple[int, dict] | None = None
    timed_steps, timed_since = 0, None
    try:
        for step in range(start, train_cfg.steps):
            state, metrics = train_step(state, shard_batch(next(batches), mesh), weights)
            if step == start + 1:  # the first step compiles; time from the second on
                jax.block_until_ready(metrics["loss"])
                timed_since, timed_steps = time.perf_counter(), 0
            timed_steps += 1
            done = step + 1
            if done % train_cfg.log_every == 0 or done == train_cfg.steps:
                if pending is not None:
                    _log_train(log, bar, *pending, workdir, mgr)
                pending = (done, metrics)
            if done % train_cfg.eval_every == 0 or done == train_cfg.steps:
                if pending is not None:
                    _log_train(log, bar, *pending, workdir, mgr)
                    pending = None
                state = run_eval(state, done)
            bar.update(1)
        if pending is not None:
            _log_train(log, bar, *pending, workdir, mgr)
        jax.block_until_ready(state)
    finally:
        bar.close()
        batches.close()
    elapsed = time.perf_counter() - timed_since if timed_since else float("nan")
    # None (JSON null, not a bare NaN token) when too few steps ran after the compile to time any
    samples_per_s = (timed_steps - 1) * bs / elapsed if timed_since and timed_steps > 1 else None

    # ---- final evaluation on every test sample
    test_metrics, preds = evaluate(eval_step, state, data.test, data.test_labels, weights, batch_size=eval_bs, frames=frames, mesh=mesh)
    results = {
        "task": task.name,
        "test_split": data_cfg.test_split,
        "test_accuracy": test_metrics[f"accuracy/{task.primary}"],
        "test_loss": test_metrics["loss"],
        "test_samples": test_metrics["samples"],
        "accuracies": {k.split("/", 1)[1]: v for k, v in test_metrics.items() if k.startswith("accuracy/")},
        "steps": int(state.step),
        "resumed_from": resumed_from,
        "train_samples_per_s": samples_per_s,
        "params_sha256": params_sha256(state.params),
        "devices": [str(d) for d in (mesh.devices.flat if mesh is not None else jax.devices()[:1])],
    }
    log.write({"event": "test", "step": int(state.step), **test_metrics})
    np.savez(workdir / "predictions.npz", ids=data.test_ids, labels=data.test_labels, **{k: v for k, v in preds.items()})
    (workdir / "results.json").write_text(json.dumps(_jsonable(results), indent=1))
    mgr.close()
    return results


def _log_train(log: MetricsLog, bar, step: int, metrics: dict, workdir: Path, mgr) -> None:
    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
    if not math.isfinite(values["loss"]):
        raise NonFiniteLossError(
            f"step {step}: training loss is {values['loss']}; stopped. Last good checkpoint kept at step "
            f"{mgr.latest_step()} in {workdir / 'checkpoints'}"
        )
    log.write({"event": "train", "step": step, **values})
    bar.set_postfix({k: f"{v:.4g}" for k, v in values.items() if k in ("loss", "accuracy", "learning_rate")}, refresh=False)


# --------------------------------------------------------------------------- restoring a finished run


def read_run(workdir: str | Path) -> dict[str, Any]:
    """WORKDIR/run.json: the configs, classes and normalisers of a run."""
    path = Path(workdir) / "run.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a jaxgest run directory (no run.json)")
    return json.loads(path.read_text())


def restore_state(task: Task, workdir: str | Path, record: dict[str, Any] | None = None, step: int | None = None) -> TrainState:
    """The state of a run's latest (or given) checkpoint, validated against ``task``'s model."""
    workdir = Path(workdir)
    record = record or read_run(workdir)
    cfg_fields = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in record["train_config"].items() if k in cfg_fields})
    frames = cfg.frames
    example = {s: np.zeros((1, frames, len(record["normalizers"][s]["mean"])), np.float32) for s in task.streams}
    example["mask"] = np.ones((1, frames), np.float32)
    state = create_state(task, init_variables(task, example, cfg.seed), cfg, make_optimizer(cfg))
    mgr = _checkpoint_manager(workdir, cfg.keep_checkpoints)
    try:
        if mgr.latest_step() is None:
            raise FileNotFoundError(f"{workdir / 'checkpoints'}: no checkpoint")
        return restore_checkpoint(mgr, state, step)
    finally:
        mgr.close()


def normalizers_of(record: dict[str, Any]) -> dict[str, data_lib.Normalizer]:
    return {s: data_lib.Normalizer.from_dict(d) for s, d in record["normalizers"].items()}


def data_config_of(record: dict[str, Any]) -> DataConfig:
    """The run's DataConfig (fields a run.json predates take their defaults)."""
    dc = record["data_config"]
    known = {f.name for f in dataclasses.fields(DataConfig)}
    return DataConfig(**{k: tuple(v) if k == "streams" else v for k, v in dc.items() if k in known})


def load_split_for_run(
    record: dict[str, Any], ds: data_lib.Dataset, split: str, streams: Sequence[str]
) -> tuple[dict[str, data_lib.Ragged], np.ndarray, np.ndarray]:
    """A split of ``ds`` as the run's model saw its data: the run's features and input normalisers."""
    features = dataclasses.replace(data_config_of(record), streams=tuple(streams)).feature_fns(ds)
    raw, labels, idx = data_lib.load_split(ds, split, streams, features=features)
    norms = normalizers_of(record)
    return {s: data_lib.normalize(r, norms[s]) for s, r in raw.items()}, labels, idx
