"""Res-TCN (Kim & Reiter 2017): a stem conv, 9 pre-activation residual units, BN-ReLU, GAP, Dense.

Variable length is handled with a frame mask, never by truncation: padded frames are
zeroed before every convolution (exactly what 'same' zero padding does at the end of a
shorter sequence), batch statistics and the global average pool count valid frames only,
so the logits of a sequence do not depend on how much padding follows it.

Registered as ``restcn`` (the interface of ``jaxgest.models.base``): ``ResTCNConfig``, the Flax
module ``ResTCN(config)`` with ``__call__(x_BTF, mask_BT, *, train)``, its flags, and ``task``.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxgest.errors import UserError
from jaxgest.models import base, losses
from jaxgest.models.res_tcn_spec import DTYPES, FLAGS, NAME, STREAMS  # noqa: F401 (the registry interface)
from jaxgest.models.task import Task, count_params  # noqa: F401 (count_params: the model's API)

UNITS_DEFAULT: tuple[tuple[int, int], ...] = (
    (64, 1),
    (64, 1),
    (64, 1),
    (128, 2),
    (128, 1),
    (128, 1),
    (256, 2),
    (256, 1),
    (256, 1),
)


@dataclasses.dataclass(frozen=True)
class ResTCNConfig:
    """Res-TCN hyperparameters; defaults are the thesis's (docs/THESIS.md; Keras BN defaults)."""

    num_classes: int = 60
    stem_filters: int = 64
    kernel_size: int = 8
    units: tuple[tuple[int, int], ...] = UNITS_DEFAULT
    dropout: float = 0.5
    bn_momentum: float = 0.99
    bn_epsilon: float = 1e-3
    split_residual: bool = False  # thesis option: a unit's residual as two parallel half-width convs, concatenated
    dtype: str = "float32"  # compute dtype ("bfloat16" on GPU); parameters stay float32
    label_smoothing: float = 0.0  # of the training loss's targets

    @property
    def layer_names(self) -> tuple[str, ...]:
        """Names selectable as the capture layer: each unit's output, then the pre-pool activation."""
        return tuple(f"unit{i}" for i in range(len(self.units))) + ("final",)

    def activation_geometry(self, layer: str) -> tuple[int, int]:
        """(channels, total temporal stride) of a capture layer's activation."""
        units = self.units if layer == "final" else self.units[: int(layer.removeprefix("unit")) + 1]
        stride = 1
        for _, s in units:
            stride *= s
        return units[-1][0], stride


def downsample_mask(mask_BT: jax.Array, stride: int) -> jax.Array:
    """Mask after a 'same' conv of this stride: output frame i reads input frame i*stride."""
    return mask_BT[:, ::stride]


def _materialize(x: jax.Array) -> jax.Array:
    """``x`` unchanged, computed once: stops XLA from re-deriving it inside each consumer (see jaxgest.devices.cpu).

    Without this, XLA:CPU folds the residual stream (and backwards its gradient chain, and
    each dropout mask's Threefry hash) into every consumer fusion, so deeper units recompute
    all the earlier adds; effective where ``jaxgest.devices.cpu.configure()`` keeps barriers alive.
    """
    return jax.lax.optimization_barrier(x)


class _Dropout(nn.Module):
    """``nn.Dropout`` with the keep mask computed once (same name, rng stream and values as flax's)."""

    rate: float

    @nn.compact
    def __call__(self, x: jax.Array, *, deterministic: bool) -> jax.Array:
        if self.rate == 0.0 or deterministic:
            return x
        if self.rate == 1.0:
            return jnp.zeros_like(x)
        keep = 1.0 - self.rate
        keep_mask = _materialize(jax.random.bernoulli(self.make_rng("dropout"), keep, x.shape))
        return jax.lax.select(keep_mask, x / keep, jnp.zeros_like(x))


