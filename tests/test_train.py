"""The training stack: golden step, no recompilation, resume == uninterrupted, NaN handling, data parallel."""

import dataclasses
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgest import serialize as record_lib
from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.devices import mesh as mesh_lib
from jaxgest.models import res_tcn
from jaxgest.runs import checkpoint
from jaxgest.training import loop as train
from jaxgest.training import steps as steps_lib

TINY = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))


def _batch(b=4, t=16, f=12, seed=0):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(5, t + 1, b)
    return {
        "x3d": rng.standard_normal((b, t, f)).astype(np.float32),
        "mask": (np.arange(t)[None] < lengths[:, None]).astype(np.float32),
        "label": rng.integers(0, 3, b).astype(np.int32),
        "weight": np.ones(b, np.float32),
        "index": np.arange(b, dtype=np.int32),
    }


def _setup(cfg=steps_lib.TrainConfig(batch_size=4, frames=16)):
    task = res_tcn.task(TINY, "x3d")
    batch = _batch()
    tx = steps_lib.make_optimizer(cfg)
    state = steps_lib.create_state(task, steps_lib.init_variables(task, batch, 0), cfg, tx)
    return task, tx, state, batch


def test_golden_train_step():
    task, tx, state, batch = _setup()
    step = jax.jit(steps_lib.make_train_step(task, tx))
    new, metrics = step(state, batch, task.weights)
    # Values of this exact configuration, seed and batch (CPU, float32).
    np.testing.assert_allclose(float(metrics["ce"]), GOLDEN["ce"], rtol=1e-4)
    np.testing.assert_allclose(float(metrics["l1"]), GOLDEN["l1"], rtol=1e-4)
    delta = sum(
        float(jnp.abs(a - b).sum())
        for a, b in zip(jax.tree_util.tree_leaves(new.params), jax.tree_util.tree_leaves(state.params))
    )
    np.testing.assert_allclose(delta, GOLDEN["param_delta"], rtol=1e-3)
    assert int(new.step) == 1
    # a second step with the same batch lowers the loss (SGD on a fixed batch)
    _, m2 = step(new, batch, task.weights)
    assert float(m2["ce"]) < float(metrics["ce"])


GOLDEN = {"ce": 1.3009302616119385, "l1": 257.0278015136719, "param_delta": 1.4192491327341412}


def test_train_step_never_recompiles():
    task, tx, state, batch = _setup()
    step = jax.jit(chex.assert_max_traces(steps_lib.make_train_step(task, tx), n=1), donate_argnums=0)
    for i in range(3):  # new batches, new loss weights and a new learning rate: one trace
        weights = {"l1": jnp.asarray(1e-4 * (i + 1), jnp.float32)}
        state, _ = step(state, _batch(seed=i), weights)
        hyper = state.opt_state.hyperparams
        hyper["learning_rate"] = jnp.asarray(0.01 / (i + 1), jnp.float32)


def test_frozen_parameters_do_not_change():
    cfg = steps_lib.TrainConfig(batch_size=4, frames=16, freeze=("stem", "unit0"))
    task, tx, state, batch = _setup(cfg)
    step = jax.jit(steps_lib.make_train_step(task, tx, cfg.freeze))
    new, _ = step(state, batch, task.weights)
    for name in ("stem", "unit0"):
        for a, b in zip(jax.tree_util.tree_leaves(state.params[name]), jax.tree_util.tree_leaves(new.params[name])):
            np.testing.assert_array_equal(a, b)
    assert not np.array_equal(state.params["unit1"]["conv"]["kernel"], new.params["unit1"]["conv"]["kernel"])
    with pytest.raises(ValueError, match="matches no parameter"):
        steps_lib.partition(state.params, ("net3d",))


def _run(dataset, workdir, steps, **kw):
    cfg = steps_lib.TrainConfig(steps=steps, batch_size=4, frames=16, eval_every=4, log_every=2, **kw)
    dc = data.DataConfig(str(dataset), ("x3d",), "train", "test")
    return train.train_and_evaluate(res_tcn.task(TINY, "x3d"), dc, cfg, workdir, progress=False)


