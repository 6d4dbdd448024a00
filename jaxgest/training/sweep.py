"""Vmapped loss-weight sweeps: S settings trained in ONE compiled program.

``jax.vmap(train_step, in_axes=(0, None, 0))`` maps the generic train step over a stacked
state (every setting its own parameters, batch statistics, optimizer state, learning rate and
plateau counters) and stacked loss weights, while all settings see the same batches. All
settings start from the same initialisation and dropout keys, so setting k ends where a single
``train.train_and_evaluate`` run with weights k ends (up to float rounding). Works for any Task
whose loss takes weights: the hallucination net's ``LossWeights``, Res-TCN's ``{"l1": ...}``.

    WORKDIR/sweep.json      the run record (configs, classes, normalisers) plus the settings
    WORKDIR/metrics.jsonl   train/eval events, one line per setting ("setting": k)
    WORKDIR/checkpoints/    the stacked state (resume continues the sweep)
    WORKDIR/results.json    the table, best first; results.md the same as Markdown
    WORKDIR/best/           the best setting as an ordinary run (run.json + checkpoint) for experiments.evaluate

A setting whose loss becomes non-finite does not stop the sweep: it is reported as diverged.
In a process group of P processes the settings are split over them where S divides by P, each
process training S / P of them on whole batches (``train.fit``, ``data.settings_mesh``).
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import traverse_util

from jaxgest import serialize as record_lib
from jaxgest.data import pipeline as data_lib
from jaxgest.devices import distributed
from jaxgest.errors import UserError
from jaxgest.models import losses
from jaxgest.models.task import Task
from jaxgest.runs import checkpoint
from jaxgest.training import jaxpr_rewrites as transforms
from jaxgest.training import loop as train
from jaxgest.training import steps
from jaxgest.training.steps import TrainConfig, TrainState

SWEEP_RECORD = "sweep.json"


class SweepError(UserError):
    """A grid, a setting or a loss-weight name that this sweep cannot run."""


# --------------------------------------------------------------------------- settings


def _leaf_name(path) -> str:
    return ".".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def weight_values(weights: Any) -> dict[str, float]:
    """{name: value} of a weight pytree: dict keys ('l1') or NamedTuple fields ('a', 'p')."""
    # shortest decimal of the float32 the step sees: 0.05, not 0.05000000074505806
    return {_leaf_name(p): float(str(np.float32(v))) for p, v in jax.tree_util.tree_leaves_with_path(weights)}


def with_weights(weights: Any, values: dict[str, float]) -> Any:
    """A copy of ``weights`` (float32 leaves) with the named leaves set; unknown names are an error."""
    names = weight_values(weights)
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise SweepError(f"unknown loss weight(s) {unknown}; this model's weights are {sorted(names)}")
    return jax.tree_util.tree_map_with_path(
        lambda p, v: jnp.asarray(values.get(_leaf_name(p), v), jnp.float32), weights
    )


def parse_grid(specs: Sequence[str]) -> list[dict[str, float]]:
    """['a=1,5,10', 'p=1,2'] -> the cartesian product, 6 settings (first name varies slowest)."""
    axes: dict[str, list[float]] = {}
    for spec in specs:
        name, sep, values = spec.partition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            axes[name.strip()] = [float(v) for v in values.split(",") if v.strip()]
        except ValueError:
            raise SweepError(f"--grid {spec!r}: expected NAME=V1,V2,...") from None
        if not axes[name.strip()]:
            raise SweepError(f"--grid {spec!r}: no values")
    return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]


def parse_setting(spec: str, flag: str = "--setting") -> dict[str, float]:
    """'a=5,p=1' -> {'a': 5.0, 'p': 1.0}: one setting of a list-form sweep (or of ``flag``)."""
    return losses.parse_weights(spec, flag)


stack = checkpoint.stack
unstack = train.unstack


def stack_weights(task: Task, settings: Sequence[dict[str, float]]) -> Any:
    """The task's default weights with each setting's overrides, stacked along K."""
    return stack([with_weights(task.weights, s) for s in settings])


# --------------------------------------------------------------------------- steps

CONV_BATCHING = ("unroll", "vmap")


def _default_conv_batching() -> str:
    return "unroll" if jax.default_backend() == "cpu" else "vmap"


def _conv_batching(conv_batching: str | None) -> str:
    """The given convolution batching, or the backend's default; a SweepError for an unknown one."""
    conv_batching = conv_batching or _default_conv_batching()
    if conv_batching not in CONV_BATCHING:
        raise SweepError(f"conv_batching {conv_batching!r} not in {CONV_BATCHING}")
    return conv_batching