class ResidualUnit(nn.Module):
    """Pre-activation unit: BN -> ReLU -> Dropout -> Conv1D; identity or 1x1-conv shortcut."""

    filters: int
    stride: int
    config: ResTCNConfig

    @nn.compact
    def __call__(self, x_BTC: jax.Array, mask_BT1: jax.Array, *, train: bool) -> jax.Array:
        cfg, dtype = self.config, jnp.dtype(self.config.dtype)
        h = nn.BatchNorm(
            use_running_average=not train, momentum=cfg.bn_momentum, epsilon=cfg.bn_epsilon, dtype=dtype, name="bn"
        )(x_BTC, mask=mask_BT1.astype(bool))
        h = nn.relu(h)
        h = _Dropout(cfg.dropout, name="Dropout_0")(h, deterministic=not train)
        h = _materialize(h * mask_BT1.astype(h.dtype))  # what 'same' zero padding would see past the end
        conv = lambda f, name: nn.Conv(f, (cfg.kernel_size,), (self.stride,), "SAME", dtype=dtype, name=name)
        if cfg.split_residual:
            h = jnp.concatenate(
                [conv(self.filters // 2, "conv_a")(h), conv(self.filters - self.filters // 2, "conv_b")(h)], -1
            )
        else:
            h = conv(self.filters, "conv")(h)
        shortcut = x_BTC
        if x_BTC.shape[-1] != self.filters or self.stride != 1:
            shortcut = nn.Conv(self.filters, (1,), (self.stride,), "SAME", dtype=dtype, name="shortcut")(x_BTC)
        return shortcut + h


class ResTCN(nn.Module):
    """Res-TCN classifier: (B, T, F) frames and a (B, T) mask -> (B, K) logits."""

    config: ResTCNConfig

    @nn.compact
    def __call__(
        self, x_BTF: jax.Array, mask_BT: jax.Array, *, train: bool = False, capture: str | None = None
    ) -> jax.Array | tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        """Logits; with ``capture`` (a name in ``config.layer_names``) also (activation_BTC, mask_BT) there."""
        cfg, dtype = self.config, jnp.dtype(self.config.dtype)
        if capture is not None and capture not in cfg.layer_names:
            raise UserError(f"capture layer {capture!r} not in {cfg.layer_names}")
        mask_BT = mask_BT.astype(dtype)
        x = (x_BTF * mask_BT[..., None]).astype(dtype)
        x = nn.Conv(cfg.stem_filters, (cfg.kernel_size,), 1, "SAME", dtype=dtype, name="stem")(x)
        captured = None
        for i, (filters, stride) in enumerate(cfg.units):
            x = ResidualUnit(filters, stride, cfg, name=f"unit{i}")(x, mask_BT[..., None], train=train)
            mask_BT = downsample_mask(mask_BT, stride)
            x = _materialize(x * mask_BT[..., None])  # the residual stream, and backwards its gradient
            if capture == f"unit{i}":
                captured = (x, mask_BT)
        x = nn.BatchNorm(
            use_running_average=not train, momentum=cfg.bn_momentum, epsilon=cfg.bn_epsilon, dtype=dtype, name="bn"
        )(x, mask=mask_BT[..., None].astype(bool))
        x = nn.relu(x) * mask_BT[..., None]
        if capture == "final":
            captured = (x, mask_BT)
        pooled_BC = x.sum(1) / jnp.maximum(mask_BT.sum(1, keepdims=True), 1.0)
        logits_BK = nn.Dense(cfg.num_classes, dtype=dtype, name="head")(pooled_BC).astype(jnp.float32)
        return logits_BK if capture is None else (logits_BK, captured)


def l1_mask(params: Any) -> Any:
    """True for every conv kernel (stem, units' convs and shortcuts): the leaves the L1 term covers."""

    def is_conv_kernel(path, _):
        names = [getattr(k, "key", str(k)) for k in path]
        return names[-1] == "kernel" and "head" not in names

    return jax.tree_util.tree_map_with_path(is_conv_kernel, params)


# --------------------------------------------------------------------------- registry interface

# NAME, STREAMS, FLAGS: jaxgest.models.res_tcn_spec (what the CLIs read without JAX); config_from_dict,
# train_defaults (none) and predictor (the softmax of the logits): the base's
Config = ResTCNConfig
Model = ResTCN


def build(
    options: dict[str, Any],
    *,
    num_classes: int,
    streams: tuple[str, ...],
    freeze: tuple[str, ...] | None = None,
    frame_shapes: dict[str, tuple[int, ...]] | None = None,
) -> Task:
    """The Task of the flags' values (``FLAGS`` names) for a dataset of ``num_classes`` classes."""
    cfg = ResTCNConfig(
        num_classes=num_classes,
        dropout=options["dropout"],
        split_residual=options["split_residual"],
        dtype=options["dtype"],
        label_smoothing=options["label_smoothing"],
    )
    return task(cfg, streams, {"l1": options["l1"]})


def task(config: ResTCNConfig, streams: str | tuple[str, ...] = STREAMS, weights: Any = None) -> Task:
    """Res-TCN on one stream: masked cross-entropy + l1 * sum|conv kernels| (the weight is a step argument)."""
    streams = (streams,) if isinstance(streams, str) else tuple(streams)
    if len(streams) != 1:
        raise UserError(f"Res-TCN reads one stream, got {','.join(streams)}")
    l1_weight = (weights or {}).get("l1", 1e-4)

    def loss_fn(logits_BK, batch, params, weights):
        ce = losses.cross_entropy(logits_BK, batch["label"], batch["weight"], config.label_smoothing)
        reg = losses.l1(params, l1_mask(params))
        acc = losses.accuracy(logits_BK, batch["label"], batch["weight"])
        return ce + weights["l1"] * reg, {"ce": ce, "l1": reg, "accuracy": acc}

    def predict_fn(logits_BK, batch):
        return {"restcn": logits_BK.argmax(-1)}

    return Task(
        name=NAME,
        model=ResTCN(config),
        streams=streams,
        loss_fn=loss_fn,
        predict_fn=predict_fn,
        primary="restcn",
        weights={"l1": jnp.asarray(l1_weight, jnp.float32)},
        config=config,
        scores_fn=lambda logits_BK, batch: jax.nn.softmax(logits_BK.astype(jnp.float32), axis=-1),
    )


__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
