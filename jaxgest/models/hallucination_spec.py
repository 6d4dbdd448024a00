"""The hallucination net's spec: what the CLI layer reads of the model without importing its network (no JAX)."""

from __future__ import annotations

from typing import Any

from jaxgest import argtypes, models
from jaxgest.models import base, res_tcn_spec
from jaxgest.models.base import Flag

NAME = "hallucination"
MODULE = "jaxgest.models.hallucination"
STREAMS = ("x2d", "x3d")
HAL_REDUCTIONS = ("channel_mean", "frame_mean", "sum")  # jaxgest.models.losses.HAL_REDUCTIONS
WEIGHTS = ("a", "b", "g", "d", "p", "e")  # jaxgest.models.losses.LossWeights, in its order (run.json stores a list)
FLAGS = (
    Flag(
        "backbone",
        str,
        "restcn",
        "the network of the three streams (a registered model that captures its pre-pool "
        "activation: its spec says BACKBONE)",
        choices=models.BACKBONES,
    ),
    Flag(
        "dropout",
        argtypes.fraction,
        None,
        "dropout rate of the three streams (default Res-TCN 0.5, ST-GCN++ 0, or the --init runs' own)",
    ),
    Flag(
        "split_residual",
        bool,
        False,
        "Res-TCN streams without an --init run: residual units with two half-width branches",
    ),
    Flag(
        "dtype",
        str,
        "float32",
        "compute dtype; parameters stay float32 (bfloat16 is for GPUs)",
        choices=res_tcn_spec.DTYPES,
    ),
    Flag(
        "loss_weights",
        str,
        "",
        "loss weights over the defaults a=1,b=1,g=1,d=1,p=2,e=2 "
        "(a=5 is the thesis's value at its normalisation), e.g. a=5,p=1",
        metavar="NAME=V,...",
    ),
    Flag("hal_layer", str, "final", "layer of the hallucination loss: final (pre-pool), or for Res-TCN unit0..unit8"),
    Flag(
        "hal_reduction",
        str,
        "channel_mean",
        "hallucination loss: per channel, scaled to Res-TCN's 256 pre-pool channels "
        "(the same a for every backbone); the squared norm per frame (frame_mean, the default before); or summed as "
        "the torch reference does",
        choices=HAL_REDUCTIONS,
    ),
    Flag("init_2d", str, None, "run of a trained 2D net of the backbone: initialises net2d and hal", metavar="WORKDIR"),
    Flag(
        "init_3d",
        str,
        None,
        "run of a trained 3D net of the backbone: initialises net3d (and freezes it unless --freeze says otherwise)",
        metavar="WORKDIR",
    ),
)
# the fine-tune recipe (SGD 1e-3, momentum 0.9, weight decay 5e-4); train_defaults adds the config's frozen streams
TRAIN_DEFAULTS: dict[str, Any] = {"learning_rate": 1e-3, "nesterov": False, "weight_decay": 5e-4}
# the 2D-only predictor: softmax((net2d + hal) / 2) of the 2D stream; no 3D weight is in the file
EXPORT = {"sequence": "jaxgest.serving.export:hallucination_graph"}


def record_flags(model_config: dict[str, Any], weights: Any) -> dict[str, Any]:
    """The flag values that rebuild run.json's ``model_config`` (the init runs are read again) and loss weights."""
    net2d, net3d = model_config.get("net2d", {}), model_config.get("net3d", {})
    values = dict(zip(WEIGHTS, weights)) if isinstance(weights, (list, tuple)) else dict(weights)
    out = {
        name: model_config[name]
        for name in ("backbone", "hal_layer", "hal_reduction", "init_2d", "init_3d")
        if name in model_config
    }
    if net2d.get("dropout") == net3d.get("dropout"):  # else each stream keeps its --init run's own
        out["dropout"] = net2d.get("dropout")
    if "split_residual" in net2d:
        out["split_residual"] = net2d["split_residual"]
    if "dtype" in net2d:
        out["dtype"] = net2d["dtype"]
    out["loss_weights"] = ",".join(f"{k}={values[k]!r}" for k in WEIGHTS if k in values)
    return out


__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
