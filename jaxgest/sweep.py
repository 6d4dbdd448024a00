"""Vmapped loss-weight sweeps: K settings trained in ONE compiled program.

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
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from jaxgest import data as data_lib
from jaxgest import train
from jaxgest.train import DataConfig, Task, TrainConfig, TrainState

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
        raise ValueError(f"unknown loss weight(s) {unknown}; this model's weights are {sorted(names)}")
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
            raise ValueError(f"--grid {spec!r}: expected NAME=V1,V2,...") from None
        if not axes[name.strip()]:
            raise ValueError(f"--grid {spec!r}: no values")
    return [dict(zip(axes, combo)) for combo in itertools.product(*axes.values())]


def parse_setting(spec: str, flag: str = "--setting") -> dict[str, float]:
    """'a=5,p=1' -> {'a': 5.0, 'p': 1.0}: one setting of a list-form sweep (or of ``flag``)."""
    out = {}
    for item in filter(None, (s.strip() for s in spec.split(","))):
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name.strip()] = float(value)
        except ValueError:
            raise ValueError(f"{flag} {spec!r}: expected NAME=V[,NAME=V...], got {item!r}") from None
    return out


def stack(trees: Sequence[Any]) -> Any:
    """K pytrees of the same structure -> one pytree with a leading K axis (stacked on the host: no per-shape compiles)."""
    return jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in jax.device_get(xs)])), *trees)


def unstack(tree: Any, k: int) -> Any:
    """Setting ``k`` of a stacked pytree."""
    return jax.tree_util.tree_map(lambda x: x[k], tree)


def stack_weights(task: Task, settings: Sequence[dict[str, float]]) -> Any:
    """The task's default weights with each setting's overrides, stacked along K."""
    return stack([with_weights(task.weights, s) for s in settings])


# --------------------------------------------------------------------------- steps

CONV_BATCHING = ("unroll", "vmap")


def _unrolled_conv(params: dict[str, Any]) -> Callable:
    """conv_general_dilated whose vmap over (inputs, kernels) is K plain convolutions, not one grouped one."""
    from jax.custom_batching import custom_vmap

    plain = lambda lhs, rhs: jax.lax.conv_general_dilated_p.bind(lhs, rhs, **params)
    conv = custom_vmap(plain)

    @conv.def_vmap
    def rule(axis_size, in_batched, lhs, rhs):
        lhs_b, rhs_b = in_batched
        if lhs_b and rhs_b:
            return jnp.stack([plain(lhs[i], rhs[i]) for i in range(axis_size)]), True
        # one side shared (e.g. the first layer reads the shared batch): XLA's rule folds K into N or O, which is fast
        return jax.vmap(plain, in_axes=(0 if lhs_b else None, 0 if rhs_b else None))(lhs, rhs), True

    return conv


def _eval_unrolling_convs(jaxpr, consts, *args) -> list[Any]:
    """Evaluate a jaxpr, binding every convolution (also inside nested jits) through ``_unrolled_conv``."""
    from jax.extend import core

    env: dict[Any, Any] = {}
    read = lambda v: v.val if isinstance(v, core.Literal) else env[v]
    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        if eqn.primitive is jax.lax.conv_general_dilated_p:
            outvals = [_unrolled_conv(eqn.params)(*invals)]
        elif eqn.primitive.name in ("jit", "pjit"):
            inner = eqn.params["jaxpr"]
            outvals = _eval_unrolling_convs(inner.jaxpr, inner.consts, *invals)
        else:  # other higher-order primitives (scan, cond, custom_jvp) keep XLA's batching for what they hold
            with eqn.ctx.manager:
                outvals = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(eqn.params))
            outvals = outvals if eqn.primitive.multiple_results else [outvals]
        env.update(zip(eqn.outvars, outvals))
    return [read(v) for v in jaxpr.outvars]


def unroll_convolutions(fn: Callable) -> Callable:
    """``fn`` with the same values, whose convolutions a surrounding ``jax.vmap`` batches as K plain ones.

    Vmapping a convolution over inputs *and* kernels gives one grouped convolution
    (feature_group_count=K), which XLA:CPU runs 1.4-3x slower than K separate convolutions
    (measured on the Res-TCN's layer shapes, forward and both gradients). The gradient is taken
    inside ``fn`` (the train step), so the traced program already holds every backward
    convolution and this rewrite covers them too.
    """

    def wrapped(*args):
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        out = _eval_unrolling_convs(closed.jaxpr, closed.consts, *jax.tree_util.tree_leaves(args))
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped


def _default_conv_batching() -> str:
    return "unroll" if jax.default_backend() == "cpu" else "vmap"


def _conv_batching(conv_batching: str | None) -> str:
    """The given convolution batching, or the backend's default; a ValueError for an unknown one."""
    conv_batching = conv_batching or _default_conv_batching()
    if conv_batching not in CONV_BATCHING:
        raise ValueError(f"conv_batching {conv_batching!r} not in {CONV_BATCHING}")
    return conv_batching


def _vmap_settings(fn: Callable, conv_batching: str | None) -> Callable:
    conv_batching = _conv_batching(conv_batching)
    return jax.vmap(unroll_convolutions(fn) if conv_batching == "unroll" else fn, in_axes=(0, None, 0))


def _split_shared(state: TrainState, freeze: tuple[str, ...], shared_stats: frozenset = frozenset()) -> tuple[TrainState, dict[str, Any]]:
    """(state without the parts every setting has in common, those parts): step, key, frozen params, ``shared_stats``."""
    from flax import traverse_util

    _, frozen = train.partition(state.params, freeze)
    params = {k: v for k, v in traverse_util.flatten_dict(state.params).items() if k not in frozen}
    stats = traverse_util.flatten_dict(state.batch_stats) if state.batch_stats else {}
    rest = state.replace(step=None, key=None, params=params, batch_stats={k: v for k, v in stats.items() if k not in shared_stats})
    return rest, {"step": state.step, "key": state.key, "params": frozen, "batch_stats": {k: stats[k] for k in shared_stats}}


def _frozen_stats(state: TrainState, freeze: tuple[str, ...]) -> frozenset:
    """The flat keys of the batch statistics that belong to frozen layers."""
    from flax import traverse_util

    stats = traverse_util.flatten_dict(state.batch_stats) if state.batch_stats else {}
    return frozenset(k for k in stats if any(train._matches(k, f) for f in freeze))


def _tainted_outputs(jaxpr, tainted_in: Sequence[bool]) -> list[bool]:
    """Which outputs of ``jaxpr`` depend on the inputs flagged in ``tainted_in`` (nested jits followed exactly;
    any other primitive conservatively makes all its outputs depend on each of its inputs)."""
    from jax.extend import core

    hit = lambda v: not isinstance(v, core.Literal) and v in tainted
    tainted = {v for v, t in zip(jaxpr.invars, tainted_in) if t}
    for eqn in jaxpr.eqns:
        ins = [hit(v) for v in eqn.invars]
        if not any(ins):
            continue
        if eqn.primitive.name in ("jit", "pjit"):
            outs = _tainted_outputs(eqn.params["jaxpr"].jaxpr, ins)
        else:
            outs = [True] * len(eqn.outvars)
        tainted.update(v for v, t in zip(eqn.outvars, outs) if t)
    return [hit(v) for v in jaxpr.outvars]


def _join_shared(rest: TrainState, shared: dict[str, Any], had_stats: bool) -> TrainState:
    from flax import traverse_util

    stats = traverse_util.unflatten_dict({**rest.batch_stats, **shared["batch_stats"]}) if had_stats else rest.batch_stats
    return rest.replace(step=shared["step"], key=shared["key"], params=train.merge(rest.params, shared["params"]), batch_stats=stats)


def make_sweep_train_step(task: Task, tx, freeze: tuple[str, ...] = (), conv_batching: str | None = None) -> Callable:
    """``sweep_step(state_K, batch, weights_K) -> (state_K, metrics_K)``: the generic step vmapped; batch shared.

    What every setting has in common is computed once, not K times: the step counter and the
    dropout key (so the dropout masks), the frozen parameters and, where they do not depend on a
    setting's parameters (a frozen stream: the 3D net of a staged hallucination sweep), their
    batch statistics, so that stream's forward pass runs once per batch. These parts are read
    from setting 0: the sweep starts every setting from one state, and none of them moves apart.
    ``conv_batching``: "unroll" (default on CPU, see ``unroll_convolutions``) or "vmap" (XLA's grouped convolutions).
    """
    conv_batching = _conv_batching(conv_batching)
    step = train.make_train_step(task, tx, freeze)

    def sweep_step(state_K: TrainState, batch, weights_K):
        k = jax.tree_util.tree_leaves(state_K.params)[0].shape[0]
        had_stats = bool(state_K.batch_stats)

        def one_step(shared_stats: frozenset) -> Callable:
            def one(rest, shared, batch, weights):
                new, metrics = step(_join_shared(rest, shared, had_stats), batch, weights)
                return (*_split_shared(new, freeze, shared_stats), metrics)

            return one

        # A frozen layer's new statistics are shared only where they do not depend on a setting's own
        # state or weights (a frozen layer whose input comes from trainable layers moves per setting):
        # found by following the dependencies through the step's jaxpr for setting 0.
        candidates = _frozen_stats(state_K, freeze)
        rest_0, shared_0 = _split_shared(unstack(state_K, 0), freeze, candidates)
        weights_0 = unstack(weights_K, 0)
        closed, out_shape = jax.make_jaxpr(one_step(candidates), return_shape=True)(rest_0, shared_0, batch, weights_0)
        per_setting = [jax.tree_util.tree_map(lambda _: True, rest_0), jax.tree_util.tree_map(lambda _: False, shared_0),
                       jax.tree_util.tree_map(lambda _: False, batch), jax.tree_util.tree_map(lambda _: True, weights_0)]
        moved = jax.tree_util.tree_unflatten(
            jax.tree_util.tree_structure(out_shape), _tainted_outputs(closed.jaxpr, jax.tree_util.tree_leaves(per_setting))
        )[1]
        shared_stats = frozenset(key for key in candidates if not moved["batch_stats"][key])

        one = one_step(shared_stats)
        one = unroll_convolutions(one) if conv_batching == "unroll" else one
        rest_K, shared_K = _split_shared(state_K, freeze, shared_stats)
        shared = jax.tree_util.tree_map(lambda x: x[0], shared_K)
        rest, shared, metrics = jax.vmap(one, in_axes=(0, None, None, 0), out_axes=(0, None, 0))(rest_K, shared, batch, weights_K)
        shared = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (k, *x.shape)), shared)
        return _join_shared(rest, shared, had_stats), metrics

    return sweep_step


