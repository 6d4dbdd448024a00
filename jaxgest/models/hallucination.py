"""Modality hallucination (after Hoffman, Gupta & Darrell 2016): three Res-TCN streams, one six-term loss.

The 2D net (``net2d``) and the hallucination net (``hal``) read the 2D skeleton; the 3D net
(``net3d``) reads the paired 3D skeleton. Training pulls the hallucination net's activations at
``hal_layer`` towards the 3D net's (``jaxgest.models.losses.six_term_loss``), so at test time the 2D
input alone gives the softmax of the fused (2D + Hal) logits: ``predict_2d`` / ``export_2d``
never touch the 3D net or a 3D input.

Registered as ``hallucination`` (the interface of ``jaxgest.models.base``): ``HallucinationConfig``,
``Hallucination(config)`` with ``__call__(x2d_BTF, x3d_BTF, mask_BT, *, train)``, its flags, ``task``
and ``init_runs`` (the trained runs of ``--init_2d`` / ``--init_3d``). Top-level parameter names are the
stream names, so ``--freeze net3d`` (or ``net3d/unit0``) selects by path prefix.

Staged training (docs/THESIS.md)::

    python -m experiments.train --model restcn --stream x2d --workdir runs/r2d      # stage 1, 2D
    python -m experiments.train --model restcn --stream x3d --workdir runs/r3d      # stage 1, 3D
    python -m experiments.train --model hallucination --init_2d runs/r2d --init_3d runs/r3d --workdir runs/hal

``--init_2d`` sets net2d *and* hal from the 2D run, ``--init_3d`` sets net3d; the streams take
the runs' architectures. ``--freeze`` defaults to ``net3d`` when ``--init_3d`` is given (nothing
otherwise: without init runs all three streams train from scratch, in one stage). A stream that
is frozen whole also runs in inference mode while training (BN running averages, no dropout),
so its parameters *and* batch statistics stay bit for bit as restored.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxgest import models
from jaxgest import serialize as record_lib
from jaxgest.errors import UserError
from jaxgest.models import losses
from jaxgest.models.base import InitRun
from jaxgest.models.hallucination_spec import FLAGS, NAME, STREAMS, TRAIN_DEFAULTS  # noqa: F401 (the registry interface)
from jaxgest.models.res_tcn import ResTCNConfig
from jaxgest.models.task import Task
from jaxgest.runs import checkpoint

NETS = ("net2d", "hal", "net3d")


def _backbone(name: str) -> Any:
    """The model module of a backbone: a registered model whose spec says ``BACKBONE`` (``models.backbones()``)."""
    if name not in models.backbones():
        raise UserError(f"backbone {name!r} not in {list(models.backbones())}")
    return models.get(name)


@dataclasses.dataclass(frozen=True)
class HallucinationConfig:
    """Three nets of one backbone: ``net2d`` is the architecture of the 2D and the hallucination streams."""

    net2d: Any = ResTCNConfig(num_classes=60)  # the backbone's Config
    net3d: Any = ResTCNConfig(num_classes=60)
    backbone: str = "restcn"  # a registered backbone (models.backbones()): Res-TCN, ST-GCN++
    hal_layer: str = "final"  # "final" (pre-pooling activation) or, for Res-TCN, "unit0".."unit8" (a unit's output)
    hal_reduction: str = "channel_mean"  # see jaxgest.models.losses.hallucination_loss
    detach_3d: bool = True  # the 3D activations are the target: the hallucination loss does not move the 3D net
    inference_streams: tuple[
        str, ...
    ] = ()  # streams run with BN running averages and no dropout in training (frozen ones)
    freeze: tuple[str, ...] = ()  # default --freeze of this experiment (parameter path prefixes)
    init_2d: str | None = None  # provenance of staged training: the Res-TCN runs the streams started from
    init_3d: str | None = None

    def __post_init__(self):
        want = _backbone(self.backbone).Config
        if not (isinstance(self.net2d, want) and isinstance(self.net3d, want)):
            raise UserError(
                f"backbone {self.backbone!r} needs two {want.__name__}s, got "
                f"{type(self.net2d).__name__} and {type(self.net3d).__name__}"
            )
        if self.net2d.num_classes != self.net3d.num_classes:
            raise UserError(f"2D and 3D streams have {self.net2d.num_classes} vs {self.net3d.num_classes} classes")
        for name, cfg in (("net2d", self.net2d), ("net3d", self.net3d)):
            if self.hal_layer not in cfg.layer_names:
                raise UserError(f"hal_layer {self.hal_layer!r} is not a layer of {name}: {cfg.layer_names}")
        geometry = [cfg.activation_geometry(self.hal_layer) for cfg in (self.net2d, self.net3d)]
        if geometry[0] != geometry[1]:
            raise UserError(
                f"hal_layer {self.hal_layer!r}: 2D and 3D activations differ in (channels, stride) "
                f"{geometry[0]} vs {geometry[1]}"
            )
        unknown = sorted(set(self.inference_streams) - set(NETS))
        if unknown:
            raise UserError(f"inference_streams {unknown} are not streams {NETS}")
        if self.hal_reduction not in losses.HAL_REDUCTIONS:
            raise UserError(f"hal_reduction {self.hal_reduction!r} not in {losses.HAL_REDUCTIONS}")

    @property
    def num_classes(self) -> int:
        return self.net2d.num_classes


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
        model = _backbone(self.config.backbone).Model
        self.net2d = model(self.config.net2d)
        self.hal = model(self.config.net2d)
        self.net3d = model(self.config.net3d)

    def __call__(
        self, x2d_BTF: jax.Array, x3d_BTF: jax.Array, mask_BT: jax.Array, *, train: bool = False
    ) -> HallucinationOutputs:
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


predictor = predictor_2d  # the registry's inference interface: the first (2D) stream only


def export_2d(
    config: HallucinationConfig, variables: dict[str, Any], features: int, frames: int | None = None
) -> jax.export.Exported:
    """The 2D-only predictor as a ``jax.export`` artefact (StableHLO + weights), batch size symbolic.

    ``frames=None`` also leaves T symbolic, as a multiple of the net's total stride (pad the input
    to one: padded frames are masked). ``exported.call(x2d_BTF, mask_BT)`` runs it; no 3D input
    and no 3D weights are in it. ``exported.serialize()`` gives bytes (needs the flatbuffers
    package); ``jax.export.deserialize(blob)`` loads them without the Python model code.
    """
    stride = config.net2d.activation_geometry("final")[1]
    if frames is None:
        b, t = jax.export.symbolic_shape(f"B, {stride}*t")
    else:
        (b,), t = jax.export.symbolic_shape("B"), frames
    return jax.export.export(predictor_2d(config, variables))(
        jax.ShapeDtypeStruct((b, t, features), jnp.float32), jax.ShapeDtypeStruct((b, t), jnp.float32)
    )


def task(config: HallucinationConfig, streams: tuple[str, str] = ("x2d", "x3d"), weights: Any = None) -> Task:
    """The six-term loss on (2D stream, 3D stream); the LossWeights are a step argument, default a=1 b=g=d=1 p=e=2."""
    if len(streams) != 2:
        raise UserError(f"the hallucination net reads two streams (2D, 3D), got {streams}")

    def loss_fn(out: HallucinationOutputs, batch, params, weights):
        total, terms = losses.six_term_loss(
            out.logits_2d_BK,
            out.logits_hal_BK,
            out.logits_3d_BK,
            out.act_hal_BTC,
            out.act_3d_BTC,
            out.act_mask_BT,
            batch["label"],
            batch["weight"],
            weights,
            config.hal_reduction,
        )
        acc = lambda logits_BK: losses.accuracy(logits_BK, batch["label"], batch["weight"])
        metrics = {
            **terms,
            "ce": terms["ce_hal_2d"],  # the cross-entropy of the 2D-only (fused) prediction, without the weights
            "accuracy": acc(
                out.logits_2d_BK + out.logits_hal_BK
            ),  # 2D-only (fused); argmax of the mean is argmax of the sum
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
        name=NAME,
        model=Hallucination(config),
        streams=tuple(streams),
        loss_fn=loss_fn,
        predict_fn=predict_fn,
        primary="2d_only",
        weights=losses.LossWeights(*(jnp.asarray(w, jnp.float32) for w in default)),
        config=config,
        scores_fn=lambda out, batch: jax.nn.softmax(
            ((out.logits_2d_BK + out.logits_hal_BK) / 2).astype(jnp.float32), -1
        ),
    )


# --------------------------------------------------------------------------- registry interface

# NAME, STREAMS, FLAGS, TRAIN_DEFAULTS: jaxgest.models.hallucination_spec (what the CLIs read without JAX);
# config_from_dict (nested backbone configs), train_defaults (its frozen streams) and predictor (2D only) are its own
Config = HallucinationConfig
Model = Hallucination


def config_from_dict(d: dict[str, Any]) -> HallucinationConfig:
    """run.json's model_config (nested dicts, lists for tuples) back into a HallucinationConfig."""
    if not isinstance(d, dict):
        raise record_lib.RecordError(f"hallucination model_config: expected an object, got {type(d).__name__}")
    if d.get("backbone", "restcn") not in models.backbones():
        raise record_lib.RecordError(f"hallucination model_config: unknown backbone {d.get('backbone')!r}")
    backbone = models.get(d.get("backbone", "restcn"))
    nets = {k: backbone.config_from_dict(d[k]) for k in ("net2d", "net3d") if k in d}
    return record_lib.from_dict(HallucinationConfig, {**d, **nets}, what="hallucination model_config")


