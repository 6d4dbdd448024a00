"""What every registered model declares for the CLI layer: its spec (flags as data, no argparse, no JAX here).

A model is two modules. Its spec, ``jaxgest/models/<name>_spec.py``, is what the registry names and
what the CLIs read to build their parsers; it imports no JAX, Flax or network code, so every
``--help`` stays fast::

    NAME = "restcn"                      # the registry key, and the ``task`` field of run.json
    MODULE = "jaxgest.models.res_tcn"    # the model module (network, config, task)
    STREAMS = ("x3d",)                   # default input streams
    FLAGS = (Flag(...), ...)             # its own command-line options
    TRAIN_DEFAULTS = {...}               # TrainConfig fields it changes (what --help shows per model)
    record_flags(model_config, weights) -> {flag name: value}   # run.json's model_config and weights
                                         # back into its flags (experiments.train --config RUN_DIR)

and optionally ``DEVICE_PER_CORE = True`` (on a multi-core CPU the step is fastest with one XLA
device per core). The model module (``MODULE``) re-exports ``NAME``, ``STREAMS`` and ``FLAGS`` from
its spec and has::

    Config                               # its frozen config dataclass
    config_from_dict(d) -> Config        # run.json's model_config back into a Config
    build(options, *, num_classes, streams, freeze, frame_shapes) -> Task   # from its flags' values
                                         # (frame_shapes: the manifest's per-frame shape of each stream)
    task(config, streams, weights=None) -> Task
    train_defaults(config) -> dict       # the spec's TRAIN_DEFAULTS, plus any that depend on the config

and optionally ``init_params(config, data_config) -> hook | None`` (stage-wise initialisation) and
``predictor(config, variables) -> fn(x_BTF, mask_BT) -> probs_BK`` (or per frame, ``probs_BTK``) on the
run's first stream, which ``jaxgest.serving.classifier`` and ``experiments.predict`` use.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any


@dataclasses.dataclass(frozen=True)
class Flag:
    """One command-line option of a model: ``--name`` of ``type`` with ``default``."""

    name: str
    type: Any  # float, int, str, or bool (a switch: off unless given)
    default: Any
    help: str
    choices: tuple[Any, ...] | None = None
    metavar: str | None = None

    @property
    def option(self) -> str:
        return "--" + self.name


def config_flags(flags: Sequence[Flag], model_config: dict[str, Any]) -> dict[str, Any]:
    """The values of the ``flags`` that are fields of the same name in run.json's ``model_config``."""
    return {f.name: model_config[f.name] for f in flags if f.name in model_config}
