"""Where each training flag's default lives, once: read by the CLIs' flags, the recipes and --help.

A flag that sets a config field has no default of its own. Where neither the command line nor ``--recipe``
gives it, it is that field's default (DataConfig's; TrainConfig's under the model spec's ``TRAIN_DEFAULTS``; a
model ``Flag``'s default), and a budget flag is the budget rule's (``jaxgest.training.config.RULE``). A named
recipe (``RECIPES``, and over its common part a model's own entry, its spec's ``RECIPES``) gives flags other
values. ``apply_recipe`` resolves a run's flags in that order; ``--help`` states the result from the same
functions (``value``, ``default_text``). JAX-free: every parser and ``--help`` read it.
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

from jaxgest import models
from jaxgest.data.pipeline import DataConfig
from jaxgest.training import config as budget_lib
from jaxgest.training.config import AugmentConfig, TrainConfig

DATA_FIELDS = {  # flag -> the DataConfig field it sets
    "standardize": "standardize",
    "align_3d": "align_3d",
    "center": "center",
    "body_rotate": "rotate",
    "body_scale": "scale",
    "modality": "modality",
    "val_split": "val_split",
    "val_fraction": "val_fraction",
    "val_by": "val_by",
    "val_seed": "val_seed",
}
TRAIN_FIELDS = (  # flags of the TrainConfig field of the same name
    "seed",
    "optimizer",
    "learning_rate",
    "weight_decay",
    "schedule",
    "decay_steps",
    "clip_norm",
    "plateau_patience",
    "plateau_patience_epochs",
    "augment",
    "crop",
    "eval_every",
    "log_every",
    "test_clips",
    "refit",
)
AUGMENT_FIELDS = {"augment_pairing": "paired"}  # flag -> the AugmentConfig field it sets (TrainConfig.augment)
# a field's value as its flag spells it (the others are spelled alike)
AS_FLAG: dict[str, Callable[[Any], Any]] = {
    "augment": lambda a: ",".join(a.ops) or "none",
    "decay_steps": lambda steps: ",".join(map(str, steps)) or None,
    "clip_norm": lambda v: v or False,  # 0: off
    "plateau_patience_epochs": lambda v: v or False,
    "refit": lambda v: "on" if v else "off",
    "augment_pairing": lambda paired: "projected" if paired else "independent",
}
# a budget flag's value where no recipe gives one and the budget rule does not decide it
BUDGET_BASE = {"epochs": None, "min_steps": 0}
BUDGET_FLAGS = ("steps", "epochs", "batch_size", "warmup_steps", "min_steps", "early_stop_patience", "refit")
# thesis: the Kim & Reiter / thesis settings (docs/THESIS.md): TrainConfig's and DataConfig's defaults, on a fixed
# budget (TrainConfig's 800 steps at batch 64, no warmup, no early stop, no refit); reduce-on-plateau on the test
# split, dataset-wide standardisation, no augmentation. default: chosen by the measurements in docs/RECIPES.md,
# its budget by the rule of jaxgest.training.config.budget_rule (batch, steps with a floor, warmup, early stop).
RECIPES: dict[str, dict[str, dict[str, Any]]] = {
    "default": {
        "common": {
            "center": "sample",
            "body_scale": True,
            "standardize": False,
            "augment": "default",
            "val_fraction": 0.2,
            "epochs": budget_lib.EPOCHS,
            "min_steps": budget_lib.MIN_STEPS,
            "refit": "auto",
        },
    },
    "thesis": {
        "common": {
            flag: getattr(TrainConfig, flag) for flag in ("steps", "batch_size", "warmup_steps", "early_stop_patience")
        }
        | {"refit": AS_FLAG["refit"](TrainConfig.refit)}
    },
}


def recipe(name: str, model: str) -> dict[str, Any]:
    """The flag values of recipe ``name`` for ``model``: the common part, the model's own entry over it."""
    return {**RECIPES[name].get("common", {}), **models.spec(model).RECIPES.get(name, {})}


def field_default(config: type, field: str) -> Any:
    """The default of a config dataclass's field."""
    return {f.name: f.default for f in dataclasses.fields(config)}[field]