def test_resume_equals_uninterrupted(tiny_dataset, tmp_path):
    full = _run(tiny_dataset, tmp_path / "full", 10)
    _run(tiny_dataset, tmp_path / "resumed", 6)  # stops after step 6 (checkpoint at the end)
    resumed = _run(tiny_dataset, tmp_path / "resumed", 10)
    assert resumed["resumed_from"] == 6 and resumed["steps"] == 10
    assert resumed["params_sha256"] == full["params_sha256"]
    assert resumed["test_accuracy"] == full["test_accuracy"]
    results = json.loads((tmp_path / "full" / "results.json").read_text())
    assert results["test_samples"] == len(reader.open_dataset(tiny_dataset).splits["test"])  # every test sample counted
    events = [json.loads(l)["event"] for l in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    # steps 4, 8, 10; then the final state's test and the best-validation checkpoint's
    assert events.count("eval") == 3 and events[-2:] == ["test", "test_best"]
    assert results["best_val"]["step"] in (4, 8, 10) and results["validation"]["split"] == "test"
    with pytest.raises(ValueError, match="different experiment"):
        _run(tiny_dataset, tmp_path / "full", 12, learning_rate=0.5)


def test_resume_equals_uninterrupted_with_augmentation_and_a_schedule(tiny_dataset, tmp_path):
    from jaxgest.training import augment

    ops = tuple(o for o in augment.OPS if o != "flip")  # the tiny set has no layout (flip: test_augment)
    # a step schedule (a cosine one spans `steps`, so a cosine run resumes only to the same steps: below)
    kw = dict(
        augment=augment.AugmentConfig(ops=ops),
        schedule="step",
        decay_steps=(5,),
        warmup_steps=3,
        optimizer="adamw",
        weight_decay=1e-4,
        clip_norm=1.0,
    )
    full = _run(tiny_dataset, tmp_path / "full", 10, **kw)
    _run(tiny_dataset, tmp_path / "resumed", 6, **kw)
    resumed = _run(tiny_dataset, tmp_path / "resumed", 10, **kw)
    assert resumed["resumed_from"] == 6 and resumed["params_sha256"] == full["params_sha256"]
    assert resumed["test_accuracy"] == full["test_accuracy"]
    plain = _run(tiny_dataset, tmp_path / "plain", 10, **{**kw, "augment": augment.AugmentConfig()})
    assert plain["params_sha256"] != full["params_sha256"]  # the augmentation did something
    _run(tiny_dataset, tmp_path / "cosine", 4, schedule="cosine")
    with pytest.raises(ValueError, match="different experiment"):
        _run(tiny_dataset, tmp_path / "cosine", 6, schedule="cosine")


def test_non_finite_loss_stops_and_keeps_last_good_checkpoint(tiny_dataset, tmp_path):
    _run(tiny_dataset, tmp_path / "w", 4)  # a good checkpoint at step 4
    with pytest.raises(train.NonFiniteLossError, match="(?i)last good checkpoint kept at step 4"):
        cfg = steps_lib.TrainConfig(steps=12, batch_size=4, frames=16, eval_every=4, log_every=2)
        dc = data.DataConfig(str(tiny_dataset), ("x3d",), "train", "test")
        train.train_and_evaluate(
            res_tcn.task(TINY, "x3d"), dc, cfg, tmp_path / "w", weights={"l1": jnp.asarray(jnp.nan)}, progress=False
        )
    task = res_tcn.task(TINY, "x3d")
    state = checkpoint.restore_state(task, tmp_path / "w")
    assert int(state.step) == 4
    assert all(bool(jnp.isfinite(p).all()) for p in jax.tree_util.tree_leaves(state.params))


def test_checkpoint_of_another_model_is_refused(tiny_dataset, tmp_path):
    _run(tiny_dataset, tmp_path / "w", 2)
    other = res_tcn.task(res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (32, 2))), "x3d")
    with pytest.raises(checkpoint.CheckpointMismatchError):
        checkpoint.restore_state(other, tmp_path / "w")


def test_data_parallel_matches_single_device():
    assert jax.device_count() == 4, "conftest forces 4 host devices"
    task, tx, state, batch = _setup()
    step = jax.jit(steps_lib.make_train_step(task, tx))
    single, m1 = step(state, batch, task.weights)
    mesh = mesh_lib.data_mesh()
    sharded_batch = mesh_lib.shard_batch(batch, mesh)
    assert sharded_batch["x3d"].sharding.spec == jax.sharding.PartitionSpec("data")
    multi, m4 = step(mesh_lib.replicate(state, mesh), sharded_batch, mesh_lib.replicate(task.weights, mesh))
    np.testing.assert_allclose(float(m1["loss"]), float(m4["loss"]), rtol=1e-5)
    for a, b in zip(jax.tree_util.tree_leaves(single.params), jax.tree_util.tree_leaves(multi.params)):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_resume_check_fills_fields_an_older_run_json_lacks(tmp_path):
    dc = data.DataConfig("/data/x", ("x3d",), "train", "test")
    record = {
        "task": "restcn",
        "train_config": {"steps": 10},
        "data_config": record_lib.jsonable(dc),
        "normalizers": {},
    }
    old = json.loads(json.dumps(record))
    del old["data_config"]["align_3d"]  # written before the field existed
    path = tmp_path / "run.json"
    path.write_text(json.dumps(old))
    train.check_resume_record(path, record)  # same experiment: no error
    other = {**record, "data_config": record_lib.jsonable(dataclasses.replace(dc, align_3d=True))}
    with pytest.raises(ValueError, match="data_config"):
        train.check_resume_record(path, other)
