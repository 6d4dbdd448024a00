"""The model registry: name -> the model's spec module, each with the interface of ``base``.

    from jaxgest import models
    models.names()                       # ('hallucination', 'lstm', 'restcn', 'stgcn')
    models.spec("restcn")                # jaxgest.models.res_tcn_spec: flags, streams, defaults (no JAX)
    module = models.get("restcn")        # jaxgest.models.res_tcn: network, config, task
    task = models.task_from_record(run_record)

Adding a model is its module, its spec and one line in ``REGISTRY`` (docs/CONTRIBUTING.md).
"""

from __future__ import annotations

import importlib
from types import ModuleType
from typing import Any

from jaxgest.errors import UserError
from jaxgest.models.base import Flag

__all__ = ["REGISTRY", "Flag", "UnknownModelError", "default_host_devices", "get", "names", "spec", "task_from_record"]

# name -> spec module (JAX-free); the spec's MODULE names the model module
REGISTRY: dict[str, str] = {
    "restcn": "jaxgest.models.res_tcn_spec",
    "hallucination": "jaxgest.models.hallucination_spec",
    "lstm": "jaxgest.models.lstm_spec",
    "stgcn": "jaxgest.models.st_gcn_spec",
}


class UnknownModelError(UserError):
    """A model name that is not registered."""


def names() -> tuple[str, ...]:
    """The registered model names, sorted."""
    return tuple(sorted(REGISTRY))


def spec(name: str) -> ModuleType:
    """The spec of model ``name``: its flags, streams and training defaults, without JAX (``base``)."""
    if name not in REGISTRY:
        raise UnknownModelError(f"unknown model {name!r}; registered: {', '.join(names())}")
    return importlib.import_module(REGISTRY[name])


def get(name: str) -> ModuleType:
    """The module of model ``name`` (imported on first use; imports JAX and Flax)."""
    return importlib.import_module(spec(name).MODULE)


def default_host_devices(name: str, batch_size: int) -> int:
    """CPU devices a run of model ``name`` is fastest on: one per core for a model that declares
    ``DEVICE_PER_CORE`` when the batch divides over them (``jaxgest.devices.cpu.devices_per_core``), else 1."""
    from jaxgest.devices import cpu

    return cpu.devices_per_core(batch_size) if getattr(spec(name), "DEVICE_PER_CORE", False) else 1


def task_from_record(record: dict[str, Any]):
    """The Task of a run (its run.json): the model's config, the run's streams and loss weights."""
    name = record.get("task")
    module = get(name)
    config = module.config_from_dict(record["model_config"])
    return module.task(config, tuple(record["data_config"]["streams"]), record.get("weights"))