def base(flag: str, model: str) -> Any:
    """``flag``'s value where neither the command line nor a recipe gives it (None: the budget rule's, or unset)."""
    if flag in DATA_FIELDS:
        return field_default(DataConfig, DATA_FIELDS[flag])
    if flag in TRAIN_FIELDS:
        field = models.spec(model).TRAIN_DEFAULTS.get(flag, field_default(TrainConfig, flag))
        return AS_FLAG.get(flag, lambda v: v)(field)
    if flag in AUGMENT_FIELDS:
        return AS_FLAG[flag](field_default(AugmentConfig, AUGMENT_FIELDS[flag]))
    if flag in BUDGET_FLAGS:
        return BUDGET_BASE.get(flag)
    own = {f.name: f.default for f in models.spec(model).FLAGS}
    if flag in own:
        return own[flag]
    raise KeyError(f"{flag!r} is not a setting of --model {model}")


def value(flag: str, recipe_name: str, model: str) -> Any:
    """What ``flag`` is in a run of ``model`` under ``--recipe recipe_name`` that does not give it."""
    given = recipe(recipe_name, model)
    return given[flag] if flag in given else base(flag, model)


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return "none" if value is None else f"'{value}'" if value in ("", "default") else str(value)


def default_text(flag: str, owners: Sequence[str] | None = None) -> str:
    """What --help says a flag defaults to, from ``recipe`` and ``base``: its value under the default recipe for
    each model (``owners``: the models that have the flag; all by default), and where another recipe differs.

    e.g. ``sample (recipe thesis: none)``; ``hallucination, lstm 0.001; restcn 0.01; stgcn 0.1``.
    """
    owners = list(owners or models.names())

    def shown(recipe_name: str, model: str) -> str:
        v = value(flag, recipe_name, model)
        return budget_lib.RULE[flag] if v is None and flag in budget_lib.RULE else _fmt(v)

    others = [r for r in RECIPES if r != "default"]
    text = {}
    for m in owners:
        first = shown("default", m)
        differ = [f"recipe {r}: {v}" for r in others if (v := shown(r, m)) != first]
        text[m] = first + (f" ({', '.join(differ)})" if differ else "")
    if len(set(text.values())) == 1:
        return text[owners[0]]
    groups: dict[str, list[str]] = {}  # the models of one value together, in the registry's order
    for m, t in text.items():
        groups.setdefault(t, []).append(m)
    return "; ".join(f"{', '.join(ms)} {t}" for t, ms in groups.items())


def default_help(flag: str, owners: Sequence[str] | None = None) -> str:
    """``default_text`` escaped for argparse's %-formatting of a help string."""
    return default_text(flag, owners).replace("%", "%%")


def with_default(flag: str, text: str) -> str:
    """``text`` with the flag's default as ``default_text`` states it."""
    return f"{text} (default: {default_help(flag)})"


def apply_recipe(args: argparse.Namespace) -> argparse.Namespace:
    """``args`` with every setting that the command line did not give set from ``--recipe``, else ``base``."""
    given = recipe(args.recipe, args.model)
    out = argparse.Namespace(**vars(args))
    model_flags = {f.name for f in models.spec(args.model).FLAGS}
    if args.steps is not None or args.epochs is not None:  # a budget on the command line replaces the recipe's
        given = {k: v for k, v in given.items() if k not in ("steps", "epochs")}
    out.given_budget = {n: f"--{n}" for n in BUDGET_FLAGS if getattr(args, n, None) is not None}
    out.given_budget.update(
        {
            n: f"recipe {args.recipe}"
            for n in BUDGET_FLAGS
            if n in given and n not in out.given_budget and n not in ("epochs", "min_steps", "refit")
        }
    )
    for name, v in given.items():  # a model flag is unset where absent (argparse.SUPPRESS), any other where None
        if name in model_flags:
            if not hasattr(out, name):
                setattr(out, name, v)
        elif getattr(out, name, None) is None:
            setattr(out, name, v)
    for name in (*DATA_FIELDS, *TRAIN_FIELDS, *AUGMENT_FIELDS, *BUDGET_FLAGS):
        if getattr(out, name, None) is None:
            setattr(out, name, base(name, args.model))
    return out