def _vmap_settings(fn: Callable, conv_batching: str | None) -> Callable:
    conv_batching = _conv_batching(conv_batching)
    return jax.vmap(transforms.unroll_convolutions(fn) if conv_batching == "unroll" else fn, in_axes=(0, None, 0))


def _split_shared(
    state: TrainState, freeze: tuple[str, ...], shared_stats: frozenset = frozenset()
) -> tuple[TrainState, dict[str, Any]]:
    """(state without the parts every setting has in common, those parts): step, key, frozen params,
    ``shared_stats``."""
    _, frozen = steps.partition(state.params, freeze)
    params = {k: v for k, v in traverse_util.flatten_dict(state.params).items() if k not in frozen}
    stats = traverse_util.flatten_dict(state.batch_stats) if state.batch_stats else {}
    rest = state.replace(
        step=None, key=None, params=params, batch_stats={k: v for k, v in stats.items() if k not in shared_stats}
    )
    return rest, {
        "step": state.step,
        "key": state.key,
        "params": frozen,
        "batch_stats": {k: stats[k] for k in shared_stats},
    }


def _frozen_stats(state: TrainState, freeze: tuple[str, ...]) -> frozenset:
    """The flat keys of the batch statistics that belong to frozen layers."""
    stats = traverse_util.flatten_dict(state.batch_stats) if state.batch_stats else {}
    return frozenset(k for k in stats if any(steps.matches(k, f) for f in freeze))


def _join_shared(rest: TrainState, shared: dict[str, Any], had_stats: bool) -> TrainState:
    stats = (
        traverse_util.unflatten_dict({**rest.batch_stats, **shared["batch_stats"]}) if had_stats else rest.batch_stats
    )
    return rest.replace(
        step=shared["step"], key=shared["key"], params=steps.merge(rest.params, shared["params"]), batch_stats=stats
    )


def make_sweep_train_step(
    task: Task, tx, freeze: tuple[str, ...] = (), conv_batching: str | None = None, augment: Callable | None = None
) -> Callable:
    """``sweep_step(state_S, batch, weights_S) -> (state_S, metrics_S)``: the generic step vmapped; batch shared.

    What every setting has in common is computed once, not K times: the step counter and the
    dropout key (so the dropout masks), the frozen parameters and, where they do not depend on a
    setting's parameters (a frozen stream: the 3D net of a staged hallucination sweep), their
    batch statistics, so that stream's forward pass runs once per batch. These parts are read
    from setting 0: the sweep starts every setting from one state, and none of them moves apart.
    ``conv_batching``: "unroll" (default on CPU, see ``unroll_convolutions``) or "vmap" (XLA's grouped convolutions).
    """
    conv_batching = _conv_batching(conv_batching)
    step = steps.make_train_step(task, tx, freeze, augment)  # augmentation: from the shared key and step

    def sweep_step(state_S: TrainState, batch, weights_S):
        k = jax.tree_util.tree_leaves(state_S.params)[0].shape[0]
        had_stats = bool(state_S.batch_stats)

        def one_step(shared_stats: frozenset) -> Callable:
            def one(rest, shared, batch, weights):
                new, metrics = step(_join_shared(rest, shared, had_stats), batch, weights)
                return (*_split_shared(new, freeze, shared_stats), metrics)

            return one

        # A frozen layer's new statistics are shared only where they do not depend on a setting's own
        # state or weights (a frozen layer whose input comes from trainable layers moves per setting):
        # found by following the dependencies through the step's jaxpr for setting 0.
        candidates = _frozen_stats(state_S, freeze)
        rest_0, shared_0 = _split_shared(unstack(state_S, 0), freeze, candidates)
        weights_0 = unstack(weights_S, 0)
        closed, out_shape = jax.make_jaxpr(one_step(candidates), return_shape=True)(rest_0, shared_0, batch, weights_0)
        per_setting = [
            jax.tree_util.tree_map(lambda _: True, rest_0),
            jax.tree_util.tree_map(lambda _: False, shared_0),
            jax.tree_util.tree_map(lambda _: False, batch),
            jax.tree_util.tree_map(lambda _: True, weights_0),
        ]
        moved = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(out_shape),
            transforms.tainted_outputs(closed.jaxpr, jax.tree_util.tree_leaves(per_setting)),
        )[1]
        shared_stats = frozenset(key for key in candidates if not moved["batch_stats"][key])

        one = one_step(shared_stats)
        one = transforms.unroll_convolutions(one) if conv_batching == "unroll" else one
        rest_S, shared_S = _split_shared(state_S, freeze, shared_stats)
        shared = jax.tree_util.tree_map(lambda x: x[0], shared_S)
        rest, shared, metrics = jax.vmap(one, in_axes=(0, None, None, 0), out_axes=(0, None, 0))(
            rest_S, shared, batch, weights_S
        )
        shared = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (k, *x.shape)), shared)
        return _join_shared(rest, shared, had_stats), metrics

    return sweep_step


