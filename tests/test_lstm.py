"""The LSTM: shapes, masking (padding never changes valid outputs), the hand-written backward pass,
per-sequence and per-frame predictions, one trace per train step, the train CLI path end to end."""

import argparse
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import configs
from jaxgest import models
from jaxgest.errors import UserError
from jaxgest.models import losses, lstm
from jaxgest.runs import checkpoint
from jaxgest.training import loop as train
from jaxgest.training import steps

TINY = lstm.LSTMConfig(num_classes=3, hidden=8)


def _inputs(b=3, t=10, f=5, seed=0, lengths=(10, 6, 1)):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((b, t, f)).astype(np.float32)
    mask = (np.arange(t)[None] < np.asarray(lengths)[:, None]).astype(np.float32)
    return jnp.asarray(x), jnp.asarray(mask)


def _init(cfg=TINY, x=None, mask=None):
    """The model and its variables; ``model.apply`` jitted (eager op-by-op dispatch is slow)."""
    model = lstm.LSTM(cfg)
    variables = jax.jit(model.init)(jax.random.key(0), x, mask)
    return _Jitted(model), variables


class _Jitted:
    def __init__(self, model):
        self.apply = jax.jit(model.apply)


TWO_LAYERS = lstm.LSTMConfig(num_classes=3, hidden=8, layers=2)


@pytest.fixture(scope="module")
def two_layers():
    x, mask = _inputs()
    return _init(TWO_LAYERS, x, mask)


def _param_count(cfg, f):
    shapes = jax.eval_shape(lstm.LSTM(cfg).init, jax.random.key(0), jnp.zeros((1, 4, f)), jnp.ones((1, 4)))
    return lstm.count_params(shapes["params"])


def test_shapes_finite_and_parameter_count(two_layers):
    x, mask = _inputs()
    model, variables = two_layers
    logits = model.apply(variables, x, mask)
    assert logits.shape == (3, 10, 3) and logits.dtype == jnp.float32
    assert bool(jnp.isfinite(logits).all())
    for cfg in (TINY, TWO_LAYERS):
        f, h, k = 5, cfg.hidden, cfg.num_classes
        per_layer = [(f if l == 0 else h) * 4 * h + 4 * h + h * 4 * h for l in range(cfg.layers)]
        assert _param_count(cfg, f) == sum(per_layer) + h * k + k
    # the torch reference's shapes (F=100, hidden 128, K=9): PyTorch has one more 4H bias per layer
    assert _param_count(lstm.LSTMConfig(), 100) == 118_921 - 4 * 128


def test_forget_gate_bias_initialised_to_one(two_layers):
    bias = np.asarray(two_layers[1]["params"]["layer_0"]["input"]["bias"])
    np.testing.assert_array_equal(bias[8:16], 1.0)
    np.testing.assert_array_equal(np.delete(bias, np.s_[8:16]), 0.0)


