"""Vmapped loss-weight sweeps: setting k equals a single run with weights k; grid parsing; the table; the CLI."""

import dataclasses
import json

import jax
import numpy as np
import pytest

from jaxgest import sweep, train
from jaxgest.models import res_tcn

SMALL = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))


def test_parse_grid_is_a_cartesian_product():
    settings = sweep.parse_grid(["a=1,5,10", "p=1,2"])
    assert settings == [{"a": a, "p": p} for a in (1.0, 5.0, 10.0) for p in (1.0, 2.0)]
    assert sweep.parse_setting("a=5, p=2") == {"a": 5.0, "p": 2.0}
    for bad in (["a"], ["a=x"], ["=1"], ["a="]):
        with pytest.raises(ValueError, match="--grid"):
            sweep.parse_grid(bad)


def test_with_weights_by_name():
    from jaxgest import losses

    w = sweep.with_weights(losses.LossWeights(), {"a": 1.0, "p": 3.0})
    assert isinstance(w, losses.LossWeights) and sweep.weight_values(w) == {"a": 1, "b": 1, "g": 1, "d": 1, "p": 3, "e": 2}
    assert sweep.weight_values(sweep.with_weights({"l1": 1e-4}, {"l1": 0.0})) == {"l1": 0.0}
    with pytest.raises(ValueError, match="unknown loss weight"):
        sweep.with_weights({"l1": 1e-4}, {"a": 1.0})


def test_plateau_update_sweep_matches_single():
    cfg = train.TrainConfig(plateau_patience=2, plateau_factor=0.1, min_learning_rate=1e-4, learning_rate=0.01)
    tx = train.make_optimizer(cfg)
    params = {"w": np.zeros(3, np.float32)}
    singles = [(train.Plateau.create(), tx.init(params)) for _ in range(3)]
    stacked = (sweep.stack([s[0] for s in singles]), sweep.stack([s[1] for s in singles]))
    # columns: flat, rising, falling with one bump (never `patience` bad evaluations in a row)
    losses = np.asarray([[3.0, 2.0, 1.0], [3.0, 3.0, 0.9], [3.0, 4.0, 0.8], [3.0, 5.0, 0.7], [3.0, 6.0, 0.75], [3.0, 7.0, 0.6]])
    for row in losses:
        singles = [train.plateau_update(*jax.device_get(s), float(v), cfg, cfg.learning_rate) for s, v in zip(singles, row)]
        stacked = sweep.plateau_update_sweep(*jax.device_get(stacked), row, cfg, cfg.learning_rate)
        for k, (p, o) in enumerate(singles):
            for a, b in zip(jax.tree_util.tree_leaves((p, o.hyperparams)), jax.tree_util.tree_leaves(sweep.unstack((stacked[0], stacked[1].hyperparams), k))):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.asarray(stacked[1].hyperparams["learning_rate"]).tolist() == pytest.approx([1e-4, 1e-4, 1e-2])


def _restore_single(task, workdir):
    return train.restore_state(task, workdir)


def test_setting_k_equals_a_single_run(tiny_dataset, tmp_path):
    """Each setting of the vmapped sweep ends with the parameters of a single run with that setting,
    through learning-rate reductions that differ between settings."""
    task = res_tcn.task(SMALL, "x3d", l1_weight=1e-4)
    data_cfg = train.DataConfig(str(tiny_dataset), ("x3d",), "train", "test")
    cfg = train.TrainConfig(steps=6, batch_size=4, frames=16, eval_every=2, log_every=2, plateau_patience=1, learning_rate=0.3)
    settings = [{"l1": 0.0}, {"l1": 0.05}]
    results = sweep.sweep_and_evaluate(task, data_cfg, cfg, tmp_path / "sweep", settings, progress=False)
    stacked, record = sweep.restore_sweep(task, tmp_path / "sweep")
    assert record["settings"] == [{"l1": 0.0}, {"l1": 0.05}]
    lrs = {}
    for k, s in enumerate(settings):
        single = train.train_and_evaluate(task, data_cfg, cfg, tmp_path / f"single{k}", weights=sweep.with_weights(task.weights, s), progress=False)
        state = _restore_single(task, tmp_path / f"single{k}")
        mine = sweep.unstack(stacked, k)
        for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(state.params), jax.tree_util.tree_leaves(mine.params)):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-4, atol=1e-5, err_msg=jax.tree_util.keystr(path))
        lrs[k] = float(state.opt_state.hyperparams["learning_rate"])
        assert float(mine.opt_state.hyperparams["learning_rate"]) == pytest.approx(lrs[k])
        row = next(r for r in results["rows"] if r["setting"] == k)
        assert row["test_accuracy"] == pytest.approx(single["test_accuracy"])
    # the settings really differ: parameters and (reduce-on-plateau per setting) learning rates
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
    best = train.restore_state(task, tmp_path / "sweep" / "best")
    np.testing.assert_array_equal(best.params["head"]["kernel"], sweep.unstack(stacked, results["best"]["setting"]).params["head"]["kernel"])
