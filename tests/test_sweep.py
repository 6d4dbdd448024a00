"""Vmapped loss-weight sweeps: setting k equals a single run with weights k; grid parsing; the table; the CLI."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxgest.data import pipeline as data
from jaxgest.models import res_tcn
from jaxgest.runs import checkpoint
from jaxgest.training import loop as train
from jaxgest.training import steps, sweep

SMALL = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))


def test_parse_grid_is_a_cartesian_product():
    settings = sweep.parse_grid(["a=1,5,10", "p=1,2"])
    assert settings == [{"a": a, "p": p} for a in (1.0, 5.0, 10.0) for p in (1.0, 2.0)]
    assert sweep.parse_setting("a=5, p=2") == {"a": 5.0, "p": 2.0}
    for bad in (["a"], ["a=x"], ["=1"], ["a="]):
        with pytest.raises(ValueError, match="--grid"):
            sweep.parse_grid(bad)


def test_with_weights_by_name():
    from jaxgest.models import losses

    w = sweep.with_weights(losses.LossWeights(), {"a": 1.0, "p": 3.0})
    assert isinstance(w, losses.LossWeights) and sweep.weight_values(w) == {
        "a": 1,
        "b": 1,
        "g": 1,
        "d": 1,
        "p": 3,
        "e": 2,
    }
    assert sweep.weight_values(sweep.with_weights({"l1": 1e-4}, {"l1": 0.0})) == {"l1": 0.0}
    with pytest.raises(ValueError, match="unknown loss weight"):
        sweep.with_weights({"l1": 1e-4}, {"a": 1.0})


def test_plateau_update_of_a_stacked_state_matches_single_runs():
    cfg = steps.TrainConfig(plateau_patience=2, plateau_factor=0.1, min_learning_rate=1e-4, learning_rate=0.01)
    tx = steps.make_optimizer(cfg)
    params = {"w": np.zeros(3, np.float32)}
    singles = [(steps.Plateau.create(), tx.init(params)) for _ in range(3)]
    stacked = (sweep.stack([s[0] for s in singles]), sweep.stack([s[1] for s in singles]))
    # columns: flat, rising, falling with one bump (never `patience` bad evaluations in a row)
    losses = np.asarray(
        [[3.0, 2.0, 1.0], [3.0, 3.0, 0.9], [3.0, 4.0, 0.8], [3.0, 5.0, 0.7], [3.0, 6.0, 0.75], [3.0, 7.0, 0.6]]
    )
    for row in losses:
        singles = [
            steps.plateau_update(*jax.device_get(s), float(v), cfg, cfg.learning_rate) for s, v in zip(singles, row)
        ]
        stacked = steps.plateau_update(*jax.device_get(stacked), row, cfg, cfg.learning_rate)
        for k, (p, o) in enumerate(singles):
            for a, b in zip(
                jax.tree_util.tree_leaves((p, o.hyperparams)),
                jax.tree_util.tree_leaves(sweep.unstack((stacked[0], stacked[1].hyperparams), k)),
            ):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(stacked[1].hyperparams["learning_rate"]).tolist() == pytest.approx([1e-4, 1e-4, 1e-2])


def test_setting_k_equals_a_single_run(tiny_dataset, tmp_path):
    """Each setting of the vmapped sweep ends with the parameters of a single run with that setting,
    through learning-rate reductions that differ between settings."""
    task = res_tcn.task(SMALL, "x3d", {"l1": 1e-4})
    data_cfg = data.DataConfig(str(tiny_dataset), ("x3d",), "train", "test")
    cfg = steps.TrainConfig(
        steps=6, batch_size=4, frames=16, eval_every=2, log_every=2, plateau_patience=1, learning_rate=0.3
    )
    settings = [{"l1": 0.0}, {"l1": 0.05}]
    results = sweep.sweep_and_evaluate(task, data_cfg, cfg, tmp_path / "sweep", settings, progress=False)
    stacked, record = sweep.restore_sweep(task, tmp_path / "sweep")
    assert record["settings"] == [{"l1": 0.0}, {"l1": 0.05}]
    # setting 1 against its own single run (setting 0 rides along in the vmapped program)
    single = train.train_and_evaluate(
        task, data_cfg, cfg, tmp_path / "single1", weights=sweep.with_weights(task.weights, settings[1]), progress=False
    )
    state = checkpoint.restore_state(task, tmp_path / "single1")
    mine = sweep.unstack(stacked, 1)
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(state.params), jax.tree_util.tree_leaves(mine.params)):
        np.testing.assert_allclose(
            np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5, err_msg=jax.tree_util.keystr(path)
        )
    for a, b in zip(jax.tree_util.tree_leaves(state.batch_stats), jax.tree_util.tree_leaves(mine.batch_stats)):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5)
    assert float(mine.opt_state.hyperparams["learning_rate"]) == pytest.approx(
        float(state.opt_state.hyperparams["learning_rate"])
    )
    assert next(r for r in results["rows"] if r["setting"] == 1)["test_accuracy"] == pytest.approx(
        single["test_accuracy"]
    )
    # the settings really differ: parameters and (reduce-on-plateau per setting) learning rates
    lrs = np.asarray(stacked.opt_state.hyperparams["learning_rate"])
    assert lrs[0] == pytest.approx(0.003) and lrs[1] == pytest.approx(0.03)
    p0, p1 = (sweep.unstack(stacked, k).params for k in (0, 1))
    assert not np.allclose(p0["stem"]["kernel"], p1["stem"]["kernel"])
    # the table is sorted by the primary accuracy and written as JSON and Markdown
    accs = [r["test_accuracy"] for r in results["rows"]]
    assert accs == sorted(accs, reverse=True)
    saved = json.loads((tmp_path / "sweep" / "results.json").read_text())
    assert saved["rows"][0]["setting"] == results["best"]["setting"]
    assert (tmp_path / "sweep" / "results.md").read_text().count("\n") == 2 + len(settings)
    # the best setting is an ordinary run directory
    best = checkpoint.restore_state(task, tmp_path / "sweep" / "best")
    np.testing.assert_array_equal(
        best.params["head"]["kernel"], sweep.unstack(stacked, results["best"]["setting"]).params["head"]["kernel"]
    )


def _random_batch(rng, b=4, t=16, streams=(("x2d", 6), ("x3d", 9)), classes=3):
    batch = {s: rng.standard_normal((b, t, f)).astype(np.float32) for s, f in streams}
    mask = np.ones((b, t), np.float32)
    mask[0, 11:] = 0.0  # a shorter sequence: masking goes through the shared parts too
    return {
        **batch,
        "mask": mask,
        "label": rng.integers(0, classes, b).astype(np.int32),
        "weight": np.ones(b, np.float32),
    }


@pytest.mark.parametrize("case", ["hallucination_frozen_3d", "restcn_frozen_unit1"])
def test_sweep_step_shares_common_parts_exactly(case):
    """The sweep step computes the step, key, frozen parameters (and a frozen stream) once; setting k still
    equals a single run, also where a frozen layer's statistics depend on trainable layers (unit1 after the stem)."""
    from jaxgest.models import hallucination

    if case == "hallucination_frozen_3d":
        net = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)), dropout=0.3)
        hcfg = hallucination.HallucinationConfig(net2d=net, net3d=net, inference_streams=("net3d",))
        task, freeze, settings = hallucination.task(hcfg), ("net3d",), [{"a": 1.0}, {"a": 5.0, "p": 0.5}, {"a": 0.0}]
        streams = (("x2d", 6), ("x3d", 9))
    else:
        task, freeze, settings = (
            res_tcn.task(dataclasses.replace(SMALL, dropout=0.3), "x3d"),
            ("unit1",),
            [{"l1": 0.0}, {"l1": 0.05}],
        )
        streams = (("x3d", 9),)
    rng = np.random.default_rng(0)
    batches = [_random_batch(rng, streams=streams) for _ in range(3)]
    cfg = steps.TrainConfig(learning_rate=0.1, freeze=freeze)
    tx = steps.make_optimizer(cfg)
    state = steps.create_state(task, steps.init_variables(task, batches[0], 0), cfg, tx)
    weights = [sweep.with_weights(task.weights, s) for s in settings]
    single = jax.jit(steps.make_train_step(task, tx, freeze))
    swept = jax.jit(sweep.make_sweep_train_step(task, tx, freeze))
    stacked = sweep.stack([state] * len(settings))
    singles = [state] * len(settings)
    for batch in batches:
        stacked, metrics = swept(stacked, batch, sweep.stack(weights))
        singles = [single(s, batch, w)[0] for s, w in zip(singles, weights)]
    for k, one in enumerate(singles):
        for (path, a), b in zip(
            jax.tree_util.tree_leaves_with_path(one), jax.tree_util.tree_leaves(sweep.unstack(stacked, k))
        ):
            np.testing.assert_allclose(
                np.asarray(b), np.asarray(a), rtol=1e-5, atol=1e-6, err_msg=f"setting {k} {jax.tree_util.keystr(path)}"
            )
    assert np.asarray(stacked.step).tolist() == [3] * len(settings)
    p = [sweep.unstack(stacked.params, k) for k in range(len(settings))]
    assert not np.allclose(
        p[0]["stem"]["kernel"] if "stem" in p[0] else p[0]["hal"]["stem"]["kernel"],
        p[1]["stem"]["kernel"] if "stem" in p[1] else p[1]["hal"]["stem"]["kernel"],
    )
    if (
        case == "hallucination_frozen_3d"
    ):  # the frozen 3D stream's forward convolutions are in the program once, not K times
        count = lambda fn: str(jax.make_jaxpr(fn)(stacked, batches[0], sweep.stack(weights))).count(
            "conv_general_dilated"
        )
        plain = sweep._vmap_settings(steps.make_train_step(task, tx, freeze), None)
        assert count(sweep.make_sweep_train_step(task, tx, freeze)) < count(plain)