def test_padded_frames_never_change_valid_outputs(two_layers):
    x, mask = _inputs()
    model, variables = two_layers
    ref = model.apply(variables, x, mask)
    garbage = jnp.where(mask[..., None] > 0, x, 1e3 * jax.random.normal(jax.random.key(1), x.shape))
    out = model.apply(variables, garbage, mask)
    valid = np.asarray(mask) > 0
    np.testing.assert_array_equal(np.asarray(out)[valid], np.asarray(ref)[valid])
    # a sequence alone, unpadded, gives the same valid outputs as inside the padded batch
    alone = model.apply(variables, x[1:2, :6], mask[1:2, :6])
    np.testing.assert_allclose(np.asarray(alone[0]), np.asarray(ref[1, :6]), atol=1e-6)
    # and the loss and its gradient ignore the padding too
    labels = jnp.asarray([0, 1, 2])
    loss = lambda p, xx: losses.frame_cross_entropy(model.apply({"params": p}, xx, mask), labels, mask)
    grad = jax.jit(jax.grad(loss))
    g_ref, g_pad = (grad(variables["params"], xx) for xx in (x, garbage))
    for a, b in zip(jax.tree_util.tree_leaves(g_ref), jax.tree_util.tree_leaves(g_pad)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_masked_frame_keeps_the_state(two_layers):
    x, full = _inputs(lengths=(10, 10, 10))
    model, variables = two_layers
    holes = full.at[0, 4].set(0.0).at[0, 5].set(0.0)
    out = model.apply(variables, x, holes)
    np.testing.assert_array_equal(np.asarray(out[0, 4]), np.asarray(out[0, 3]))  # a hole repeats the last output
    np.testing.assert_array_equal(np.asarray(out[0, 5]), np.asarray(out[0, 3]))
    # == the sequence with those frames removed (same batch shape: two padding frames at the end)
    skipped = x.at[0].set(jnp.concatenate([x[0, :4], x[0, 6:], x[0, :2]]))
    ref = model.apply(variables, skipped, full.at[0, 8:].set(0.0))
    np.testing.assert_allclose(np.asarray(out[0, 6:]), np.asarray(ref[0, 4:8]), atol=1e-6)


def test_custom_backward_matches_autodiff():
    rng = np.random.default_rng(0)
    t, b, h = 7, 3, 5
    w = jnp.asarray(rng.standard_normal((h, 4 * h)), jnp.float32) * 0.5
    xw = jnp.asarray(rng.standard_normal((t, b, 4 * h)), jnp.float32)
    m = jnp.asarray(rng.random((t, b)) > 0.3, jnp.float32)
    h0, c0 = (jnp.asarray(rng.standard_normal((b, h)), jnp.float32) for _ in range(2))
    weight = jnp.asarray(rng.standard_normal((t, b, h)), jnp.float32)

    def objective(fn):
        def f(w, xw, h0, c0):
            hs, h_last, c_last = fn(w, xw, h0, c0)
            return (hs * weight).sum() + (h_last**2).sum() + 3 * c_last.sum()

        return f

    reference = lambda w, xw, h0, c0: lstm._forward(lstm.split_gates(w), lstm.split_gates(xw), m, h0, c0, 1)[0]
    custom = lambda w, xw, h0, c0: lstm.recurrence(lstm.split_gates(w), lstm.split_gates(xw), m, h0, c0)
    np.testing.assert_allclose(jax.jit(reference)(w, xw, h0, c0)[0], jax.jit(custom)(w, xw, h0, c0)[0], atol=1e-6)
    g_ref = jax.jit(jax.grad(objective(reference), argnums=(0, 1, 2, 3)))(w, xw, h0, c0)
    g_new = jax.jit(jax.grad(objective(custom), argnums=(0, 1, 2, 3)))(w, xw, h0, c0)
    for a, b_ in zip(g_ref, g_new):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b_), atol=1e-5, rtol=1e-5)


def test_predictions_last_majority_and_frames():
    # hand-made per-frame logits: 2 sequences, T=5, K=3
    preds_BT = np.array([[0, 1, 1, 2, 0], [2, 2, 0, 1, 1]])
    logits = jax.nn.one_hot(preds_BT, 3) * 5.0
    mask = jnp.asarray([[1, 1, 1, 1, 0], [1, 1, 1, 0, 0]], jnp.float32)
    labels = jnp.asarray([1, 2])
    np.testing.assert_array_equal(lstm.last_frame_logits(logits, mask).argmax(-1), [2, 0])
    np.testing.assert_array_equal(lstm.majority_vote(logits, mask), [1, 2])
    correct, count = lstm.frame_correct(logits, labels, mask)
    np.testing.assert_array_equal(correct, [2, 2])
    np.testing.assert_array_equal(count, [4, 3])
    task = lstm.task(TINY, "x")
    out = task.predict_fn(logits, {"mask": mask, "label": labels})
    assert set(out) == {"last", "majority", "frame/correct", "frame/count"} and task.primary == "last"


