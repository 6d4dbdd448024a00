"""Continuous streams: clips joined with labelled rest and transitions, the stream dataset builder, the LSTM
trained on per-frame labels (an Idle class learned), and the command metrics."""

import json

import jax.numpy as jnp
import numpy as np
import pytest

from conftest import make_openpose_dataset
from jaxgest.data import streams
from jaxgest.models import lstm


def _clip(T, move, rng):
    """A (T, 50, 3) clip: a rest pose for 5 frames at each end, the right arm away from it in between."""
    kp = np.zeros((T, 50, 3), np.float32)
    kp[:, 1], kp[:, 2], kp[:, 5] = (500, 300, 1), (440, 300, 1), (560, 300, 1)
    kp[:, [3, 4, 6, 7]] = [[430, 380, 1], [425, 450, 1], [570, 380, 1], [575, 450, 1]]
    kp[5 : T - 5, 3:5, :2] += move  # the right elbow and wrist
    kp[..., :2] += rng.normal(scale=0.5, size=(T, 50, 2))
    return kp


def test_join_labels_rest_transitions_and_active_frames():
    rng = np.random.default_rng(0)
    clips = [_clip(30, (0, -150), rng), _clip(40, (150, 0), rng)]
    x, y, segs = streams.join(clips, [1, 0], idle=2, rng=np.random.default_rng(1), rest=(10, 10))
    assert x.shape == (10 + 30 + 10 + 40, 50, 3) and y.shape == (90,)
    assert segs == [streams.Segment(1, 15, 34), streams.Segment(0, 55, 84)]  # the clips' moving frames
    assert (y[:15] == 2).all() and (y[15:35] == 1).all() and (y[35:55] == 2).all() and (y[55:85] == 0).all()
    assert streams.segments_of(y, idle=2) == segs
    # the transition moves from the first clip's last pose to the second's first
    np.testing.assert_allclose(x[40:50, 4, 0], np.linspace(x[39, 4, 0], x[50, 4, 0], 12)[1:-1], atol=1e-3)
    one_hot = streams.frame_label_stream(y, 3)
    assert one_hot.shape == (90, 3) and (one_hot.argmax(1) == y).all() and (one_hot.sum(1) == 1).all()
    # a standardised one-hot keeps its argmax (a run that standardises its inputs still trains on the right labels)
    z = (one_hot - one_hot.mean(0)) / one_hot.std(0)
    assert (z.argmax(1) == y).all()


def test_command_metrics():
    segs = [streams.Segment(1, 10, 50), streams.Segment(0, 100, 140)]
    m = streams.command_metrics([(20, 1), (30, 1), (60, 0), (150, 0)], segs, grace=20)
    assert (m["hits"], m["false"], m["precision"], m["recall"]) == (2, 2, 0.5, 1.0)  # a repeat and a wrong class
    assert m["latency_frames"]["p50"] == 30.0  # 20 - 10 and 150 - 100
    assert streams.command_metrics([], segs)["recall"] == 0.0


def test_lstm_loss_reads_per_frame_labels():
    task = lstm.task(lstm.LSTMConfig(num_classes=3, hidden=4), ("openpose", streams.FRAME_LABELS))
    assert task.streams == ("openpose",) and streams.FRAME_LABELS == lstm.FRAME_LABELS
    logits = jnp.asarray(np.log(np.eye(3)[[0, 0, 2, 2]] * 0.98 + 0.01))[None]  # predicts 0, 0, 2, 2
    batch = {
        "mask": jnp.ones((1, 4)),
        "label": jnp.array([0]),
        streams.FRAME_LABELS: jnp.asarray(streams.frame_label_stream(np.array([0, 0, 2, 2]), 3))[None],
    }
    ce_frames, m = task.loss_fn(logits, batch, None, {})
    assert float(m["accuracy"]) == 1.0
    ce_seq, m_seq = task.loss_fn(logits, {k: v for k, v in batch.items() if k != streams.FRAME_LABELS}, None, {})
    assert float(m_seq["accuracy"]) == 0.5 and float(ce_seq) > float(ce_frames)
    with pytest.raises(ValueError, match="plus optionally frame_label"):
        lstm.task(lstm.LSTMConfig(num_classes=3, hidden=4), ("openpose", "x2d"))


def test_stream_dataset_trains_an_lstm_with_an_idle_class(tmp_path):
    from data_prep import streams as streams_cli
    from jaxgest import serving
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader
    from jaxgest.training import loop as train
    from jaxgest.training import steps

    src = make_openpose_dataset(tmp_path / "clips")
    out = tmp_path / "streams"
    assert (
        streams_cli.main(
            [
                "--src",
                str(src),
                "--out",
                str(out),
                "--splits",
                "train,test",
                "--clips",
                "2",
                "--rest",
                "5,8",
                "--no_progress",
            ]
        )
        == 0
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["classes"] == ["left", "right", "Idle"]
    assert set(manifest["streams"]) == {"openpose", "frame_label"} and manifest["streams"]["frame_label"]["shape"] == [
        None,
        3,
    ]
    assert sorted(manifest["splits"]) == ["test", "train"] and len(manifest["splits"]["train"]) == 5
    raw, _, _ = data.load_split(reader.open_dataset(out), "train", (streams.FRAME_LABELS,))
    labels = raw[streams.FRAME_LABELS].values.argmax(1)
    assert set(np.unique(labels)) == {0, 1, 2}  # both gestures and Idle frames
    task = lstm.task(lstm.LSTMConfig(num_classes=3, hidden=8), ("openpose", streams.FRAME_LABELS))
    cfg = steps.TrainConfig(
        steps=4,
        batch_size=4,
        frames=manifest["info"]["frames"][1],
        eval_every=4,
        log_every=2,
        optimizer="adam",
        learning_rate=1e-2,
        crop="start",
    )
    run = tmp_path / "run"
    train.train_and_evaluate(
        task, data.DataConfig(str(out), ("openpose", streams.FRAME_LABELS), "train", "test"), cfg, run, progress=False
    )
    rec = serving.load_recogniser(run)  # the live path loads a stream-trained run (its first stream)
    assert rec.classes == ("left", "right", "Idle") and rec.stream == "openpose"


def test_hands_dropped_zeroes_whole_hands_of_some_clips():
    from data_prep import streams as streams_cli

    clip = np.ones((6, 50, 3), np.float32)
    dropped = [streams_cli.drop_hands(clip, 0.5, np.random.default_rng(s)) for s in range(40)]
    left = [not d[:, 8:29].any() for d in dropped]
    right = [not d[:, 29:50].any() for d in dropped]
    assert 5 < sum(left) < 35 and 5 < sum(right) < 35 and left != right
    assert all(d[:, :8].all() for d in dropped)  # the body stays
    assert all(d[:, 8:29].all() or not d[:, 8:29].any() for d in dropped)  # a hand is dropped whole or kept
    assert (streams_cli.drop_hands(clip, 0.0, np.random.default_rng(0)) == clip).all()
