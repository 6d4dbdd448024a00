"""Res-TCN's spec: what the CLI layer reads of the model without importing its network (no JAX)."""

from __future__ import annotations

from typing import Any

from jaxgest import argtypes
from jaxgest.models import base
from jaxgest.models.base import Flag, config_flags

NAME = "restcn"
MODULE = "jaxgest.models.res_tcn"
STREAMS = ("x3d",)
DTYPES = ("float32", "bfloat16")
FLAGS = (
    Flag("dropout", argtypes.fraction, 0.5, "dropout rate before every residual conv"),
    Flag(
        "l1",
        argtypes.nonnegative_float,
        1e-4,
        "L1 weight on the conv kernels, not biases (a loss weight: sweepable as l1)",
    ),
    Flag("split_residual", bool, False, "residual units with two parallel half-width branches (thesis option)"),
    Flag("dtype", str, "float32", "compute dtype; parameters stay float32 (bfloat16 is for GPUs)", choices=DTYPES),
    Flag("label_smoothing", argtypes.fraction, 0.0, "label smoothing of the cross-entropy targets"),
)
# TRAIN_DEFAULTS: none (the base's), TrainConfig's defaults are Kim & Reiter's recipe (SGD, lr 0.01)
RECIPES: dict[str, dict[str, Any]] = {
    "default": {
        "schedule": "cosine",
        "label_smoothing": 0.1,
        "augment": "rotate,scale,shear,crop_resize",
    },
}
EXPORT = {"sequence": "jaxgest.serving.export:restcn_graph"}
BACKBONE = True


def record_flags(model_config: dict[str, Any], weights: Any) -> dict[str, Any]:
    """The flag values that rebuild run.json's ``model_config`` and ``weights``."""
    return {**config_flags(FLAGS, model_config), "l1": weights["l1"]}


__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
