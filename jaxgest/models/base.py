"""The model contract: what a model states, and what this base supplies for everything it leaves out.

A model is its spec (what the registry names and the CLIs read to build their parsers: no JAX, Flax
or network code, so every ``--help`` stays fast) and its model module (``MODULE``: network, config,
task). A small model may be one module that is both (``MODULE`` left out); it then loads JAX with
every parser. Each ends with one line, ``__getattr__ = base.supply(__name__)``, through which this
base gives it every name of ``SPEC_DEFAULTS`` / ``MODULE_DEFAULTS`` that it does not define itself.

The spec states::

    NAME = "restcn"                      # the registry key, and the ``task`` field of run.json
    STREAMS = ("x3d",)                   # default input streams
    FLAGS = (Flag(...), ...)             # its own command-line options

and, where it differs from the base's::

    MODULE = "jaxgest.models.res_tcn"    # the model module; base: the spec itself
    TRAIN_DEFAULTS = {...}               # TrainConfig fields it changes (what --help shows); base: none
    RECIPES = {"default": {flag: value}} # its entries of experiments.settings' named recipes, over their common
                                         # part (a given flag wins); base: none
    EXPORT = "package.module:function"   # its ONNX exporter, or the name of a function of MODULE:
                                         # fn(config, variables, normalizer) -> {"sequence": ModelProto, ...}
                                         # (jaxgest.serving.export); base: None, not exportable
    BACKBONE = True                      # the hallucination net may use it for its three streams: its Model takes
                                         # ``capture=layer`` and its Config has layer_names, activation_geometry,
                                         # dropout and dtype; base: False
    DEVICE_PER_CORE = True               # one XLA device per core on a multi-core CPU; base: False
    record_flags(model_config, weights) -> {flag name: value}   # run.json's model_config and weights back
                                         # into its flags (--config RUN_DIR); base: the flags that are
                                         # fields of the same name in model_config

The model module re-exports ``NAME``, ``STREAMS``, ``FLAGS`` (and ``TRAIN_DEFAULTS``) from its spec and
states::

    Config                               # its frozen config dataclass
    Model                                # its Flax module: __call__(*x_BTF per stream, mask_BT, *, train)
    build(options, *, num_classes, streams, freeze, frame_shapes) -> Task   # from its flags' values
                                         # (frame_shapes: the manifest's per-frame shape of each stream)
    task(config, streams, weights=None) -> Task

and, where it differs from the base's::

    config_from_dict(d) -> Config        # run.json's model_config back into a Config; base: the dataclass's
                                         # fields (jaxgest.serialize.from_dict)
    train_defaults(config) -> dict       # TrainConfig fields for this config; base: the spec's TRAIN_DEFAULTS
                                         # (a field that a CLI flag sets is the spec's, which --help states:
                                         # config-dependent values only for fields no flag sets, e.g. freeze)
    predictor(config, variables) -> fn(x_BTF, mask_BT) -> probs_BK (or per frame, probs_BTK) on the run's
                                         # first stream (jaxgest.serving.classifier, experiments.predict);
                                         # base: the jitted softmax of Model(config).apply(variables, x, mask)

and optionally ``init_runs(config, streams) -> (InitRun, ...)``: the parts of its variables that trained runs
give (stage-wise initialisation, ``jaxgest.training.stages``; no base: none).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Sequence
from types import ModuleType
from typing import Any

from jaxgest.errors import UserError


@dataclasses.dataclass(frozen=True)
class Flag:
    """One command-line option of a model: ``--name`` of ``type`` with ``default``."""

    name: str
    type: Any  # float, int, str, or bool (a switch: off unless given)
    default: Any
    help: str
    choices: Sequence[Any] | None = None
    metavar: str | None = None

    @property
    def option(self) -> str:
        return "--" + self.name


@dataclasses.dataclass(frozen=True)
class InitRun:
    """A trained run that initialises parts of a model: ``workdir`` (given as ``flag``), a ``task`` run on
    ``stream``, whose variables become the top-level parts ``targets`` (e.g. net2d and hal)."""

    flag: str
    workdir: str
    stream: str
    targets: tuple[str, ...]
    task: str


class InitRunError(UserError):
    """A run (e.g. --init_2d / --init_3d) that cannot initialise this one: another model, stream, class count or
    data."""


def config_flags(flags: Sequence[Flag], model_config: dict[str, Any]) -> dict[str, Any]:
    """The values of the ``flags`` that are fields of the same name in run.json's ``model_config``."""
    return {f.name: model_config[f.name] for f in flags if f.name in model_config}


# --------------------------------------------------------------------------- what the base supplies


def _record_flags(m: ModuleType) -> Callable[[dict[str, Any], Any], dict[str, Any]]:
    def record_flags(model_config: dict[str, Any], weights: Any) -> dict[str, Any]:
        """The flag values that rebuild run.json's ``model_config``: the flags that are its fields."""
        return config_flags(m.FLAGS, model_config)

    return record_flags


def _config_from_dict(m: ModuleType) -> Callable[[dict[str, Any]], Any]:
    def config_from_dict(d: dict[str, Any]) -> Any:
        """run.json's model_config back into the model's Config."""
        from jaxgest import serialize  # JAX-free, but a spec's import needs none of it

        return serialize.from_dict(m.Config, d, what=f"{m.NAME} model_config")

    return config_from_dict


def _train_defaults(m: ModuleType) -> Callable[[Any], dict[str, Any]]:
    def train_defaults(config: Any) -> dict[str, Any]:
        """TrainConfig fields that differ from TrainConfig's defaults: the spec's TRAIN_DEFAULTS."""
        return dict(m.TRAIN_DEFAULTS)

    return train_defaults


def _predictor(m: ModuleType) -> Callable[[Any, dict[str, Any]], Callable[[Any, Any], Any]]:
    def predictor(config: Any, variables: dict[str, Any]) -> Callable[[Any, Any], Any]:
        """A jitted ``(x_BTF, mask_BT) -> softmax(Model(config).apply(variables, x_BTF, mask_BT))`` over the last
        axis: inference mode (``train`` left at its default: BatchNorm running averages, no dropout)."""
        import jax  # a spec's import (and every --help) loads no JAX

        model = m.Model(config)
        return jax.jit(lambda x_BTF, mask_BT: jax.nn.softmax(model.apply(variables, x_BTF, mask_BT), -1))

    return predictor


# name -> (the module -> the value it gets when it does not define the name)
SPEC_DEFAULTS: dict[str, Callable[[ModuleType], Any]] = {
    "MODULE": lambda m: m.__name__,
    "TRAIN_DEFAULTS": lambda m: {},
    "RECIPES": lambda m: {},
    "EXPORT": lambda m: None,
    "BACKBONE": lambda m: False,
    "DEVICE_PER_CORE": lambda m: False,
    "record_flags": _record_flags,
}
MODULE_DEFAULTS: dict[str, Callable[[ModuleType], Any]] = {
    "config_from_dict": _config_from_dict,
    "train_defaults": _train_defaults,
    "predictor": _predictor,
}


def supply(module_name: str) -> Callable[[str], Any]:
    """The ``__getattr__`` (PEP 562) of a model's spec or module: the base's value of a contract name that the
    module does not define (set on the module at first use), an AttributeError for any other name."""
    defaults = {**SPEC_DEFAULTS, **MODULE_DEFAULTS}

    def __getattr__(name: str) -> Any:
        if name not in defaults:
            raise AttributeError(f"module {module_name!r} has no attribute {name!r}")
        module = sys.modules[module_name]
        value = defaults[name](module)
        setattr(module, name, value)
        return value

    return __getattr__
