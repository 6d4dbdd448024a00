"""Modality hallucination: the six-term loss by hand, masking, frozen streams, staged init, 2D-only inference."""

import argparse
import json

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import configs
from jaxgest import models
from jaxgest.data import pipeline as data
from jaxgest.models import base, losses, res_tcn
from jaxgest.models import hallucination as hal_lib
from jaxgest.runs import checkpoint
from jaxgest.training import loop as train
from jaxgest.training import steps, sweep

SMALL = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))
CFG = hal_lib.HallucinationConfig(net2d=SMALL, net3d=SMALL)


def _sigmoid(x):
    return 1 / (1 + np.exp(-x))


def _ce(logits, label):
    z = logits - logits.max()
    return float(np.log(np.exp(z).sum()) - z[label])


# --------------------------------------------------------------------------- the loss by hand


def test_hallucination_loss_by_hand():
    rng = np.random.default_rng(0)
    a_hal, a_3d = rng.normal(size=(2, 3, 2)), rng.normal(size=(2, 3, 2))
    mask = np.array([[1, 1, 0], [1, 0, 0]], np.float32)
    sq = ((_sigmoid(a_hal) - _sigmoid(a_3d)) ** 2).sum(-1)  # (B, T) squared norm over channels
    by_frame = np.mean([sq[0, :2].mean(), sq[1, :1].mean()])
    by_sum = np.mean([sq[0, :2].sum(), sq[1, :1].sum()])
    np.testing.assert_allclose(losses.hallucination_loss(a_hal, a_3d, mask, "frame_mean"), by_frame, rtol=1e-6)
    np.testing.assert_allclose(losses.hallucination_loss(a_hal, a_3d, mask, "sum"), by_sum, rtol=1e-6)
    # channel_mean (the default): per element x 256, so the size does not grow with the layer's width (here C = 2)
    per_channel = by_frame / 2 * losses.REFERENCE_CHANNELS
    np.testing.assert_allclose(losses.hallucination_loss(a_hal, a_3d, mask), per_channel, rtol=1e-6)
    wide = np.repeat(a_hal, 3, -1), np.repeat(a_3d, 3, -1)
    np.testing.assert_allclose(losses.hallucination_loss(*wide, mask, "channel_mean"), per_channel, rtol=1e-6)
    # on a 256-channel layer (Res-TCN's pre-pool) it is frame_mean: the weight a keeps its meaning
    h256, t256 = rng.normal(size=(2, 3, 256)), rng.normal(size=(2, 3, 256))
    np.testing.assert_allclose(
        losses.hallucination_loss(h256, t256, mask, "channel_mean"),
        losses.hallucination_loss(h256, t256, mask, "frame_mean"),
        rtol=1e-6,
    )
    # padded frames and an all-padding sample (evaluation padding) do not count
    garbage = np.where(mask[..., None] > 0, a_hal, 100.0)
    np.testing.assert_allclose(losses.hallucination_loss(garbage, a_3d, mask, "frame_mean"), by_frame, rtol=1e-6)
    a3, h3, m3 = (np.concatenate([v, v[:1]]) for v in (a_hal, a_3d, mask))
    m3[2] = 0
    np.testing.assert_allclose(losses.hallucination_loss(a3, h3, m3, "frame_mean"), by_frame, rtol=1e-6)
    with pytest.raises(ValueError, match="reduction"):
        losses.hallucination_loss(a_hal, a_3d, mask, "mean")


