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


def cross_entropy(
    logits_BK: jax.Array, labels_B: jax.Array, weight_B: jax.Array | None = None, smoothing: float = 0.0
) -> jax.Array:
    """Mean softmax cross-entropy over samples with nonzero weight (``smoothing``: label smoothing)."""
    if smoothing:
        targets_BK = optax.smooth_labels(jax.nn.one_hot(labels_B, logits_BK.shape[-1]), smoothing)
        ce_B = optax.softmax_cross_entropy(logits_BK.astype(jnp.float32), targets_BK)
    else:
        ce_B = optax.softmax_cross_entropy_with_integer_labels(logits_BK.astype(jnp.float32), labels_B)
    if weight_B is None:
        return ce_B.mean()
    return _weighted_mean(ce_B, weight_B.astype(jnp.float32))


def frame_cross_entropy(logits_BTK: jax.Array, labels_B: jax.Array, mask_BT: jax.Array) -> jax.Array:
    """Per-frame cross-entropy against the sequence label (B,), or per-frame labels (B, T),
    averaged over valid frames."""
    labels_BT = labels_B if labels_B.ndim == 2 else jnp.broadcast_to(labels_B[:, None], logits_BTK.shape[:2])
    ce_BT = optax.softmax_cross_entropy_with_integer_labels(logits_BTK.astype(jnp.float32), labels_BT)
    return _weighted_mean(ce_BT, mask_BT.astype(jnp.float32))


def l1(params: Any, include: Any) -> jax.Array:
    """Sum of |w| over the leaves of ``params`` where the matching leaf of ``include`` is True."""
    terms = jax.tree_util.tree_map(
        lambda p, keep: jnp.abs(p).sum() if keep else jnp.zeros((), p.dtype), params, include
    )
    return sum(jax.tree_util.tree_leaves(terms), jnp.zeros((), jnp.float32))


def accuracy(logits_BK: jax.Array, labels_B: jax.Array, weight_B: jax.Array | None = None) -> jax.Array:
    """Fraction of correctly classified samples with nonzero weight."""
    correct_B = (logits_BK.argmax(-1) == labels_B).astype(jnp.float32)
    return correct_B.mean() if weight_B is None else _weighted_mean(correct_B, weight_B.astype(jnp.float32))


# --------------------------------------------------------------------------- modality hallucination (docs/THESIS.md)

from typing import NamedTuple  # noqa: E402  (this section's own import)

from jaxgest.errors import UserError  # noqa: E402


class LossWeightError(UserError):
    """Loss weights that do not parse or name no weight of the loss."""


def parse_weights(text: str, flag: str = "--loss_weights") -> dict[str, float]:
    """'a=5,p=1' -> {'a': 5.0, 'p': 1.0} (``flag`` names the option in the error)."""
    out = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise LossWeightError(f"{flag} {text!r}: expected NAME=V[,NAME=V...], got {item!r}") from None
    return out


class LossWeights(NamedTuple):
    """Weights of the six-term loss; a pytree, passed to the step as an argument (a sweep vmaps over it)."""

    a: Any = (
        1.0  # hallucination loss: a*L_hal about 5x a CE term at the per-frame normalisation (docs/HALLUCINATION.md)
    )
    b: Any = 1.0  # CE of the 2D stream
    g: Any = 1.0  # CE of the hallucination stream
    d: Any = 1.0  # CE of the 3D stream
    p: Any = 2.0  # CE of the fused (hallucination + 2D) logits: what runs at test time
    e: Any = 2.0  # CE of the fused (2D + 3D) logits


def as_loss_weights(weights: Any) -> LossWeights:
    """LossWeights from a LossWeights, a {name: value} dict or a 6-sequence (as run.json stores a NamedTuple)."""
    if isinstance(weights, LossWeights):
        return weights
    if isinstance(weights, dict):
        unknown = sorted(set(weights) - set(LossWeights._fields))
        if unknown:
            raise LossWeightError(f"unknown loss weights {unknown}; the six-term loss has {list(LossWeights._fields)}")
        return LossWeights(**weights)
    weights = tuple(weights)
    if len(weights) != len(LossWeights._fields):
        raise LossWeightError(
            f"expected {len(LossWeights._fields)} loss weights {list(LossWeights._fields)}, got {len(weights)}"
        )
    return LossWeights(*weights)


