"""Early detection: prefixes, the LSTM's prefix answer == its streaming answer, the full fraction ==
the run's test accuracy, and `experiments.evaluate --early --compare` writing early.json / early.png."""

import json

import jax
import numpy as np
import pytest

from experiments import evaluate as evaluate_cli
from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.models import lstm, res_tcn
from jaxgest.serving import early
from jaxgest.training import loop as train
from jaxgest.training import steps


def test_observed_length_and_prefix():
    assert [early.observed_length(10, f) for f in (0.1, 0.25, 0.3, 1.0)] == [1, 3, 3, 10]
    assert early.observed_length(7, 0.1) == 1 and early.observed_length(30, 0.7) == 21  # 0.7 * 30 is 21.000000000000004
    r = reader.Ragged(np.arange(16, dtype=np.float32)[:, None], np.asarray([0, 10, 13, 16]))
    cut = early.prefix(r, 0.5)
    assert cut.lengths.tolist() == [5, 2, 2]
    np.testing.assert_array_equal(cut.values[:, 0], [0, 1, 2, 3, 4, 10, 11, 13, 14])
    assert early.prefix(r, 1.0).values.tolist() == r.values.tolist()
    with pytest.raises(ValueError, match="fraction"):
        early.prefix(r, 0.0)


def test_lstm_prefix_answer_is_its_streaming_answer():
    """The `last` head on a prefix == the full sequence's per-frame prediction at the prefix's last frame."""
    rng = np.random.default_rng(0)
    lengths = [12, 7, 20, 3, 15]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    r = reader.Ragged(rng.standard_normal((offsets[-1], 4)).astype(np.float32), offsets)
    labels = rng.integers(0, 3, len(lengths)).astype(np.int32)
    task = lstm.task(lstm.LSTMConfig(num_classes=3, hidden=8), "x")
    cfg = steps.TrainConfig(batch_size=4, frames=24)
    batch = data.make_batch({"x": r}, labels, np.arange(len(lengths)), 24)
    state = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, steps.make_optimizer(cfg))
    per_frame = np.asarray(jax.jit(task.model.apply)({"params": state.params}, batch["x"], batch["mask"])).argmax(-1)
    eval_step = jax.jit(steps.make_eval_step(task))
    for f in (0.2, 0.5, 0.9):
        _, preds = train.evaluate(eval_step, state, {"x": early.prefix(r, f)}, labels, {}, batch_size=4, frames=24)
        streaming = [per_frame[i, early.observed_length(n, f) - 1] for i, n in enumerate(lengths)]
        np.testing.assert_array_equal(preds["last"], streaming)


def _train(dataset, workdir, task):
    cfg = steps.TrainConfig(
        steps=4, batch_size=4, frames=16, optimizer="adam", learning_rate=1e-2, eval_every=4, log_every=2
    )
    return train.train_and_evaluate(
        task, data.DataConfig(str(dataset), task.streams, "train", "test"), cfg, workdir, progress=False
    )


@pytest.fixture(scope="module")
def two_runs(tiny_dataset, tmp_path_factory):
    root = tmp_path_factory.mktemp("early")
    lstm_res = _train(tiny_dataset, root / "lstm", lstm.task(lstm.LSTMConfig(num_classes=3, hidden=8), "x2d"))
    tcn = res_tcn.task(res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2))), "x2d")
    tcn_res = _train(tiny_dataset, root / "tcn", tcn)
    return root / "lstm", lstm_res, root / "tcn", tcn_res


def test_full_fraction_is_the_test_accuracy(two_runs):
    lstm_dir, lstm_res, tcn_dir, tcn_res = two_runs
    result = early.evaluate_runs([lstm_dir, tcn_dir], fractions=(0.3, 1.0))
    (lstm_run, tcn_run) = result["runs"]
    assert set(lstm_run["accuracy"]) == {"last", "majority", "frame"} and set(tcn_run["accuracy"]) == {"restcn"}
    for head, acc in lstm_run["accuracy"].items():
        assert acc[-1] == pytest.approx(lstm_res["accuracies"][head])
    assert tcn_run["accuracy"]["restcn"][-1] == pytest.approx(tcn_res["test_accuracy"])
    assert result["samples"] == lstm_res["test_samples"]


def test_evaluate_cli_early_writes_json_and_png(two_runs, capsys):
    lstm_dir, _, tcn_dir, _ = two_runs
    result = evaluate_cli.main(["--workdir", str(lstm_dir), "--early", "--compare", str(tcn_dir)])
    out_dir = lstm_dir / "eval-test"
    saved = json.loads((out_dir / "early.json").read_text())
    assert saved["fractions"] == list(early.FRACTIONS) and len(saved["runs"]) == 2
    assert saved == json.loads(json.dumps(result["early"]))
    assert (out_dir / "early.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    table = capsys.readouterr().out
    assert "| 10% |" in table and "restcn (x2d)" in table and "lstm (x2d) last" in table
