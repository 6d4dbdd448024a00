"""Multi-clip testing (``--test_clips``) and uniform sampling (``--crop uniform``): which frames a batch row
takes, what is averaged, and the run, the CLI and the exported runtime around them."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest

from conftest import make_tiny_dataset
from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.models import res_tcn
from jaxgest.runs import checkpoint
from jaxgest.training import loop as train
from jaxgest.training import steps

TINY = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))
FRAMES = 8


def _ragged(rng, lengths, f: int = 12) -> reader.Ragged:
    lengths = np.asarray(lengths)
    return reader.Ragged(
        rng.standard_normal((int(lengths.sum()), f)).astype(np.float32), np.concatenate([[0], np.cumsum(lengths)])
    )


def _window(r: reader.Ragged, clip: int, clips: int, frames: int) -> reader.Ragged:
    """Each sample cut to its window ``clip`` of ``clips``, by hand from ``clip_start``."""
    pieces = []
    for i in range(len(r.lengths)):
        x = r.values[r.offsets[i] : r.offsets[i + 1]]
        s = data.clip_start(len(x), frames, clip, clips)
        pieces.append(x[s : s + frames])
    lengths = [len(p) for p in pieces]
    return reader.Ragged(np.concatenate(pieces), np.concatenate([[0], np.cumsum(lengths)]))


def test_windows_span_the_sequence_uniformly_and_a_short_one_is_seen_whole():
    assert [data.clip_start(20, 8, c, 3) for c in range(3)] == [0, 6, 12]  # first at the start, last ends at frame 19
    assert [data.clip_start(21, 8, c, 4) for c in range(4)] == [0, 4, 9, 13]
    assert data.clip_start(20, 8, 0, 1) == 0  # one clip: today's start crop
    assert [data.clip_start(8, 8, c, 5) for c in range(5)] == [0] * 5  # fits: the whole sequence, every clip
    assert [data.clip_start(5, 8, c, 2) for c in range(2)] == [0, 0]
    with pytest.raises(ValueError):
        data.clip_start(20, 8, 3, 3)
    rng = np.random.default_rng(0)
    r = _ragged(rng, [20, 5])
    batch = data.make_batch({"x": r}, np.zeros(2, np.int32), np.arange(2), FRAMES, clip=(2, 3))
    np.testing.assert_array_equal(batch["x"][0], r.values[12:20])  # the last window
    np.testing.assert_array_equal(batch["x"][1, :5], r.values[20:25])
    assert batch["mask"][1].tolist() == [1] * 5 + [0] * 3


def test_uniform_sampling_takes_one_frame_of_each_segment():
    assert data.frame_indices(20, 5, "uniform").tolist() == [2, 6, 10, 14, 18]  # evaluation: the middles
    assert data.frame_indices(20, 5, "uniform", clip=(0, 2)).tolist() == [1, 5, 9, 13, 17]
    assert data.frame_indices(20, 5, "uniform", clip=(1, 2)).tolist() == [3, 7, 11, 15, 19]
    assert data.frame_indices(7, 7, "uniform").tolist() == list(range(7))  # fits: whole, padded like the others
    assert data.frame_indices(3, 8, "uniform", clip=(1, 4)).tolist() == [0, 1, 2]
    assert data.frame_indices(20, 8, "start", clip=(2, 3)).tolist() == list(range(12, 20))  # windows for the others
    rng = np.random.default_rng(0)
    for length in (9, 10, 17, 31, 300):
        for _ in range(50):
            f = data.frame_indices(length, 8, "uniform", rng)  # training: anywhere in each segment
            assert len(f) == 8 and np.all(np.diff(f) > 0) and 0 <= f[0] and f[-1] < length  # distinct, in order
            assert np.all(
                np.abs(f - (np.arange(8) + 0.5) * length / 8) <= length / 16 + 1
            )  # in (or next to) its segment
    # one process's rows of a batch are the whole batch's rows, random draws included
    r = _ragged(np.random.default_rng(1), [30, 5, 17, 40])
    whole = data.make_batch(
        {"x": r}, np.zeros(4, np.int32), np.arange(4), FRAMES, crop="uniform", rng=np.random.default_rng(7)
    )
    part = data.make_batch(
        {"x": r},
        np.zeros(4, np.int32),
        np.arange(4),
        FRAMES,
        crop="uniform",
        rng=np.random.default_rng(7),
        rows=np.asarray([2, 3]),
    )
    np.testing.assert_array_equal(part["x"], whole["x"][2:])
    np.testing.assert_array_equal(whole["x"][1, :5], r.values[30:35])  # the short one: whole, then padding
    assert whole["mask"][1].tolist() == [1] * 5 + [0] * 3


def test_the_runtime_cuts_a_recording_as_the_evaluation_does():
    from jaxgest.serving import recogniser as protocol

    r = _ragged(np.random.default_rng(2), [30, 5, 17])
    seqs = [r.values[r.offsets[i] : r.offsets[i + 1]] for i in range(3)]
    for crop in ("start", "uniform"):
        batch = data.make_batch({"x": r}, np.zeros(3, np.int32), np.arange(3), FRAMES, crop=crop)
        x, mask = protocol.prepare(seqs, FRAMES, crop)
        np.testing.assert_array_equal(x, batch["x"]) and np.testing.assert_array_equal(mask, batch["mask"])


@pytest.fixture(scope="module")
def model():
    rng = np.random.default_rng(0)
    task = res_tcn.task(TINY, "x")
    streams = {"x": _ragged(rng, [30, 5, 17, 8, 12, 40, 3])}
    labels = np.asarray([0, 1, 2, 0, 1, 2, 0], np.int32)
    batch = next(data.eval_batches(streams, labels, batch_size=4, frames=FRAMES))
    cfg = steps.TrainConfig(batch_size=4, frames=FRAMES)
    state = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, steps.make_optimizer(cfg))
    return task, state, jax.jit(steps.make_eval_step(task)), streams, labels


def test_the_primary_prediction_is_the_argmax_of_the_clip_averaged_probabilities(model):
    task, state, eval_step, streams, labels = model
    run = lambda s, clips=1: train.evaluate(
        eval_step, state, s, labels, task.weights, batch_size=4, frames=FRAMES, clips=clips, primary=task.primary
    )  # noqa: E731
    metrics, preds = run(streams, clips=3)
    by_hand = [run({"x": _window(streams["x"], c, 3, FRAMES)}) for c in range(3)]
    scores = np.mean([p[steps.SCORES] for _, p in by_hand], axis=0)
    np.testing.assert_allclose(preds[steps.SCORES], scores, rtol=1e-6)
    np.testing.assert_array_equal(preds[task.primary], scores.argmax(1))
    assert metrics[f"accuracy/{task.primary}"] == pytest.approx(float((scores.argmax(1) == labels).mean()))
    assert metrics["loss"] == pytest.approx(np.mean([m["loss"] for m, _ in by_hand]), rel=1e-6)
    assert metrics["samples"] == len(labels)
    # the windows differ for the long sequences only: a sequence within FRAMES scores as with one clip
    single = run(streams)[1][steps.SCORES]
    fits = streams["x"].lengths <= FRAMES
    np.testing.assert_allclose(preds[steps.SCORES][fits], single[fits], rtol=1e-5, atol=1e-7)
    assert not np.allclose(preds[steps.SCORES][~fits], single[~fits], atol=1e-5)


def test_other_heads_vote_and_frame_counts_pool_over_clips():
    passes = []
    for c, (votes, scores) in enumerate(
        [
            ([0, 2, 1], [[0.6, 0.3, 0.1], [0.1, 0.1, 0.8]]),
            ([1, 2, 1], [[0.2, 0.7, 0.1], [0.1, 0.2, 0.7]]),
            ([1, 0, 2], [[0.3, 0.6, 0.1], [0.3, 0.3, 0.4]]),
        ]
    ):
        preds = {
            "vote": np.asarray(votes, np.int32)[:2],
            "main": np.zeros(2, np.int32),
            "frame/correct": np.asarray([c, 1.0]),
            "frame/count": np.asarray([4.0, 4.0]),
            steps.SCORES: np.asarray(scores, np.float32),
        }
        passes.append((np.float64(3.0 * (c + 1)), None, 2.0, preds))
    loss, ce, weight, out = train._average_clips(passes, "main")
    assert loss == pytest.approx(6.0) and ce is None and weight == 2.0
    assert out["vote"].tolist() == [1, 2]  # majority of (0, 1, 1) and (2, 2, 0)
    assert out["main"].tolist() == [1, 2]  # argmax of the mean scores (0.37, 0.53, 0.1) and (0.17, 0.2, 0.63)
    assert out["frame/correct"].tolist() == [3.0, 3.0] and out["frame/count"].tolist() == [12.0, 12.0]


def test_a_uniform_run_validates_and_tests_on_uniform_samplings(tmp_path):
    from experiments import evaluate as evaluate_cli

    make_tiny_dataset(tmp_path / "d", n=30, min_len=20, max_len=40)  # every sequence longer than T
    task = res_tcn.task(TINY, "x3d")
    dc = data.DataConfig(str(tmp_path / "d"), ("x3d",), "train", "test")
    cfg = steps.TrainConfig(steps=3, batch_size=4, frames=8, eval_every=3, log_every=3, crop="uniform", test_clips=2)
    results = train.train_and_evaluate(task, dc, cfg, tmp_path / "w", progress=False)
    z = np.load(tmp_path / "w" / "predictions.npz")
    # the CLI evaluates as the run did: uniform, two clips; the same checkpoint cut from the start scores otherwise
    uniform = evaluate_cli.evaluate_run(tmp_path / "w")
    assert uniform["accuracy"] == pytest.approx(results["test_accuracy"])
    state = checkpoint.restore_state(task, tmp_path / "w", checkpoint.read_run(tmp_path / "w"))
    prepared = data.prepare_data(dc, checkpoint.normalizers_of(checkpoint.read_run(tmp_path / "w")))
    eval_step = jax.jit(steps.make_eval_step(task))
    run = lambda **kw: train.evaluate(
        eval_step,
        state,
        prepared.test,
        prepared.test_labels,
        task.weights,  # noqa: E731
        batch_size=4,
        frames=8,
        primary=task.primary,
        **kw,
    )[1][steps.SCORES]
    np.testing.assert_allclose(run(crop="uniform", clips=2), z["scores"], rtol=1e-5)
    assert not np.allclose(run(crop="start", clips=2), z["scores"], atol=1e-4)


def test_a_run_reports_its_clips_and_a_finished_run_re_tests_with_other_clips(tmp_path):
    from experiments import evaluate as evaluate_cli

    make_tiny_dataset(tmp_path / "d", n=30, min_len=6, max_len=40)
    task = res_tcn.task(TINY, "x3d")
    dc = data.DataConfig(str(tmp_path / "d"), ("x3d",), "train", "test")
    cfg = steps.TrainConfig(steps=3, batch_size=4, frames=12, eval_every=3, log_every=3, test_clips=3)
    results = train.train_and_evaluate(task, dc, cfg, tmp_path / "w", progress=False)
    assert results["test_clips"] == 3
    z = dict(np.load(tmp_path / "w" / "predictions.npz"))
    cli = evaluate_cli.evaluate_run(tmp_path / "w")  # the run's own clips by default
    assert cli["test_clips"] == 3 and cli["accuracy"] == pytest.approx(results["test_accuracy"])
    assert cli["top5"] == pytest.approx(results["test_metrics"]["top5"])
    one = evaluate_cli.evaluate_run(tmp_path / "w", test_clips=1)
    # resuming the finished run with one clip only re-tests it: same parameters, the one-clip numbers
    again = train.train_and_evaluate(
        task, dc, steps.TrainConfig(**{**cfg.__dict__, "test_clips": 1}), tmp_path / "w", progress=False
    )
    assert again["params_sha256"] == results["params_sha256"] and again["test_clips"] == 1
    assert again["test_accuracy"] == pytest.approx(one["accuracy"])
    assert json.loads((tmp_path / "w" / "results.json").read_text())["test_clips"] == 1
    assert checkpoint.read_run(tmp_path / "w")["train_config"]["test_clips"] == 1
    assert not np.allclose(np.load(tmp_path / "w" / "predictions.npz")["scores"], z["scores"])


def test_the_flag_reaches_the_run_and_zero_is_refused(tiny_dataset, capsys):
    import argparse

    from experiments import configs

    p = argparse.ArgumentParser()
    configs.add_flags(p)
    assert configs.build(p.parse_args(["--data", str(tiny_dataset), "--test_clips", "5"])).train.test_clips == 5
    assert configs.build(p.parse_args(["--data", str(tiny_dataset)])).train.test_clips == 1
    with pytest.raises(SystemExit):
        p.parse_args(["--data", str(tiny_dataset), "--test_clips", "0"])
    assert "--test_clips" in capsys.readouterr().err


def test_a_sidecar_names_its_crop_and_a_uniform_export_does_not_stream(tmp_path):
    from jaxgest import serving
    from jaxgest.serving import onnx_runtime as runtime

    model = tmp_path / "m.onnx"
    model.write_bytes(b"not read before the sidecar's checks")
    base = {
        "format": runtime.SIDECAR_FORMAT,
        "version": 3,
        "task": "lstm",
        "graphs": {"sequence": "m.onnx", "step": "m.onnx"},
        "classes": ["a", "b"],
        "stream": "x",
        "num_features": 2,
        "frames": 8,
        "state_shape": [1, 2, 1, 4],
    }
    write = lambda **kw: runtime.sidecar_path(model).write_text(json.dumps({**base, **kw}))  # noqa: E731
    write()
    assert runtime.read_sidecar(model)["crop"] == "start"  # version 3: from the start, as before
    write(version=4, crop="uniform")
    assert runtime.read_sidecar(model)["crop"] == "uniform"
    with pytest.raises(runtime.ModelFileError, match="--crop uniform"):
        serving.load_recogniser(model)
    write(version=4, crop="middle")
    with pytest.raises(runtime.ModelFileError, match="'middle' is not start or uniform"):
        runtime.read_sidecar(model)
