"""``Task``: what the training loop needs from a model family (model, loss, predictions, default weights).

Every model module builds its ``Task`` (``task(config, streams, weights)``); the loop, the sweep,
evaluation and streaming read nothing else of the model. This module depends on no other part of
jaxgest, so a model never imports the training loop.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import flax.linen as nn
import jax

Batch = dict[str, Any]
Params = Any


@dataclasses.dataclass(frozen=True)
class Task:
    """A model family as the loop sees it.

    ``model.apply(variables, *[batch[s] for s in streams], batch["mask"], train=...)`` gives
    ``outputs``; ``loss_fn(outputs, batch, params, weights) -> (loss, metrics)``;
    ``predict_fn(outputs, batch) -> {name: (B,) int predictions}``; ``primary`` names the
    prediction reported as ``test_accuracy``; ``weights`` is the default loss-weight pytree
    (a step argument, never static); ``config`` is the model's frozen config;
    ``scores_fn(outputs, batch) -> (B, K)`` the primary prediction's class probabilities (top-5,
    mean per-class accuracy, score fusion; None: the model has none).
    """

    name: str
    model: nn.Module
    streams: tuple[str, ...]
    loss_fn: Callable[[Any, Batch, Params, Any], tuple[jax.Array, dict[str, jax.Array]]]
    predict_fn: Callable[[Any, Batch], dict[str, jax.Array]]
    primary: str
    weights: Any
    config: Any = None
    scores_fn: Callable[[Any, Batch], jax.Array] | None = None


def count_params(params: Any) -> int:
    """Number of scalars in a parameter pytree."""
    return sum(int(p.size) for p in jax.tree_util.tree_leaves(params))
