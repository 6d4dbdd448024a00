"""The model registry: name -> the model's spec module, each with the contract of ``base``.

    from jaxgest import models
    models.names()                       # ('hallucination', 'lstm', 'restcn', 'stgcn')
    models.spec("restcn")                # jaxgest.models.res_tcn_spec: flags, streams, defaults (no JAX)
    module = models.get("restcn")        # jaxgest.models.res_tcn: network, config, task
    models.exporters("lstm")             # {"sequence": fn, "step": fn}: its ONNX graphs (jaxgest.serving.export)
    models.backbones()                   # ('restcn', 'stgcn'): what the hallucination net's streams may be
    task = models.task_from_record(run_record)

Adding a model is its module (and, to keep --help free of JAX, its spec) and one line in ``REGISTRY``
(docs/CONTRIBUTING.md): the CLIs, the recipes, export and the hallucination backbones read the spec.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

from jaxgest.errors import UserError
from jaxgest.models.base import Flag

__all__ = [
    "BACKBONES",
    "REGISTRY",
    "Flag",
    "NoExporterError",
    "UnknownModelError",
    "backbones",
    "default_host_devices",
    "exporters",
    "get",
    "names",
    "spec",
    "task_from_record",
]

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


def backbones() -> tuple[str, ...]:
    """The registered models whose spec says ``BACKBONE = True``, sorted: the hallucination net's ``--backbone``."""
    return tuple(n for n in names() if spec(n).BACKBONE)


class _Backbones(Sequence):
    """``backbones()`` read when asked, so a model registered after a spec's import is one (``--backbone`` choices)."""

    def __getitem__(self, i):
        return backbones()[i]

    def __len__(self) -> int:
        return len(backbones())

    def __repr__(self) -> str:
        return repr(backbones())


BACKBONES: Sequence[str] = _Backbones()


class NoExporterError(UserError):
    """A model whose spec declares no ONNX exporter, or one that does not resolve."""


def _resolve(path: str, module: str, what: str) -> Callable[..., object]:
    """``package.module:function``, or the name of a function of the model's ``module``."""
    mod, sep, attr = path.rpartition(":")
    try:
        fn = getattr(importlib.import_module(mod if sep else module), attr)
    except (ImportError, AttributeError) as e:
        raise NoExporterError(f"{what} {path!r} does not resolve: {e}") from e
    if not callable(fn):
        raise NoExporterError(f"{what} {path!r} is not a function")
    return fn


def exporters(name: str) -> dict[str, Callable[..., object]]:
    """{graph kind: fn(config, variables, normalizer) -> onnx ModelProto} of model ``name``: the spec's ``EXPORT``
    ("sequence": whole sequences, and optionally "step": one streaming frame), each imported on use."""
    s = spec(name)
    if not s.EXPORT:
        exportable = [n for n in names() if spec(n).EXPORT]
        raise NoExporterError(f"no ONNX export for model {name!r}; exportable: {', '.join(exportable)}")
    if "sequence" not in s.EXPORT:
        raise NoExporterError(f"{s.__name__}.EXPORT names no 'sequence' graph: {sorted(s.EXPORT)}")
    return {kind: _resolve(path, s.MODULE, f"{s.__name__}.EXPORT[{kind!r}]") for kind, path in s.EXPORT.items()}


def default_host_devices(name: str, batch_size: int) -> int:
    """CPU devices a run of model ``name`` is fastest on: one per core for a model that declares
    ``DEVICE_PER_CORE`` when the batch divides over them (``jaxgest.devices.cpu.devices_per_core``), else 1."""
    from jaxgest.devices import cpu

    return cpu.devices_per_core(batch_size) if spec(name).DEVICE_PER_CORE else 1


def task_from_record(record: dict[str, Any]):
    """The Task of a run (its run.json): the model's config, the run's streams and loss weights."""
    name = record.get("task")
    module = get(name)
    config = module.config_from_dict(record["model_config"])
    return module.task(config, tuple(record["data_config"]["streams"]), record.get("weights"))
