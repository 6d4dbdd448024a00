"""ST-GCN++'s spec: what the CLI layer reads of the model without importing its network (no JAX)."""

from __future__ import annotations

from typing import Any

from jaxgest import argtypes
from jaxgest.models import base
from jaxgest.models.base import Flag, config_flags
from jaxgest.skeleton import layouts

NAME = "stgcn"
MODULE = "jaxgest.models.st_gcn"
STREAMS = ("x3d",)
FLAGS = (
    Flag("dropout", argtypes.fraction, 0.0, "dropout before the classifier"),
    Flag(
        "graph",
        layouts.graph_name,
        "auto",
        "skeleton graph: auto (the layout --layout or the manifest names, else from the stream's "
        "name and joint count), or a layout's name",
        choices=("auto", *layouts.LAYOUTS),
    ),
    Flag(
        "graph_parents",
        str,
        None,
        "a custom layout's parent list, comma-separated (parents[j] = the joint j hangs "
        "from; the root is its own parent)",
        metavar="P0,P1,...",
    ),
    Flag(
        "dtype",
        str,
        "float32",
        "compute dtype; parameters stay float32 (bfloat16 is for GPUs)",
        choices=("float32", "bfloat16"),
    ),
)
# PYSKL's ST-GCN++ optimiser: SGD, momentum 0.9, Nesterov, lr 0.1, weight decay 5e-4
TRAIN_DEFAULTS: dict[str, Any] = {"learning_rate": 0.1, "weight_decay": 5e-4}
EXPORT = {"sequence": "jaxgest.serving.export:stgcn_graph"}
BACKBONE = True


def record_flags(model_config: dict[str, Any], weights: Any) -> dict[str, Any]:
    """The flag values that rebuild run.json's ``model_config``: its graph by name, or a custom one by its parents."""
    out = config_flags(FLAGS, model_config)
    parents = model_config.get("parents")
    if parents is not None:
        out.update(graph="auto", graph_parents=",".join(str(p) for p in parents))
    return out


__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