def test_six_term_loss_by_hand():
    rng = np.random.default_rng(1)
    l2, lh, l3 = (rng.normal(size=(2, 4)).astype(np.float32) for _ in range(3))
    a_hal, a_3d = rng.normal(size=(2, 3, 5)), rng.normal(size=(2, 3, 5))
    mask, labels, weight = np.ones((2, 3)), np.array([1, 3]), np.array([1.0, 1.0])
    w = losses.LossWeights(a=0.5, b=2.0, g=3.0, d=4.0, p=5.0, e=6.0)
    total, terms = losses.six_term_loss(l2, lh, l3, a_hal, a_3d, mask, labels, weight, w)
    ce = lambda logits: np.mean([_ce(logits[i], labels[i]) for i in range(2)])
    want = {
        "hal": ((_sigmoid(a_hal) - _sigmoid(a_3d)) ** 2).mean(-1).mean() * losses.REFERENCE_CHANNELS,  # channel_mean
        "ce_2d": ce(l2),
        "ce_hal": ce(lh),
        "ce_3d": ce(l3),
        "ce_hal_2d": ce((lh + l2) / 2),
        "ce_2d_3d": ce((l2 + l3) / 2),
    }
    for name, value in want.items():
        np.testing.assert_allclose(terms[name], value, rtol=1e-5, err_msg=name)
    manual = (
        0.5 * want["hal"]
        + 2 * want["ce_2d"]
        + 3 * want["ce_hal"]
        + 4 * want["ce_3d"]
        + 5 * want["ce_hal_2d"]
        + 6 * want["ce_2d_3d"]
    )
    np.testing.assert_allclose(total, manual, rtol=1e-5)
    # a weight-0 sample does not count; weights may come as a dict or as run.json's list
    t_dict, _ = losses.six_term_loss(l2, lh, l3, a_hal, a_3d, mask, labels, weight, w._asdict())
    t_list, _ = losses.six_term_loss(l2, lh, l3, a_hal, a_3d, mask, labels, weight, list(w))
    assert float(t_dict) == float(t_list) == float(total)
    assert losses.LossWeights() == (1.0, 1.0, 1.0, 1.0, 2.0, 2.0)  # a=1: docs/HALLUCINATION.md, the balance
    with pytest.raises(ValueError, match="unknown loss weights"):
        losses.as_loss_weights({"z": 1.0})


# --------------------------------------------------------------------------- the model


@pytest.fixture(scope="module")
def model_vars():
    model = hal_lib.Hallucination(CFG)
    x2 = jax.random.normal(jax.random.key(1), (3, 16, 8))
    x3 = jax.random.normal(jax.random.key(2), (3, 16, 12))
    return model, model.init(jax.random.key(0), x2, x3, jnp.ones((3, 16))), x2, x3


def test_three_streams_and_layers(model_vars):
    model, v, x2, x3 = model_vars
    assert set(v["params"]) == {"net2d", "hal", "net3d"} and set(v["batch_stats"]) == {"net2d", "hal", "net3d"}
    assert v["params"]["net3d"]["stem"]["kernel"].shape == (8, 12, 8) and v["params"]["hal"]["stem"][
        "kernel"
    ].shape == (8, 8, 8)
    out = model.apply(v, x2, x3, jnp.ones((3, 16)))
    assert out.logits_2d_BK.shape == out.logits_hal_BK.shape == out.logits_3d_BK.shape == (3, 3)
    assert out.act_hal_BTC.shape == out.act_3d_BTC.shape == (3, 8, 16) and out.act_mask_BT.shape == (
        3,
        8,
    )  # pre-pool, T/2
    unit0 = hal_lib.Hallucination(hal_lib.HallucinationConfig(net2d=SMALL, net3d=SMALL, hal_layer="unit0"))
    assert unit0.apply(v, x2, x3, jnp.ones((3, 16))).act_hal_BTC.shape == (3, 16, 8)
    with pytest.raises(ValueError, match="hal_layer"):
        hal_lib.HallucinationConfig(net2d=SMALL, net3d=SMALL, hal_layer="unit5")
    with pytest.raises(ValueError, match="channels"):  # the two streams' activations must be comparable
        hal_lib.HallucinationConfig(
            net2d=SMALL, net3d=res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (32, 2)))
        )


def test_padded_frames_do_not_change_the_loss(model_vars):
    model, v, x2, x3 = model_vars
    task = hal_lib.task(CFG)
    mask = (jnp.arange(16)[None] < jnp.array([[16], [9], [5]])).astype(jnp.float32)
    batch = {"x2d": x2, "x3d": x3, "mask": mask, "label": jnp.array([0, 1, 2]), "weight": jnp.ones(3)}
    loss = lambda b: task.loss_fn(model.apply(v, b["x2d"], b["x3d"], b["mask"]), b, v["params"], task.weights)
    ref, ref_terms = loss(batch)
    junk = {**batch, "x2d": jnp.where(mask[..., None] > 0, x2, 50.0), "x3d": jnp.where(mask[..., None] > 0, x3, -50.0)}
    got, got_terms = loss(junk)
    np.testing.assert_allclose(got, ref, rtol=1e-5)
    assert set(ref_terms) >= {"hal", "ce_2d", "ce_hal", "ce_3d", "ce_hal_2d", "ce_2d_3d", "accuracy", "accuracy_net3d"}