def make_sweep_eval_step(task: Task, conv_batching: str | None = None) -> Callable:
    """``sweep_eval(state_K, batch, weights_K) -> {"loss_sum": (K,), "weight_sum": (K,), name: (K, B)}``."""
    return _vmap_settings(train.make_eval_step(task), conv_batching)


def evaluate_sweep(
    eval_step: Callable,
    state: TrainState,
    streams: dict[str, data_lib.Ragged],
    labels: np.ndarray,
    weights: Any,
    *,
    batch_size: int,
    frames: int,
    mesh: jax.sharding.Mesh | None = None,
) -> tuple[list[dict[str, float]], dict[str, np.ndarray]]:
    """Per setting: loss and accuracy of every head over every sample. Returns (metrics_K, {name: (K, N)})."""
    loss_sum, weight_sum, preds = None, 0.0, {}
    for batch in data_lib.eval_batches(streams, labels, batch_size=batch_size, frames=frames):
        out = jax.device_get(eval_step(state, train.shard_batch(batch, mesh), weights))
        valid = batch["weight"] > 0
        ls = np.asarray(out.pop("loss_sum"), np.float64)
        loss_sum = ls if loss_sum is None else loss_sum + ls
        weight_sum += float(np.asarray(out.pop("weight_sum"))[0])
        for name, v in out.items():
            preds.setdefault(name, []).append(np.asarray(v)[:, valid])
    preds = {name: np.concatenate(v, axis=1) for name, v in preds.items()}
    k = len(loss_sum) if loss_sum is not None else 0
    metrics = []
    for i in range(k):
        m = {"loss": float(loss_sum[i]) / max(weight_sum, 1.0), "samples": int(weight_sum)}
        for name, p in preds.items():
            m[f"accuracy/{name}"] = float((p[i] == labels).mean()) if len(labels) else 0.0
        metrics.append(m)
    return metrics, preds


