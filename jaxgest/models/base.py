"""What every registered model module declares for the CLI layer: its flags, as data (no argparse here).

A model module (``jaxgest/models/<name>.py``) exposes the same names::

    NAME = "restcn"                      # the registry key, and the ``task`` field of run.json
    Config                               # its frozen config dataclass
    STREAMS = ("x3d",)                   # default input streams
    FLAGS = (Flag(...), ...)             # its own command-line options
    config_from_dict(d) -> Config        # run.json's model_config back into a Config
    build(options, *, num_classes, streams, freeze, frame_shapes) -> Task   # from its flags' values
                                         # (frame_shapes: the manifest's per-frame shape of each stream)
    task(config, streams, weights=None) -> Task
    train_defaults(config) -> dict       # TrainConfig fields that differ from TrainConfig's defaults

and optionally ``init_params(config, data_config) -> hook | None`` (stage-wise initialisation),
``DEVICE_PER_CORE = True`` (on a multi-core CPU the step is fastest with one XLA device per core) and
``predictor(config, variables) -> fn(x_BTF, mask_BT) -> probs_BK`` (or per frame, ``probs_BTK``) on the
run's first stream, which ``jaxgest.inference`` and ``experiments.predict`` use.
"""

from __future__ import annotations

import dataclasses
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
