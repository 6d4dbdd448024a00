"""What a person reads: the sweep's results table, the evaluation's cross-entropy, run.json's numbers."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.models import hallucination, losses, res_tcn
from jaxgest.training import loop as train
from jaxgest.training import steps, sweep

TINY = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))


def _ragged(rng, n: int, f: int) -> reader.Ragged:
    lengths = rng.integers(4, 12, n)
    return reader.Ragged(
        rng.standard_normal((int(lengths.sum()), f)).astype(np.float32), np.concatenate([[0], np.cumsum(lengths)])
    )


def test_the_evaluation_cross_entropy_does_not_move_with_the_loss_weights():
    rng = np.random.default_rng(0)
    task = res_tcn.task(TINY, "x3d")
    streams, labels = {"x3d": _ragged(rng, 10, 12)}, rng.integers(0, 3, 10).astype(np.int32)
    batch = next(data.eval_batches(streams, labels, batch_size=4, frames=12))
    cfg = steps.TrainConfig(batch_size=4, frames=12)
    state = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, steps.make_optimizer(cfg))
    eval_step = jax.jit(steps.make_eval_step(task))
    run = lambda l1: train.evaluate(eval_step, state, streams, labels, {"l1": np.float32(l1)}, batch_size=4, frames=12)[
        0
    ]
    without, heavy = run(0.0), run(1e-2)
    assert without["ce"] == pytest.approx(without["loss"], rel=1e-6)  # no L1 weight: the loss is the cross-entropy
    assert heavy["ce"] == pytest.approx(without["ce"], rel=1e-6) and heavy["loss"] > 2 * heavy["ce"]


def test_the_hallucination_cross_entropy_is_its_2d_only_prediction_s():
    rng = np.random.default_rng(1)
    task = hallucination.task(hallucination.HallucinationConfig(net2d=TINY, net3d=TINY), ("x2d", "x3d"))
    streams = {"x2d": _ragged(rng, 6, 8), "x3d": _ragged(rng, 6, 12)}
    labels = rng.integers(0, 3, 6).astype(np.int32)
    batch = next(data.eval_batches(streams, labels, batch_size=6, frames=12))
    state = steps.create_state(
        task, steps.init_variables(task, batch, 0), steps.TrainConfig(), steps.make_optimizer(steps.TrainConfig())
    )
    eval_step = jax.jit(steps.make_eval_step(task))
    run = lambda **w: train.evaluate(
        eval_step, state, streams, labels, losses.LossWeights(**w), batch_size=6, frames=12
    )[0]
    only_p = run(a=0.0, b=0.0, g=0.0, d=0.0, p=1.0, e=0.0)  # the loss is then CE((Hal + 2D) / 2) alone
    assert only_p["ce"] == pytest.approx(only_p["loss"], rel=1e-6)
    default = run()
    assert default["ce"] == pytest.approx(only_p["ce"], rel=1e-6) and default["loss"] > 3 * default["ce"]


def test_the_sweep_table_shows_the_cross_entropy_not_the_weighted_loss():
    rows = [
        {
            "setting": 0,
            "weights": {"a": 1.0},
            "accuracies": {"2d_only": 0.5},
            "test_loss": 9.5,
            "test_ce": 1.25,
            "diverged_at_step": None,
            "final_learning_rate": 0.01,
        },
        {
            "setting": 1,
            "weights": {"a": 10.0},
            "accuracies": {"2d_only": 0.25},
            "test_loss": 42.0,
            "test_ce": 1.5,
            "diverged_at_step": 3,
            "final_learning_rate": 0.001,
        },
    ]
    table = sweep.results_markdown(rows, "2d_only")
    assert "| test cross-entropy |" in table.splitlines()[0] and "loss" not in table.splitlines()[0]
    assert "| 1.25 |" in table and "| 1.5 (diverged) |" in table and "9.5" not in table and "42" not in table
    old = [{k: v for k, v in rows[0].items() if k != "test_ce"}]  # a results.json from before test_ce
    assert "| nan |" in sweep.results_markdown(old, "2d_only")


def test_float32_values_are_written_as_their_shortest_decimal():
    from jaxgest import serialize as record

    out = record.jsonable(
        {
            "l1": np.float32(1e-4),
            "mean": np.asarray([0.1, -1.3, 2.5], np.float32),
            "lr": 0.01,
            "noisy": 9.999999747378752e-05,
            "steps": 3,
            "big": 2.0**30,
            "nan": float("nan"),
            "on": True,
        }
    )
    assert out["l1"] == 1e-4 and out["mean"] == [0.1, -1.3, 2.5] and out["noisy"] == 1e-4
    assert (
        out["lr"] == 0.01
        and out["big"] == 2.0**30
        and out["steps"] == 3
        and out["on"] is True
        and out["nan"] != out["nan"]
    )
    values = np.random.default_rng(0).standard_normal(2000).astype(np.float32) * np.float32(1e-3)
    back = np.asarray(record.jsonable(values), np.float32)
    np.testing.assert_array_equal(back, values)  # the same float32 values, read back
    assert record.jsonable(record.jsonable(values)) == record.jsonable(values)  # idempotent
    assert max(len(repr(v)) for v in record.jsonable(values)) < max(len(repr(float(v))) for v in values)


def test_a_run_json_written_with_float32_noise_still_resumes(tmp_path):
    import json

    from jaxgest import serialize as record

    base = {
        "task": "restcn",
        "model_config": {"num_classes": 3},
        "train_config": record.jsonable(steps.TrainConfig(steps=4)),
        "data_config": record.jsonable(data.DataConfig("d", ("x3d",), "train", "test")),
        "classes": ["a", "b", "c"],
        "normalizers": {},
        "validation": {},
    }
    (tmp_path / "run.json").write_text(
        json.dumps({**base, "weights": {"l1": 9.999999747378752e-05}})
    )  # an older jaxgest's
    train.check_resume_record(tmp_path / "run.json", {**base, "weights": record.jsonable({"l1": np.float32(1e-4)})})
    with pytest.raises(train.ResumeMismatchError, match="weights"):
        train.check_resume_record(tmp_path / "run.json", {**base, "weights": {"l1": 0.001}})