HAL_REDUCTIONS = ("channel_mean", "frame_mean", "sum")
REFERENCE_CHANNELS = 256  # channel_mean's scale: Res-TCN's pre-pool width, where it equals frame_mean


def hallucination_loss(
    act_hal_BTC: jax.Array, act_3d_BTC: jax.Array, mask_BT: jax.Array, reduction: str = "channel_mean"
) -> jax.Array:
    """||sigmoid(A_hal) - sigmoid(A_3d)||^2 per sample, averaged over the samples that have a valid frame.

    ``channel_mean`` (default): the squared difference averaged over channels and the sample's valid
    frames, times ``REFERENCE_CHANNELS`` (256, Res-TCN's pre-pool width), so the term's size does not
    grow with the layer's width or length and the weight ``a`` keeps its meaning: on Res-TCN's
    pre-pool layer it equals ``frame_mean``; on ST-GCN++'s (M x J x 256 channels) it is M x J times
    smaller than ``frame_mean``, so the same ``a`` balances it against the CE terms the same way.
    ``frame_mean``: the squared norm over channels, averaged over valid frames (the default before).
    ``sum``: summed over channels and valid frames (what the PyTorch peer benchmarks/torch_reference.py computes).
    """
    if reduction not in HAL_REDUCTIONS:
        raise LossWeightError(f"unknown hallucination loss reduction {reduction!r} {HAL_REDUCTIONS}")
    m_BT = mask_BT.astype(jnp.float32)
    diff_BTC = jax.nn.sigmoid(act_hal_BTC.astype(jnp.float32)) - jax.nn.sigmoid(act_3d_BTC.astype(jnp.float32))
    per_frame_BT = (diff_BTC**2).sum(-1) * m_BT
    frames_B = m_BT.sum(1)
    per_sample_B = per_frame_BT.sum(1)
    if reduction in ("frame_mean", "channel_mean"):
        per_sample_B = per_sample_B / jnp.maximum(frames_B, 1.0)
    if reduction == "channel_mean":
        per_sample_B = per_sample_B * (REFERENCE_CHANNELS / diff_BTC.shape[-1])
    return _weighted_mean(per_sample_B, (frames_B > 0).astype(jnp.float32))


def six_term_loss(
    logits_2d_BK: jax.Array,
    logits_hal_BK: jax.Array,
    logits_3d_BK: jax.Array,
    act_hal_BTC: jax.Array,
    act_3d_BTC: jax.Array,
    act_mask_BT: jax.Array,
    labels_B: jax.Array,
    weight_B: jax.Array | None,
    weights: Any,
    reduction: str = "channel_mean",
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """a*L_hal + b*CE(2D) + g*CE(Hal) + d*CE(3D) + p*CE((Hal+2D)/2) + e*CE((2D+3D)/2); returns (total, every term)."""
    w = as_loss_weights(weights)
    ce = lambda logits_BK: cross_entropy(logits_BK, labels_B, weight_B)
    terms = {
        "hal": hallucination_loss(act_hal_BTC, act_3d_BTC, act_mask_BT, reduction),
        "ce_2d": ce(logits_2d_BK),
        "ce_hal": ce(logits_hal_BK),
        "ce_3d": ce(logits_3d_BK),
        "ce_hal_2d": ce((logits_hal_BK + logits_2d_BK) / 2),
        "ce_2d_3d": ce((logits_2d_BK + logits_3d_BK) / 2),
    }
    total = (
        w.a * terms["hal"]
        + w.b * terms["ce_2d"]
        + w.g * terms["ce_hal"]
        + w.d * terms["ce_3d"]
        + w.p * terms["ce_hal_2d"]
        + w.e * terms["ce_2d_3d"]
    )
    return total, terms