def build(
    options: dict[str, Any],
    *,
    num_classes: int,
    streams: tuple[str, ...],
    freeze: tuple[str, ...] | None = None,
    frame_shapes: dict[str, tuple[int, ...]] | None = None,
) -> Task:
    """The three streams' configs (from the init runs where given) and the loss weights, from the flags' values."""
    if len(streams) != 2:
        raise UserError(
            f"--stream: the hallucination net reads a 2D and a 3D stream, e.g. x2d,x3d; got {','.join(streams)}"
        )
    dropout, name = options["dropout"], options["backbone"]
    backbone = _backbone(name)

    def stream_config(workdir: str | None, flag: str, stream: str) -> Any:
        if workdir:
            run = InitRun(flag, workdir, stream, (), name)
            cfg = backbone.config_from_dict(checkpoint.read_init_run(run, num_classes)["model_config"])
            # the run fixes the architecture; dropout and the compute dtype do not change the parameters
            cfg = dataclasses.replace(cfg, dtype=options["dtype"])
            return cfg if dropout is None else dataclasses.replace(cfg, dropout=dropout)
        defaults = {f.name: f.default for f in backbone.FLAGS}
        own = {"dtype": options["dtype"], **({} if dropout is None else {"dropout": dropout})}
        if "split_residual" in defaults:  # a flag of the backbone's own (Res-TCN's)
            own["split_residual"] = options["split_residual"]
        return backbone.build(
            {**defaults, **own}, num_classes=num_classes, streams=(stream,), frame_shapes=frame_shapes
        ).config

    if freeze is None:
        freeze = ("net3d",) if options["init_3d"] else ()
    absolute = lambda w: str(Path(w).absolute()) if w else None  # noqa: E731
    cfg = HallucinationConfig(
        net2d=stream_config(options["init_2d"], "--init_2d", streams[0]),
        net3d=stream_config(options["init_3d"], "--init_3d", streams[1]),
        backbone=name,
        hal_layer=options["hal_layer"],
        hal_reduction=options["hal_reduction"],
        inference_streams=tuple(s for s in NETS if s in freeze),
        freeze=tuple(freeze),
        init_2d=absolute(options["init_2d"]),
        init_3d=absolute(options["init_3d"]),
    )
    weights = losses.as_loss_weights(
        {**losses.LossWeights()._asdict(), **losses.parse_weights(options["loss_weights"])}
    )
    return task(cfg, streams, weights)


def train_defaults(config: HallucinationConfig) -> dict[str, Any]:
    """The spec's fine-tune recipe (SGD 1e-3, momentum 0.9, weight decay 5e-4) and the config's frozen streams."""
    return {**TRAIN_DEFAULTS, "freeze": config.freeze}


def init_runs(config: HallucinationConfig, streams: tuple[str, ...]) -> tuple[InitRun, ...]:
    """The trained backbone runs of the config (``init_2d`` gives net2d and hal, ``init_3d`` net3d), which
    ``jaxgest.training.stages`` puts into the fresh variables."""
    given = (
        ("--init_2d", config.init_2d, streams[0], ("net2d", "hal")),
        ("--init_3d", config.init_3d, streams[1], ("net3d",)),
    )
    return tuple(
        InitRun(flag, workdir, stream, targets, config.backbone) for flag, workdir, stream, targets in given if workdir
    )
