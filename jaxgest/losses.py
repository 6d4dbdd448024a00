"""Pure loss functions ``(logits, labels, mask) -> scalar``, apart from the models.

``weight_B`` (or ``mask_BT``) weights samples or frames: padded evaluation samples and padded
frames carry weight 0, so they never change a loss.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax


def _weighted_mean(values: jax.Array, weights: jax.Array) -> jax.Array:
    return (values * weights).sum() / jnp.maximum(weights.sum(), 1.0)


def cross_entropy(logits_BK: jax.Array, labels_B: jax.Array, weight_B: jax.Array | None = None) -> jax.Array:
    """Mean softmax cross-entropy over samples with nonzero weight."""
    ce_B = optax.softmax_cross_entropy_with_integer_labels(logits_BK.astype(jnp.float32), labels_B)
    if weight_B is None:
        return ce_B.mean()
    return _weighted_mean(ce_B, weight_B.astype(jnp.float32))


def frame_cross_entropy(logits_BTK: jax.Array, labels_B: jax.Array, mask_BT: jax.Array) -> jax.Array:
    """Per-frame cross-entropy against the sequence label, averaged over valid frames."""
    labels_BT = jnp.broadcast_to(labels_B[:, None], logits_BTK.shape[:2])
    ce_BT = optax.softmax_cross_entropy_with_integer_labels(logits_BTK.astype(jnp.float32), labels_BT)
    return _weighted_mean(ce_BT, mask_BT.astype(jnp.float32))


def l1(params: Any, include: Any) -> jax.Array:
    """Sum of |w| over the leaves of ``params`` where the matching leaf of ``include`` is True."""
    terms = jax.tree_util.tree_map(lambda p, keep: jnp.abs(p).sum() if keep else jnp.zeros((), p.dtype), params, include)
    return sum(jax.tree_util.tree_leaves(terms), jnp.zeros((), jnp.float32))


def accuracy(logits_BK: jax.Array, labels_B: jax.Array, weight_B: jax.Array | None = None) -> jax.Array:
    """Fraction of correctly classified samples with nonzero weight."""
    correct_B = (logits_BK.argmax(-1) == labels_B).astype(jnp.float32)
    return correct_B.mean() if weight_B is None else _weighted_mean(correct_B, weight_B.astype(jnp.float32))
