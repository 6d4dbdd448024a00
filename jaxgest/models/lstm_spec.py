"""The LSTM's spec: what the CLI layer reads of the model without importing its network (no JAX)."""

from __future__ import annotations

from typing import Any

from jaxgest import argtypes
from jaxgest.models import base
from jaxgest.models.base import Flag

NAME = "lstm"
MODULE = "jaxgest.models.lstm"
STREAMS = ("openpose",)
# DEVICE_PER_CORE: False (the base's). One device per core is 1.7x faster on an idle machine, but its all-reduce
# can deadlock XLA:CPU when the host runs ahead (jaxgest.devices.cpu) and, beside other work, it is slower than one
# device (280 vs 477-497 samples/s at load 15-20, benchmarks/README.md): the default is one device;
# --host_devices N asks for the other layout
FLAGS = (
    Flag("hidden", argtypes.positive_int, 128, "hidden size", metavar="H"),
    Flag("layers", argtypes.positive_int, 1, "stacked recurrent layers", metavar="N"),
    Flag("dropout", argtypes.fraction, 0.0, "dropout between layers and before the head"),
    Flag(
        "dtype",
        str,
        "float32",
        "compute dtype of the matmuls; the carry and gates stay float32",
        choices=("float32", "bfloat16"),
    ),
)
# the thesis's online recogniser trains with Adam 1e-3 and sees each sequence from its start
TRAIN_DEFAULTS: dict[str, Any] = {"optimizer": "adam", "learning_rate": 1e-3, "crop": "start"}
RECIPES: dict[str, dict[str, Any]] = {
    # the online LSTM's own (chosen on MSR Action3D's carved validation, docs/RECIPES.md): its Adam 1e-3 under
    # the cosine schedule, dropout 0.5 before the head and Res-TCN's augmentation; it still streams exactly
    "default": {"schedule": "cosine", "dropout": 0.5, "augment": "rotate,scale,shear,crop_resize"},
}
# the whole sequence, and one streaming frame with the carried state (jaxgest.serving.onnx_runtime.OnnxRecogniser)
EXPORT = {"sequence": "jaxgest.serving.export:lstm_sequence_graph", "step": "jaxgest.serving.export:lstm_step_graph"}
# record_flags: the base's (its flags are its config's fields; the LSTM has no loss weights)

__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