def test_2d_only_inference_and_export(model_vars):
    model, v, x2, x3 = model_vars
    mask = jnp.ones((3, 16))
    out = model.apply(v, x2, x3, mask)
    want = jax.nn.softmax((out.logits_2d_BK + out.logits_hal_BK) / 2, -1)
    predict = hal_lib.predictor_2d(CFG, v)
    np.testing.assert_allclose(predict(x2, mask), want, rtol=1e-5, atol=1e-6)
    assert set(hal_lib.variables_2d(v)["params"]) == {"net2d", "hal"}  # no 3D weights in the predictor
    exported = hal_lib.export_2d(CFG, v, features=8)
    assert len(exported.in_avals) == 2 and exported.in_avals[0].shape[-1] == 8  # x2d and mask only
    np.testing.assert_allclose(exported.call(x2, mask), want, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        exported.call(x2[:1], mask[:1]), want[:1], rtol=1e-5, atol=1e-6
    )  # batch size is symbolic
    fixed = hal_lib.export_2d(CFG, v, features=8, frames=16)
    np.testing.assert_allclose(fixed.call(x2, mask), want, rtol=1e-5, atol=1e-6)
    pytest.importorskip("flatbuffers")
    loaded = jax.export.deserialize(exported.serialize())
    np.testing.assert_allclose(loaded.call(x2, mask), want, rtol=1e-5, atol=1e-6)


def _batch(rng, b=4, t=16):
    return {
        "x2d": jnp.asarray(rng.normal(size=(b, t, 8)), jnp.float32),
        "x3d": jnp.asarray(rng.normal(size=(b, t, 12)), jnp.float32),
        "mask": jnp.ones((b, t)),
        "label": jnp.asarray(rng.integers(0, 3, b), jnp.int32),
        "weight": jnp.ones(b),
    }


def test_frozen_stream_is_bit_for_bit_unchanged_and_no_recompilation():
    cfg = hal_lib.HallucinationConfig(net2d=SMALL, net3d=SMALL, inference_streams=("net3d",), freeze=("net3d",))
    task = hal_lib.task(cfg)
    rng = np.random.default_rng(0)
    tcfg = steps.TrainConfig(learning_rate=0.1, momentum=0.9, nesterov=False, weight_decay=5e-4, freeze=("net3d",))
    tx = steps.make_optimizer(tcfg)
    state = steps.create_state(task, steps.init_variables(task, _batch(rng), 0), tcfg, tx)
    before = jax.device_get((state.params, state.batch_stats))
    step = jax.jit(chex.assert_max_traces(steps.make_train_step(task, tx, tcfg.freeze), n=1))
    weights = task.weights
    for i in range(3):  # new data and new weight values each step: one trace
        weights = sweep.with_weights(task.weights, {"a": float(i + 1)})
        state, metrics = step(state, _batch(rng), weights)
    after = jax.device_get((state.params, state.batch_stats))
    for col in (0, 1):
        for a, b in zip(
            jax.tree_util.tree_leaves(before[col]["net3d"]), jax.tree_util.tree_leaves(after[col]["net3d"])
        ):
            np.testing.assert_array_equal(a, b)
        for stream in ("net2d", "hal"):
            assert not np.array_equal(
                before[col][stream]["unit0"]["bn"]["scale" if col == 0 else "mean"],
                after[col][stream]["unit0"]["bn"]["scale" if col == 0 else "mean"],
            )
    assert {"hal", "ce_2d", "ce_hal", "ce_3d", "ce_hal_2d", "ce_2d_3d", "loss"} <= set(metrics)
    assert all(np.isfinite(float(v)) for v in metrics.values())


# --------------------------------------------------------------------------- staged training through the CLI


def _flags(*argv):
    """CLI flags of the thesis recipe: the stage-1 runs below are written with its data pipeline
    (a plain DataConfig)."""
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return p.parse_args(["--recipe", "thesis", *argv])


def _write_restcn_run(workdir, dataset, stream, seed):
    """A Res-TCN run directory as experiments.train writes it (run.json + orbax checkpoint), weights at init + noise."""
    task = res_tcn.task(SMALL, stream)
    cfg = steps.TrainConfig(steps=1, batch_size=4, frames=16, seed=seed)
    data_cfg = data.DataConfig(str(dataset), (stream,), "train", "test")
    prepared = data.prepare_data(data_cfg)
    example = {
        stream: np.zeros((1, 16, prepared.train[stream].values.shape[1]), np.float32),
        "mask": np.ones((1, 16), np.float32),
    }
    state = steps.create_state(task, steps.init_variables(task, example, seed), cfg, steps.make_optimizer(cfg))
    noise = lambda x: x + 0.01 * jax.random.normal(jax.random.key(seed), x.shape)  # "trained": not the init of any seed
    state = state.replace(
        step=state.step + 1,
        params=jax.tree_util.tree_map(noise, state.params),
        batch_stats=jax.tree_util.tree_map(noise, state.batch_stats),
    )
    workdir.mkdir(parents=True)
    (workdir / "run.json").write_text(json.dumps(train.run_record(task, cfg, data_cfg, prepared)))
    mgr = checkpoint.manager(workdir, 1)
    checkpoint.save(mgr, state, int(state.step))
    mgr.close()


