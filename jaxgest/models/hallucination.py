"""Modality hallucination (after Hoffman, Gupta & Darrell 2016): three Res-TCN streams, one six-term loss.

The 2D net (``net2d``) and the hallucination net (``hal``) read the 2D skeleton; the 3D net
(``net3d``) reads the paired 3D skeleton. Training pulls the hallucination net's activations at
``hal_layer`` towards the 3D net's (``jaxgest.losses.six_term_loss``), so at test time the 2D
input alone gives the softmax of the fused (2D + Hal) logits: ``predict_2d`` / ``export_2d``
never touch the 3D net or a 3D input.

Same interface as every model module: a frozen ``HallucinationConfig``, ``Hallucination(config)``
with ``__call__(x2d_BTF, x3d_BTF, mask_BT, *, train)`` and ``task(config)`` for the training loop.
Top-level parameter names are the stream names, so ``--freeze net3d`` (or ``net3d/unit0``)
selects by path prefix.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxgest.models.res_tcn import ResTCN, ResTCNConfig

STREAMS = ("net2d", "hal", "net3d")
PREDICTIONS = ("2d_only", "net2d", "hal", "net3d")  # "2d_only": argmax of the fused 2D + Hal logits (test time)


@dataclasses.dataclass(frozen=True)
class HallucinationConfig:
    """Three Res-TCNs: ``net2d`` is the architecture of the 2D and the hallucination streams."""

    net2d: ResTCNConfig = ResTCNConfig(num_classes=60)
    net3d: ResTCNConfig = ResTCNConfig(num_classes=60)
    hal_layer: str = "final"  # "final" (pre-pooling activation) or "unit0".."unit8" (a unit's output)
    hal_reduction: str = "frame_mean"  # see jaxgest.losses.hallucination_loss
    detach_3d: bool = True  # the 3D activations are the target: the hallucination loss does not move the 3D net
    inference_streams: tuple[str, ...] = ()  # streams run with BN running averages and no dropout in training (frozen ones)
    freeze: tuple[str, ...] = ()  # default --freeze of this experiment (parameter path prefixes)
    init_2d: str | None = None  # provenance of staged training: the Res-TCN runs the streams started from
    init_3d: str | None = None

    def __post_init__(self):
        from jaxgest.losses import HAL_REDUCTIONS

        if self.net2d.num_classes != self.net3d.num_classes:
            raise ValueError(f"2D and 3D streams have {self.net2d.num_classes} vs {self.net3d.num_classes} classes")
        for name, cfg in (("net2d", self.net2d), ("net3d", self.net3d)):
            if self.hal_layer not in cfg.layer_names:
                raise ValueError(f"hal_layer {self.hal_layer!r} is not a layer of {name}: {cfg.layer_names}")
        if _layer_geometry(self.net2d, self.hal_layer) != _layer_geometry(self.net3d, self.hal_layer):
            raise ValueError(
                f"hal_layer {self.hal_layer!r}: 2D and 3D activations differ in (channels, stride) "
                f"{_layer_geometry(self.net2d, self.hal_layer)} vs {_layer_geometry(self.net3d, self.hal_layer)}"
            )
        unknown = sorted(set(self.inference_streams) - set(STREAMS))
        if unknown:
            raise ValueError(f"inference_streams {unknown} are not streams {STREAMS}")
        if self.hal_reduction not in HAL_REDUCTIONS:
            raise ValueError(f"hal_reduction {self.hal_reduction!r} not in {HAL_REDUCTIONS}")

    @property
    def num_classes(self) -> int:
        return self.net2d.num_classes

    @property
    def default_freeze(self) -> tuple[str, ...]:
        return self.freeze


def _layer_geometry(cfg: ResTCNConfig, layer: str) -> tuple[int, int]:
    """(channels, total stride) of a capture layer: what must agree between the 2D and 3D streams."""
    units = cfg.units if layer == "final" else cfg.units[: int(layer.removeprefix("unit")) + 1]
    stride = 1
    for _, s in units:
        stride *= s
    return units[-1][0], stride


class HallucinationOutputs(NamedTuple):
    """Everything the six-term loss and the predictions need from one forward pass."""

    logits_2d_BK: jax.Array
    logits_hal_BK: jax.Array
    logits_3d_BK: jax.Array
    act_hal_BTC: jax.Array  # at hal_layer
    act_3d_BTC: jax.Array
    act_mask_BT: jax.Array  # frame mask at hal_layer (downsampled by the layer's stride)


class Hallucination(nn.Module):
    """(B, T, F2) 2D frames, (B, T, F3) 3D frames, (B, T) mask -> HallucinationOutputs."""

    config: HallucinationConfig

    def setup(self):
        self.net2d = ResTCN(self.config.net2d)
        self.hal = ResTCN(self.config.net2d)
        self.net3d = ResTCN(self.config.net3d)

    def __call__(self, x2d_BTF: jax.Array, x3d_BTF: jax.Array, mask_BT: jax.Array, *, train: bool = False) -> HallucinationOutputs:
        cfg = self.config
        mode = lambda stream: train and stream not in cfg.inference_streams  # a frozen stream is a fixed teacher
        logits_2d = self.net2d(x2d_BTF, mask_BT, train=mode("net2d"))
        logits_hal, (act_hal, act_mask) = self.hal(x2d_BTF, mask_BT, train=mode("hal"), capture=cfg.hal_layer)
        logits_3d, (act_3d, _) = self.net3d(x3d_BTF, mask_BT, train=mode("net3d"), capture=cfg.hal_layer)
        if cfg.detach_3d:
            act_3d = jax.lax.stop_gradient(act_3d)
        return HallucinationOutputs(logits_2d, logits_hal, logits_3d, act_hal, act_3d, act_mask)

    def predict_2d(self, x2d_BTF: jax.Array, mask_BT: jax.Array) -> jax.Array:
        """Test time, 2D only: softmax of the mean of the 2D and hallucination logits, (B, K)."""
        fused_BK = (self.net2d(x2d_BTF, mask_BT, train=False) + self.hal(x2d_BTF, mask_BT, train=False)) / 2
        return jax.nn.softmax(fused_BK, -1)


def variables_2d(variables: dict[str, Any]) -> dict[str, Any]:
    """The variables 2D-only inference needs (net2d and hal of every collection): no 3D weights."""
    return {col: {k: v for k, v in tree.items() if k in ("net2d", "hal")} for col, tree in variables.items()}


def predictor_2d(config: HallucinationConfig, variables: dict[str, Any]):
    """A jitted ``(x2d_BTF, mask_BT) -> probs_BK`` that closes over the 2D and hallucination weights only."""
    model, v2d = Hallucination(config), variables_2d(variables)
    return jax.jit(lambda x2d_BTF, mask_BT: model.apply(v2d, x2d_BTF, mask_BT, method=Hallucination.predict_2d))


def export_2d(config: HallucinationConfig, variables: dict[str, Any], features: int, frames: int | None = None) -> jax.export.Exported:
    """The 2D-only predictor as a ``jax.export`` artefact (StableHLO + weights), batch size symbolic.

    ``frames=None`` also leaves T symbolic, as a multiple of the net's total stride (pad the input
    to one: padded frames are masked). ``exported.call(x2d_BTF, mask_BT)`` runs it; no 3D input
    and no 3D weights are in it. ``exported.serialize()`` gives bytes (needs the flatbuffers
    package); ``jax.export.deserialize(blob)`` loads them without the Python model code.
    """
    stride = _layer_geometry(config.net2d, "final")[1]
    if frames is None:
        b, t = jax.export.symbolic_shape(f"B, {stride}*t")
    else:
        (b,), t = jax.export.symbolic_shape("B"), frames
    return jax.export.export(predictor_2d(config, variables))(
        jax.ShapeDtypeStruct((b, t, features), jnp.float32), jax.ShapeDtypeStruct((b, t), jnp.float32)
    )


def task(config: HallucinationConfig, streams: tuple[str, str] = ("x2d", "x3d"), weights: Any = None):
    """The six-term loss on (2D stream, 3D stream); the LossWeights are a step argument, default a=5 b=g=d=1 p=e=2."""
    from jaxgest import losses
    from jaxgest.train import Task

    if len(streams) != 2:
        raise ValueError(f"the hallucination net reads two streams (2D, 3D), got {streams}")

    def loss_fn(out: HallucinationOutputs, batch, params, weights):
        total, terms = losses.six_term_loss(
            out.logits_2d_BK, out.logits_hal_BK, out.logits_3d_BK, out.act_hal_BTC, out.act_3d_BTC, out.act_mask_BT,
            batch["label"], batch["weight"], weights, config.hal_reduction,
        )
        acc = lambda logits_BK: losses.accuracy(logits_BK, batch["label"], batch["weight"])
        metrics = {
            **terms,
            "accuracy": acc(out.logits_2d_BK + out.logits_hal_BK),  # 2D-only (fused); argmax of the mean is argmax of the sum
            "accuracy_net2d": acc(out.logits_2d_BK),
            "accuracy_hal": acc(out.logits_hal_BK),
            "accuracy_net3d": acc(out.logits_3d_BK),
        }
        return total, metrics

    def predict_fn(out: HallucinationOutputs, batch):
        return {
            "2d_only": (out.logits_2d_BK + out.logits_hal_BK).argmax(-1),
            "net2d": out.logits_2d_BK.argmax(-1),
            "hal": out.logits_hal_BK.argmax(-1),
            "net3d": out.logits_3d_BK.argmax(-1),
        }

    default = losses.LossWeights() if weights is None else losses.as_loss_weights(weights)
    return Task(
        name="hallucination",
        model=Hallucination(config),
        streams=tuple(streams),
        loss_fn=loss_fn,
        predict_fn=predict_fn,
        primary="2d_only",
        weights=losses.LossWeights(*(jnp.asarray(w, jnp.float32) for w in default)),
        config=config,
    )
