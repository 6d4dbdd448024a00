"""Flags -> the LSTM Task, and its rebuild from a workdir's run.json.

Registered in experiments/configs.py (MODEL_BUILDERS / RECORD_BUILDERS["lstm"])::

    python -m experiments.train --model lstm                       # openpose stream, 1 x 128, Adam 1e-3
    python -m experiments.train --model lstm --hidden 256 --layers 2 --dropout 0.2 --stream x2d
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

from jaxgest.models import lstm
from jaxgest.train import Task


def build_task(args: argparse.Namespace, num_classes: int, streams: tuple[str, ...], features: dict[str, int]) -> Task:
    """The LSTM on the first of ``streams`` (any stream works: its frames are flattened to F)."""
    if len(streams) != 1:
        raise ValueError(f"--model lstm reads one stream, got --stream {','.join(streams)}")
    cfg = lstm.LSTMConfig(
        num_classes=num_classes,
        hidden=args.hidden,
        layers=args.layers,
        dropout=0.0 if args.dropout is None else args.dropout,
        dtype=args.dtype,
    )
    return lstm.task(cfg, streams[0])


def task_from_record(record: dict[str, Any]) -> Task:
    """The Task of an LSTM run from its run.json (model_config and the data stream)."""
    names = {f.name for f in dataclasses.fields(lstm.LSTMConfig)}
    unknown = sorted(set(record["model_config"]) - names)
    if unknown:
        raise ValueError(f"run.json: LSTM model_config has unknown fields {unknown} (written by a newer jaxgest?)")
    return lstm.task(lstm.LSTMConfig(**record["model_config"]), record["data_config"]["streams"][0])