@pytest.fixture(scope="module")
def stage1(tiny_dataset, tmp_path_factory):
    """Res-TCN run directories on x2d and x3d: what --init_2d / --init_3d take."""
    root = tmp_path_factory.mktemp("stage1")
    for seed, stream in enumerate(("x2d", "x3d")):
        _write_restcn_run(root / stream, tiny_dataset, stream, seed + 10)
    return root


def test_stage_init_copies_the_trained_nets(tiny_dataset, stage1):
    args = _flags(
        "--model",
        "hallucination",
        "--data",
        str(tiny_dataset),
        "--frames",
        "16",
        "--init_2d",
        str(stage1 / "x2d"),
        "--init_3d",
        str(stage1 / "x3d"),
    )
    exp = configs.build(args)
    task, train_cfg = exp.task, exp.train
    assert train_cfg.freeze == ("net3d",) and task.config.inference_streams == ("net3d",)  # default: the 3D stream
    assert train_cfg.learning_rate == 1e-3 and train_cfg.weight_decay == 5e-4 and train_cfg.momentum == 0.9
    assert task.config.net2d == SMALL  # the streams take the runs' architectures
    example = {
        "x2d": np.zeros((1, 16, 8), np.float32),
        "x3d": np.zeros((1, 16, 12), np.float32),
        "mask": np.ones((1, 16), np.float32),
    }
    variables = exp.init_params(steps.init_variables(task, example, 0))
    r2d = checkpoint.restore_state(res_tcn.task(SMALL, "x2d"), stage1 / "x2d")
    r3d = checkpoint.restore_state(res_tcn.task(SMALL, "x3d"), stage1 / "x3d")
    for stream, run in (("net2d", r2d), ("hal", r2d), ("net3d", r3d)):
        for col, ref in (("params", run.params), ("batch_stats", run.batch_stats)):
            for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(variables[col][stream])):
                np.testing.assert_array_equal(a, b)
    # runs that do not fit are refused with the reason
    with pytest.raises(base.InitRunError, match="stream"):
        configs.build(_flags("--model", "hallucination", "--data", str(tiny_dataset), "--init_2d", str(stage1 / "x3d")))
    with pytest.raises(base.InitRunError, match="normalisers"):
        configs.build(
            _flags(
                "--model",
                "hallucination",
                "--data",
                str(tiny_dataset),
                "--train_split",
                "test",
                "--init_2d",
                str(stage1 / "x2d"),
                "--init_3d",
                str(stage1 / "x3d"),
            )
        )
    # without init runs nothing is frozen: all three streams train from scratch, in one stage
    exp0 = configs.build(_flags("--model", "hallucination", "--data", str(tiny_dataset)))
    assert exp0.train.freeze == () and exp0.task.config.inference_streams == () and exp0.init_params is None


