"""Train state and the pure steps: ``train_step(state, batch, weights) -> (state, metrics)`` and ``eval_step``.

Generic over a ``Task``, so Res-TCN, the hallucination network and the LSTM share one step.
Nothing here runs a loop, touches files or reads flags; ``jaxgest.training.loop`` runs the loop and
``jaxgest.training.sweep`` vmaps these same steps over S loss-weight settings.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct, traverse_util

from jaxgest.errors import UserError
from jaxgest.models.task import Batch, Params, Task
from jaxgest.training.augment import AUGMENT_KEY
from jaxgest.training.config import OPTIMIZERS, SCHEDULES, TrainConfig  # noqa: F401 (re-exported; JAX-free for the CLI)

SCORES = "scores"  # the eval step's output of the primary prediction's class probabilities


class Plateau(struct.PyTreeNode):
    """Reduce-on-plateau state, driven by the validation loss at each evaluation."""

    best: jax.Array
    bad_evals: jax.Array
    scale: jax.Array

    @staticmethod
    def create() -> Plateau:
        return Plateau(jnp.asarray(jnp.inf, jnp.float32), jnp.zeros((), jnp.int32), jnp.ones((), jnp.float32))


class TrainState(struct.PyTreeNode):
    """Everything resume needs, as arrays: step, params, batch stats, optimizer, plateau, key."""

    step: jax.Array
    params: Params
    batch_stats: Any
    opt_state: Any
    plateau: Plateau
    key: jax.Array


class FreezeError(UserError):
    """A --freeze prefix that names no parameter of the model."""


def path_str(path: tuple[str, ...]) -> str:
    return "/".join(path)


def matches(key: tuple[str, ...], prefix: str) -> bool:
    """Whether the flat parameter key lies under the path prefix ('net3d', 'net3d/unit0')."""
    path, prefix = path_str(key), prefix.strip("/")
    return path == prefix or path.startswith(prefix + "/")


def partition(params: Params, freeze: tuple[str, ...]) -> tuple[dict, dict]:
    """Split params into (trainable, frozen) flat dicts by path prefix ('net3d', 'net3d/unit0')."""
    flat = traverse_util.flatten_dict(params)
    unknown = [f for f in freeze if not any(matches(k, f) for k in flat)]
    if unknown:
        raise FreezeError(f"freeze {unknown} matches no parameter; top-level names: {sorted({k[0] for k in flat})}")
    frozen = {k for k in flat if any(matches(k, f) for f in freeze)}
    return {k: v for k, v in flat.items() if k not in frozen}, {k: v for k, v in flat.items() if k in frozen}


def merge(trainable: dict, frozen: dict) -> Params:
    return traverse_util.unflatten_dict({**trainable, **frozen})


def make_schedule(cfg: TrainConfig) -> optax.Schedule | None:
    """The per-step multiplier of the learning rate (None: constant 1, the plateau's scale alone moves it).

    ``cosine``: 1 -> final_lr_fraction over ``steps``; ``step``: x decay_factor at each of
    ``decay_steps``; ``plateau`` / ``constant``: 1. A linear warmup 0 -> 1 over ``warmup_steps``
    goes in front of each. Reduce-on-plateau multiplies on top (schedule ``plateau`` only).
    """
    if cfg.schedule not in SCHEDULES:
        raise UserError(f"unknown schedule {cfg.schedule!r} ({', '.join(SCHEDULES)})")
    if cfg.schedule == "cosine":
        main = optax.cosine_decay_schedule(1.0, max(1, cfg.steps - cfg.warmup_steps), alpha=cfg.final_lr_fraction)
    elif cfg.schedule == "step":
        main = optax.piecewise_constant_schedule(
            1.0, {int(b) - cfg.warmup_steps: cfg.decay_factor for b in cfg.decay_steps}
        )
    elif cfg.warmup_steps:
        main = optax.constant_schedule(1.0)
    else:
        return None
    if not cfg.warmup_steps:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, 1.0, cfg.warmup_steps), main], [cfg.warmup_steps])


def _decay_mask(params: Any) -> Any:
    """AdamW decays kernels, not biases or batch-norm scales."""
    return jax.tree_util.tree_map(lambda p: p.ndim > 1, params)


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """SGD (Nesterov momentum, coupled L2 weight decay), Adam or AdamW, with optional clipping and a
    per-step schedule; the base lr is a hyperparameter in the optimizer state so reduce-on-plateau
    (and a vmapped sweep) can set it per run."""
    schedule = make_schedule(cfg)

    def build(learning_rate):
        if cfg.optimizer == "sgd":
            opt = optax.sgd(learning_rate, momentum=cfg.momentum or None, nesterov=cfg.nesterov)
        elif cfg.optimizer == "adam":
            opt = optax.adam(learning_rate)
        elif cfg.optimizer == "adamw":
            opt = optax.adamw(learning_rate, weight_decay=cfg.weight_decay, mask=_decay_mask)
        else:
            raise UserError(f"unknown optimizer {cfg.optimizer!r} ({', '.join(OPTIMIZERS)})")
        if cfg.weight_decay and cfg.optimizer != "adamw":
            opt = optax.chain(optax.add_decayed_weights(cfg.weight_decay), opt)
        if schedule is not None:
            opt = optax.chain(opt, optax.scale_by_schedule(schedule))
        if cfg.clip_norm:
            opt = optax.chain(optax.clip_by_global_norm(cfg.clip_norm), opt)
        return opt

    return optax.inject_hyperparams(build)(learning_rate=cfg.learning_rate)


def learning_rate_at(cfg: TrainConfig, base_lr: Any, step: Any) -> Any:
    """The learning rate that step ``step`` (0-based) applies: the base (plateau-scaled) lr times the schedule."""
    schedule = make_schedule(cfg)
    return base_lr if schedule is None else base_lr * schedule(step)


def init_variables(task: Task, example: Batch, seed: int) -> dict[str, Any]:
    """Model variables ({'params', 'batch_stats'?}) from an example batch."""
    inputs = [jnp.asarray(example[s][:1]) for s in task.streams]
    return task.model.init(jax.random.key(seed), *inputs, jnp.asarray(example["mask"][:1]), train=False)


def example_batch(streams_F: dict[str, int], frames: int) -> Batch:
    """A one-sample all-zero batch with ``streams_F[s]`` features per frame: what ``init_variables`` needs."""
    example: Batch = {s: np.zeros((1, frames, f), np.float32) for s, f in streams_F.items()}
    example["mask"] = np.ones((1, frames), np.float32)
    return example


def create_state(
    task: Task, variables: dict[str, Any], cfg: TrainConfig, tx: optax.GradientTransformation
) -> TrainState:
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


def make_train_step(
    task: Task,
    tx: optax.GradientTransformation,
    freeze: tuple[str, ...] = (),
    augment: Callable[[Batch, jax.Array], Batch] | None = None,
):
    """``train_step(state, batch, weights) -> (state, metrics)``: pure; jit it where it is used.

    ``augment(batch, key)`` (``jaxgest.training.augment.make_augment``) runs first, inside the same jit
    region, with a key that is a function of (seed, step) only.
    """

    def train_step(state: TrainState, batch: Batch, weights: Any) -> tuple[TrainState, dict[str, jax.Array]]:
        key = jax.random.fold_in(jax.random.wrap_key_data(state.key), state.step)
        if augment is not None:
            batch = augment(batch, jax.random.fold_in(key, AUGMENT_KEY))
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
    """``eval_step(state, batch, weights) -> {"loss_sum", "weight_sum", ["ce_sum",] name: (B,) predictions}``.

    ``ce_sum``: the loss's cross-entropy alone (its ``"ce"`` metric, without regularisers), where it has one.
    """

    def eval_step(state: TrainState, batch: Batch, weights: Any) -> dict[str, jax.Array]:
        outputs, _ = _apply(task, state.params, state.batch_stats, batch, train=False)
        loss, terms = task.loss_fn(outputs, batch, state.params, weights)
        w = batch["weight"].sum()
        ce = {"ce_sum": terms["ce"] * w} if "ce" in terms else {}
        # class scores as (K, B): the batch axis last, as every prediction's (evaluate gathers along it)
        scores = {SCORES: task.scores_fn(outputs, batch).T} if task.scores_fn is not None else {}
        return {"loss_sum": loss * w, "weight_sum": w, **ce, **task.predict_fn(outputs, batch), **scores}

    return eval_step


def plateau_update(plateau: Plateau, opt_state, val_loss: Any, cfg: TrainConfig, lr0: float):
    """One evaluation's reduce-on-plateau bookkeeping (host side, between steps).

    ``val_loss`` is a scalar for one run or an (S,) array for a sweep's stacked state, where every
    setting keeps its own best loss, counter and learning rate.
    """
    val = np.asarray(val_loss, np.float64)
    best = np.asarray(plateau.best, np.float32).astype(np.float64)
    bad = np.where(val < best, 0, np.asarray(plateau.bad_evals, np.int64) + 1)
    scale = np.asarray(plateau.scale, np.float32).astype(np.float64)
    reduce = bad >= cfg.plateau_patience
    scale = np.where(reduce, np.maximum(scale * cfg.plateau_factor, cfg.min_learning_rate / lr0), scale)
    bad = np.where(reduce, 0, bad)
    lr_dtype = np.asarray(opt_state.hyperparams["learning_rate"]).dtype
    opt_state.hyperparams["learning_rate"] = jnp.asarray((lr0 * scale).astype(lr_dtype))
    new = Plateau(
        jnp.asarray(np.minimum(val, best), jnp.float32), jnp.asarray(bad, jnp.int32), jnp.asarray(scale, jnp.float32)
    )
    return new, opt_state