def test_evaluate_pools_frame_accuracy_over_frames():
    """train.evaluate turns frame/correct + frame/count into one accuracy over all valid frames."""
    from jaxgest.data import reader

    rag = reader.Ragged(np.zeros((7, 1), np.float32), np.asarray([0, 4, 7]))
    preds = {"frame/correct": np.asarray([4.0, 0.0]), "frame/count": np.asarray([4.0, 3.0]), "last": np.asarray([1, 0])}

    def eval_step(state, batch, weights):
        b = batch["label"].shape[0]
        return {
            "loss_sum": 0.0,
            "weight_sum": float(batch["weight"].sum()),
            **{k: np.resize(v, b) for k, v in preds.items()},
        }

    metrics, _ = train.evaluate(eval_step, None, {"x": rag}, np.asarray([1, 1]), {}, batch_size=2, frames=4)
    assert metrics["accuracy/frame"] == pytest.approx(4 / 7)
    assert metrics["accuracy/last"] == 0.5
    assert not any(k.endswith(("/correct", "/count")) for k in metrics)


def _batch(b=4, t=12, f=6, seed=0):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(3, t + 1, b)
    return {
        "x": rng.standard_normal((b, t, f)).astype(np.float32),
        "mask": (np.arange(t)[None] < lengths[:, None]).astype(np.float32),
        "label": rng.integers(0, 3, b).astype(np.int32),
        "weight": np.ones(b, np.float32),
        "index": np.arange(b, dtype=np.int32),
    }


def test_train_step_one_trace_and_learns():
    cfg = steps.TrainConfig(batch_size=4, frames=12, optimizer="adam", learning_rate=3e-2)
    task = lstm.task(TINY, "x")
    tx = steps.make_optimizer(cfg)
    state = steps.create_state(task, steps.init_variables(task, _batch(), 0), cfg, tx)
    step = jax.jit(chex.assert_max_traces(steps.make_train_step(task, tx), n=1), donate_argnums=0)
    fixed = _batch(seed=7)
    first = None
    for _ in range(12):
        state, metrics = step(state, fixed, task.weights)
        first = float(metrics["ce"]) if first is None else first
    assert float(metrics["ce"]) < 0.7 * first
    assert 0.0 <= float(metrics["accuracy"]) <= 1.0


def _args(*switches, **kw):
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return p.parse_args([f"--{k}={v}" for k, v in kw.items()] + [f"--{s}" for s in switches])


def test_train_cli_path_end_to_end(tiny_dataset, tmp_path):
    """configs.build -> train_and_evaluate -> results with every head -> rebuilt from run.json and restored."""
    args = _args(
        "no_progress",
        model="lstm",
        data=str(tiny_dataset),
        stream="x3d",
        hidden=8,
        steps=6,
        batch_size=4,
        frames=16,
        eval_every=3,
        log_every=3,
    )
    exp = configs.build(args)
    task, data_cfg, train_cfg = exp.task, exp.data, exp.train
    assert train_cfg.optimizer == "adam" and task.config.hidden == 8 and task.config.num_classes == 3
    results = train.train_and_evaluate(task, data_cfg, train_cfg, tmp_path / "w", progress=False)
    assert set(results["accuracies"]) == {"last", "majority", "frame"}
    assert results["test_accuracy"] == results["accuracies"]["last"]
    record = checkpoint.read_run(tmp_path / "w")
    rebuilt = models.task_from_record(record)
    assert rebuilt.config == task.config and rebuilt.streams == ("x3d",)
    state = checkpoint.restore_state(rebuilt, tmp_path / "w", record)
    # the default refits below 1,000 clips: 6 steps of the 16 clips left after carving, as 9 of all 24
    assert (
        int(state.step) == results["steps"] == 9 and checkpoint.params_sha256(state.params) == results["params_sha256"]
    )
    with np.load(tmp_path / "w" / "predictions.npz") as z:
        assert z["frame/count"].sum() > 0
    json.dumps(results)


def test_lstm_config_refuses_several_streams_and_unknown_fields():
    options = {f.name: f.default for f in lstm.FLAGS}
    with pytest.raises(UserError, match="one stream"):
        lstm.build(options, num_classes=3, streams=("x2d", "x3d"))
    record = {"task": "lstm", "model_config": {"hidden": 4, "bogus": 1}, "data_config": {"streams": ["x"]}}
    with pytest.raises(UserError, match="bogus"):
        models.task_from_record(record)