def make_sweep_eval_step(task: Task, conv_batching: str | None = None) -> Callable:
    """``sweep_eval(state_S, batch, weights_S) -> {"loss_sum": (S,), "weight_sum": (S,), name: (S, B)}``."""
    return _vmap_settings(steps.make_eval_step(task), conv_batching)


def sweep_program(
    task: Task,
    tx: optax.GradientTransformation,
    freeze: tuple[str, ...],
    settings: int,
    conv_batching: str | None = None,
    augment: Callable | None = None,
) -> train.Program:
    """The loop's program for S stacked settings: the vmapped train and eval steps."""
    return train.Program(
        make_sweep_train_step(task, tx, freeze, conv_batching, augment),
        make_sweep_eval_step(task, conv_batching),
        settings,
    )


# --------------------------------------------------------------------------- results


def results_markdown(rows: list[dict[str, Any]], primary: str) -> str:
    """The results table (rows already sorted), one line per setting.

    It shows the test cross-entropy (``test_ce``), not the loss: the loss weighs its terms by the
    swept weights (and adds their regularisers), so its values do not compare across settings.
    """
    if not rows:
        return "(no settings)\n"
    names = list(rows[0]["weights"])
    heads = [primary] + [h for h in rows[0]["accuracies"] if h != primary]
    header = ["rank", "setting", *names, *[f"acc {h}" for h in heads], "test cross-entropy", "final lr"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for rank, r in enumerate(rows, 1):
        cells = [str(rank), str(r["setting"]), *[f"{r['weights'][n]:g}" for n in names]]
        cells += [f"{r['accuracies'][h]:.4f}" for h in heads]
        ce = r.get("test_ce", float("nan"))  # a results.json from before test_ce: its rows have none
        cells += [
            f"{ce:.4g}" + (" (diverged)" if r["diverged_at_step"] is not None else ""),
            f"{r['final_learning_rate']:.3g}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _sort_key(row: dict[str, Any]) -> tuple:
    """Ranked by the validation accuracy (the test split's when the run's validation is the test split)."""
    finite = row["diverged_at_step"] is None and math.isfinite(row["val_accuracy"])
    return (not finite, -row["val_accuracy"] if finite else 0.0, row["setting"])


# --------------------------------------------------------------------------- the sweep


def sweep_and_evaluate(
    task: Task,
    data_cfg: data_lib.DataConfig,
    train_cfg: TrainConfig,
    workdir: str | Path,
    settings: Sequence[dict[str, float]],
    *,
    init_params: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    progress: bool = True,
    export_best: bool = True,
    conv_batching: str | None = None,
) -> dict[str, Any]:
    """Train ``len(settings)`` weight settings of ``task`` in one vmapped program; evaluate each; rank them.

    ``settings[k]`` overrides leaves of ``task.weights`` by name. Every setting starts from the
    same initialisation and sees the same batches (``train.fit``, the loop of a single run).
    Returns the results dict also written to WORKDIR/results.json (``rows`` sorted by the
    primary validation accuracy, best first; the validation split is ``results["validation"]``).
    """
    if not settings:
        raise SweepError("a sweep needs at least one setting")
    workdir = Path(workdir)
    weights_list = [with_weights(task.weights, s) for s in settings]
    k = len(weights_list)

    def record(data: data_lib.PreparedData) -> dict[str, Any]:
        return {
            **train.run_record(task, train_cfg, data_cfg, data),
            "settings": [weight_values(w) for w in weights_list],
        }

    fitted = train.fit(
        task,
        data_cfg,
        train_cfg,
        workdir,
        lambda tx, augment: sweep_program(task, tx, train_cfg.freeze, k, conv_batching, augment),
        stack(weights_list),
        record=record,
        record_name=SWEEP_RECORD,
        init_params=init_params,
        progress=progress,
        desc=f"sweep {task.name} x{k}",
    )
    rows = []
    for i, m in enumerate(fitted.test_metrics):
        one = unstack(fitted.state, i)
        rows.append(
            {
                "setting": i,
                "weights": weight_values(weights_list[i]),
                "test_accuracy": m[f"accuracy/{task.primary}"],
                "val_accuracy": fitted.val_metrics[i][f"accuracy/{task.primary}"]
                if fitted.val_metrics
                else float("nan"),
                "accuracies": train.accuracies(m),
                "test_loss": m["loss"],
                "test_ce": m.get(
                    "ce", float("nan")
                ),  # the primary cross-entropy: unlike the loss, free of the swept weights
                "final_learning_rate": float(np.asarray(one.opt_state.hyperparams["learning_rate"])),
                "diverged_at_step": fitted.diverged[i]
                if math.isfinite(m["loss"]) or fitted.diverged[i] is not None
                else int(one.step),
                "params_sha256": checkpoint.params_sha256(one.params),
            }
        )
    rows.sort(key=_sort_key)
    results = {
        "task": task.name,
        "primary": task.primary,
        "test_split": data_cfg.test_split,
        "validation": fitted.data.validation,  # what ranks the rows
        "settings": k,
        "steps": int(np.asarray(fitted.state.step)[0]),
        "resumed_from": fitted.resumed_from,
        "train_samples_per_s": fitted.samples_per_s,  # summed over settings
        "best": rows[0],
        "rows": rows,
        **distributed.describe(),  # a process group: "processes" (nothing for one process)
        # settings split over the processes (a count that divides over them): the settings each one trained
        **({"settings_per_process": fitted.settings_per_process} if fitted.settings_per_process else {}),
    }
    if distributed.is_primary():  # a process group: every process has the same table, process 0 writes it
        (workdir / "results.json").write_text(json.dumps(record_lib.jsonable(results), indent=1))
        (workdir / "results.md").write_text(results_markdown(rows, task.primary))
    if export_best:
        best = rows[0]["setting"]
        export_setting(
            task, train_cfg, data_cfg, fitted.data, unstack(fitted.state, best), weights_list[best], workdir / "best"
        )
        results["best_workdir"] = str(workdir / "best")
    return results


def export_setting(
    task: Task,
    train_cfg: TrainConfig,
    data_cfg: data_lib.DataConfig,
    data: data_lib.PreparedData,
    state: TrainState,
    weights: Any,
    workdir: Path,
) -> None:
    """One setting as an ordinary run directory (run.json + checkpoint): experiments.evaluate can load it.

    In a process group every process calls it (the checkpoint is saved by all of them); process 0 writes run.json.
    """
    record = train.run_record(task, train_cfg, data_cfg, data, weights)
    if distributed.is_primary():
        workdir.mkdir(parents=True, exist_ok=True)
        (workdir / checkpoint.RUN_RECORD).write_text(json.dumps(record, indent=1))
    mgr = checkpoint.manager(workdir, 1)
    checkpoint.save(mgr, jax.tree_util.tree_map(jnp.asarray, state), int(state.step))
    mgr.close()


def restore_sweep(task: Task, workdir: str | Path, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
    """(stacked state of the latest or given checkpoint, sweep.json record) of a sweep directory."""
    record = checkpoint.read_run(workdir, SWEEP_RECORD)
    return checkpoint.restore_state(task, workdir, record, step, settings=len(record["settings"])), record