def test_staged_training_cli_freezes_3d_and_reports_2d_only(tiny_dataset, stage1, tmp_path, capsys):
    from experiments import train as train_cli

    results = train_cli.main(
        [
            "--recipe",
            "thesis",  # the stage-1 runs' data pipeline
            "--model",
            "hallucination",
            "--data",
            str(tiny_dataset),
            "--frames",
            "16",
            "--batch_size",
            "4",
            "--steps",
            "3",
            "--eval_every",
            "3",
            "--log_every",
            "1",
            "--init_2d",
            str(stage1 / "x2d"),
            "--init_3d",
            str(stage1 / "x3d"),
            "--loss_weights",
            "a=2,p=3",
            "--workdir",
            str(tmp_path / "hal"),
            "--no_progress",
        ]
    )
    assert set(results["accuracies"]) == {"2d_only", "net2d", "hal", "net3d"}
    assert results["test_accuracy"] == results["accuracies"]["2d_only"]
    record = checkpoint.read_run(tmp_path / "hal")
    task = models.task_from_record(record)
    assert losses.as_loss_weights(record["weights"]) == (2.0, 1.0, 1.0, 1.0, 3.0, 2.0)
    state = checkpoint.restore_state(task, tmp_path / "hal", record)
    r3d = checkpoint.restore_state(res_tcn.task(SMALL, "x3d"), stage1 / "x3d")
    r2d = checkpoint.restore_state(res_tcn.task(SMALL, "x2d"), stage1 / "x2d")
    for a, b in zip(
        jax.tree_util.tree_leaves((r3d.params, r3d.batch_stats)),
        jax.tree_util.tree_leaves((state.params["net3d"], state.batch_stats["net3d"])),
    ):
        np.testing.assert_array_equal(a, b)  # frozen: bit for bit
    assert not np.array_equal(r2d.params["stem"]["kernel"], state.params["hal"]["stem"]["kernel"])  # the others trained
    train_events = [
        json.loads(l) for l in (tmp_path / "hal" / "metrics.jsonl").read_text().splitlines() if '"train"' in l
    ]
    assert {"hal", "ce_2d", "ce_hal", "ce_3d", "ce_hal_2d", "ce_2d_3d"} <= set(train_events[0])
    # the exported 2D-only predictor reproduces the evaluation's 2d_only predictions without any 3D input
    from jaxgest.data import pipeline as data_lib
    from jaxgest.data import reader

    ds = reader.open_dataset(tiny_dataset)
    streams, labels, _ = data_lib.load_split(ds, "test", ("x2d",))
    x2 = data_lib.normalize(streams["x2d"], checkpoint.normalizers_of(record)["x2d"])
    batch = data_lib.make_batch({"x2d": x2}, labels, np.arange(len(labels)), 16)
    probs = hal_lib.predictor_2d(task.config, {"params": state.params, "batch_stats": state.batch_stats})(
        batch["x2d"], batch["mask"]
    )
    saved = np.load(tmp_path / "hal" / "predictions.npz")
    np.testing.assert_array_equal(np.asarray(probs).argmax(-1), saved["2d_only"])


def test_sweep_cli_over_hallucination_weights(tiny_dataset, stage1, tmp_path, capsys):
    """Two loss-weight settings in one vmapped program, staged from the Res-TCN runs: 3D frozen in both."""
    from experiments import sweep as sweep_cli

    results = sweep_cli.main(
        [
            "--recipe",
            "thesis",  # the stage-1 runs' data pipeline
            "--model",
            "hallucination",
            "--data",
            str(tiny_dataset),
            "--frames",
            "16",
            "--batch_size",
            "4",
            "--steps",
            "2",
            "--eval_every",
            "2",
            "--log_every",
            "1",
            "--init_2d",
            str(stage1 / "x2d"),
            "--init_3d",
            str(stage1 / "x3d"),
            "--grid",
            "a=0,20",
            "--workdir",
            str(tmp_path / "sw"),
            "--no_progress",
        ]
    )
    assert [r["weights"]["a"] for r in sorted(results["rows"], key=lambda r: r["setting"])] == [0.0, 20.0]
    assert all(set(r["accuracies"]) == {"2d_only", "net2d", "hal", "net3d"} for r in results["rows"])
    out = capsys.readouterr().out
    assert "| rank | setting | a | b | g | d | p | e | acc 2d_only |" in out
    task = models.task_from_record(json.loads((tmp_path / "sw" / "sweep.json").read_text()))
    stacked, _ = sweep.restore_sweep(task, tmp_path / "sw")
    r3d = checkpoint.restore_state(res_tcn.task(SMALL, "x3d"), stage1 / "x3d")
    for k in (0, 1):
        mine = sweep.unstack(stacked, k)
        for a, b in zip(
            jax.tree_util.tree_leaves((r3d.params, r3d.batch_stats)),
            jax.tree_util.tree_leaves((mine.params["net3d"], mine.batch_stats["net3d"])),
        ):
            np.testing.assert_array_equal(a, b)
    p0, p1 = (sweep.unstack(stacked, k).params["hal"]["unit1"]["conv"]["kernel"] for k in (0, 1))
    assert not np.allclose(p0, p1)  # a=0 vs a=20: the hallucination loss moved the hal stream
    best = checkpoint.read_run(tmp_path / "sw" / "best")  # the winner as an ordinary run
    assert losses.as_loss_weights(best["weights"]).a == results["best"]["weights"]["a"]