def plateau_update_sweep(plateau: train.Plateau, opt_state: Any, val_loss_K: np.ndarray, cfg: TrainConfig, lr0: float):
    """``train.plateau_update`` for every setting at once (host side): each setting its own lr."""
    val = np.asarray(val_loss_K, np.float64)
    best = np.asarray(plateau.best, np.float32).astype(np.float64)
    bad = np.asarray(plateau.bad_evals, np.int64)
    scale = np.asarray(plateau.scale, np.float32).astype(np.float64)
    improved = val < best
    best = np.minimum(val, best)
    bad = np.where(improved, 0, bad + 1)
    reduce = bad >= cfg.plateau_patience
    scale = np.where(reduce, np.maximum(scale * cfg.plateau_factor, cfg.min_learning_rate / lr0), scale)
    bad = np.where(reduce, 0, bad)
    lr_dtype = np.asarray(opt_state.hyperparams["learning_rate"]).dtype
    opt_state.hyperparams["learning_rate"] = jnp.asarray((lr0 * scale).astype(lr_dtype))
    new = train.Plateau(jnp.asarray(best, jnp.float32), jnp.asarray(bad, jnp.int32), jnp.asarray(scale, jnp.float32))
    return new, opt_state


# --------------------------------------------------------------------------- results


def results_markdown(rows: list[dict[str, Any]], primary: str) -> str:
    """The results table (rows already sorted), one line per setting."""
    if not rows:
        return "(no settings)\n"
    names = list(rows[0]["weights"])
    heads = [primary] + [h for h in rows[0]["accuracies"] if h != primary]
    header = ["rank", "setting", *names, *[f"acc {h}" for h in heads], "test loss", "final lr"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for rank, r in enumerate(rows, 1):
        cells = [str(rank), str(r["setting"]), *[f"{r['weights'][n]:g}" for n in names]]
        cells += [f"{r['accuracies'][h]:.4f}" for h in heads]
        cells += [f"{r['test_loss']:.4g}" + (" (diverged)" if r["diverged_at_step"] is not None else ""), f"{r['final_learning_rate']:.3g}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _sort_key(row: dict[str, Any]) -> tuple:
    finite = row["diverged_at_step"] is None and math.isfinite(row["test_accuracy"])
    return (not finite, -row["test_accuracy"] if finite else 0.0, row["setting"])


# --------------------------------------------------------------------------- the loop


def _save_checkpoint(mgr, state: TrainState, step: int) -> None:
    """train.save_checkpoint for a stacked state (its step is a (K,) array)."""
    import orbax.checkpoint as ocp

    mgr.save(step, args=ocp.args.StandardSave(jax.device_get(state)), force=True)
    mgr.wait_until_finished()


def _sweep_record(task: Task, train_cfg: TrainConfig, data_cfg: DataConfig, data: train.PreparedData, weights: list[Any]) -> dict:
    record = train._run_record(task, train_cfg, data_cfg, data)
    record["settings"] = [weight_values(w) for w in weights]
    return record


def sweep_and_evaluate(
    task: Task,
    data_cfg: DataConfig,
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

    ``settings[k]`` overrides leaves of ``task.weights`` by name. Returns the results dict also
    written to WORKDIR/results.json (``rows`` sorted by the primary test accuracy, best first).
    """
    from tqdm.auto import tqdm

    if not settings:
        raise ValueError("a sweep needs at least one setting")
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    weights_list = [with_weights(task.weights, s) for s in settings]
    k = len(weights_list)
    record_path = workdir / "sweep.json"
    old_norm = train.normalizers_of(json.loads(record_path.read_text())) if record_path.exists() else None
    data = train.prepare_data(data_cfg, old_norm)
    record = _sweep_record(task, train_cfg, data_cfg, data, weights_list)
    if record_path.exists():
        train._check_resume_record(record_path, record)
    record_path.write_text(json.dumps(record, indent=1))

    # ---- state: one initialisation, copied K times; or resume the stacked state
    frames, bs = train_cfg.frames, train_cfg.batch_size
    eval_bs = train_cfg.eval_batch_size or bs
    mesh = train.data_mesh() if train_cfg.data_parallel else None
    if mesh is not None and (bs % mesh.size or eval_bs % mesh.size):
        raise ValueError(f"batch sizes {bs}/{eval_bs} must divide over {mesh.size} devices")
    example = data_lib.make_batch(data.train, data.train_labels, np.arange(1), frames)
    variables = train.init_variables(task, example, train_cfg.seed)
    if init_params is not None:
        variables = init_params(variables)
    tx = train.make_optimizer(train_cfg)
    state = stack([train.create_state(task, variables, train_cfg, tx)] * k)
    mgr = train._checkpoint_manager(workdir, train_cfg.keep_checkpoints)
    resumed_from = mgr.latest_step()
    if resumed_from is not None:
        state = train.restore_checkpoint(mgr, state)
    state = train.replicate(state, mesh)
    weights = train.replicate(stack(weights_list), mesh)
    sweep_step = jax.jit(make_sweep_train_step(task, tx, train_cfg.freeze, conv_batching), donate_argnums=0)
    eval_step = jax.jit(make_sweep_eval_step(task, conv_batching))
    log = train.MetricsLog(workdir / "metrics.jsonl")
    start = int(np.asarray(state.step)[0])
    diverged: list[int | None] = [None] * k

    def run_eval(state: TrainState, step: int) -> TrainState:
        val, _ = evaluate_sweep(eval_step, state, data.val, data.val_labels, weights, batch_size=eval_bs, frames=frames, mesh=mesh)
        val_loss = np.asarray([m["loss"] for m in val])
        plateau, opt_state = plateau_update_sweep(
            jax.device_get(state.plateau), jax.device_get(state.opt_state), val_loss, train_cfg, train_cfg.learning_rate
        )
        state = state.replace(plateau=train.replicate(plateau, mesh), opt_state=train.replicate(jax.tree_util.tree_map(jnp.asarray, opt_state), mesh))
        split = data_cfg.val_split or data_cfg.test_split
        for i, m in enumerate(val):
            if not math.isfinite(m["loss"]) and diverged[i] is None:
                diverged[i] = step
            log.write({"event": "eval", "step": step, "setting": i, "split": split, **m,
                       "learning_rate": train_cfg.learning_rate * float(np.asarray(plateau.scale)[i])})
        _save_checkpoint(mgr, state, step)
        return state

    def log_train(step: int, metrics: dict[str, Any]) -> None:
        values = {name: np.asarray(v, np.float64) for name, v in jax.device_get(metrics).items()}
        for i in range(k):
            if not math.isfinite(values["loss"][i]) and diverged[i] is None:
                diverged[i] = step
            log.write({"event": "train", "step": step, "setting": i, **{name: float(v[i]) for name, v in values.items()}})
        bar.set_postfix({"best loss": f"{np.nanmin(values['loss']):.4g}", "diverged": sum(d is not None for d in diverged)}, refresh=False)

    # ---- training: every setting steps together on the same batch
    batches = data_lib.Prefetch(
        data_lib.train_batches(data.train, data.train_labels, batch_size=bs, frames=frames, seed=train_cfg.seed,
                               start_step=start, num_steps=max(0, train_cfg.steps - start), crop=train_cfg.crop)
    )
    bar = tqdm(total=train_cfg.steps, initial=start, desc=f"sweep {task.name} x{k}", unit="step", disable=not progress, dynamic_ncols=True)
    pending = None
    timed_since, timed_steps = None, 0
    try:
        for step in range(start, train_cfg.steps):
            state, metrics = sweep_step(state, train.shard_batch(next(batches), mesh), weights)
            if step == start + 1:  # the first step compiles
                jax.block_until_ready(metrics["loss"])
                timed_since, timed_steps = time.perf_counter(), 0
            timed_steps += 1
            done = step + 1
            if done % train_cfg.log_every == 0 or done == train_cfg.steps:
                if pending is not None:
                    log_train(*pending)
                pending = (done, metrics)
            if done % train_cfg.eval_every == 0 or done == train_cfg.steps:
                if pending is not None:
                    log_train(*pending)
                    pending = None
                state = run_eval(state, done)
            bar.update(1)
        if pending is not None:
            log_train(*pending)
        jax.block_until_ready(state)
    finally:
        bar.close()
        batches.close()
    elapsed = time.perf_counter() - timed_since if timed_since else float("nan")
    samples_per_s = (timed_steps - 1) * bs * k / elapsed if timed_since and timed_steps > 1 else None  # JSON null, as in train.py

    # ---- final evaluation of every setting on every test sample; the table
    test, preds = evaluate_sweep(eval_step, state, data.test, data.test_labels, weights, batch_size=eval_bs, frames=frames, mesh=mesh)
    host_state = jax.device_get(state)
    rows = []
    for i, m in enumerate(test):
        one = unstack(host_state, i)
        rows.append({
            "setting": i,
            "weights": weight_values(weights_list[i]),
            "test_accuracy": m[f"accuracy/{task.primary}"],
            "accuracies": {name.split("/", 1)[1]: v for name, v in m.items() if name.startswith("accuracy/")},
            "test_loss": m["loss"],
            "final_learning_rate": float(np.asarray(one.opt_state.hyperparams["learning_rate"])),
            "diverged_at_step": diverged[i] if math.isfinite(m["loss"]) or diverged[i] is not None else int(one.step),
            "params_sha256": train.params_sha256(one.params),
        })
        log.write({"event": "test", "step": int(one.step), "setting": i, **m})
    rows.sort(key=_sort_key)
    results = {
        "task": task.name,
        "primary": task.primary,
        "test_split": data_cfg.test_split,
        "settings": k,
        "steps": int(np.asarray(host_state.step)[0]),
        "resumed_from": resumed_from,
        "train_samples_per_s": samples_per_s,  # summed over settings
        "best": rows[0],
        "rows": rows,
    }
    np.savez(workdir / "predictions.npz", ids=data.test_ids, labels=data.test_labels, **preds)
    (workdir / "results.json").write_text(json.dumps(train._jsonable(results), indent=1))
    (workdir / "results.md").write_text(results_markdown(rows, task.primary))
    mgr.close()
    if export_best:
        best = rows[0]["setting"]
        export_setting(task, train_cfg, data_cfg, data, unstack(host_state, best), weights_list[best], workdir / "best")
        results["best_workdir"] = str(workdir / "best")
    return results


def export_setting(task: Task, train_cfg: TrainConfig, data_cfg: DataConfig, data: train.PreparedData,
                   state: TrainState, weights: Any, workdir: Path) -> None:
    """One setting as an ordinary run directory (run.json + checkpoint): experiments.evaluate can load it."""
    workdir.mkdir(parents=True, exist_ok=True)
    record = train._run_record(dataclasses.replace(task, weights=weights), train_cfg, data_cfg, data)
    (workdir / "run.json").write_text(json.dumps(record, indent=1))
    mgr = train._checkpoint_manager(workdir, 1)
    train.save_checkpoint(mgr, jax.tree_util.tree_map(jnp.asarray, state))
    mgr.close()


def restore_sweep(task: Task, workdir: str | Path, step: int | None = None) -> tuple[TrainState, dict[str, Any]]:
    """(stacked state of the latest or given checkpoint, sweep.json record) of a sweep directory."""
    workdir = Path(workdir)
    path = workdir / "sweep.json"
    if not path.exists():
        raise FileNotFoundError(f"{path}: not a sweep directory (no sweep.json)")
    record = json.loads(path.read_text())
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    cfg = TrainConfig(**{n: tuple(v) if isinstance(v, list) else v for n, v in record["train_config"].items() if n in fields})
    example = {s: np.zeros((1, cfg.frames, len(record["normalizers"][s]["mean"])), np.float32) for s in task.streams}
    example["mask"] = np.ones((1, cfg.frames), np.float32)
    one = train.create_state(task, train.init_variables(task, example, cfg.seed), cfg, train.make_optimizer(cfg))
    mgr = train._checkpoint_manager(workdir, cfg.keep_checkpoints)
    try:
        if mgr.latest_step() is None:
            raise FileNotFoundError(f"{workdir / 'checkpoints'}: no checkpoint")
        return train.restore_checkpoint(mgr, stack([one] * len(record["settings"])), step), record
    finally:
        mgr.close()
