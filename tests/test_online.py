"""Streaming recogniser == full-sequence model, steady state (one trace, donated carry), the command
filter on constructed probability streams, person tracking, and the online CLI on the real OpenPose
fixture (with its gaps, an empty frame and a broken file) using a tiny trained model."""

import json
import shutil
import threading
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import OPENPOSE_FIXTURE as FIXTURE
from data_prep import openpose
from experiments import online as online_cli
from jaxgest.data import pipeline as data
from jaxgest.models import lstm
from jaxgest.runs import checkpoint
from jaxgest.serving import command_filter as commands
from jaxgest.serving import streaming as online
from jaxgest.skeleton import layouts as skeleton

MISSING = [10, 59, 78, 86, 89, 93, 94, 95, 96, 104, 106, 114, 122, 123]


def _random_recogniser(cfg, f=6, seed=0):
    rng = np.random.default_rng(seed)
    model = lstm.LSTM(cfg)
    variables = jax.jit(model.init)(jax.random.key(seed), jnp.zeros((1, 4, f)), jnp.ones((1, 4)))
    norm = data.Normalizer(rng.standard_normal(f).astype(np.float32), rng.uniform(0.5, 2.0, f).astype(np.float32))
    return model, variables, norm, online.JaxRecogniser.create(cfg, variables["params"], norm, stream="x")


@pytest.mark.parametrize("dropout", [0.0, 0.5])  # 0.5: the default recipe's (off at inference)
def test_streaming_equals_full_sequence(dropout):
    # two layers (the one-layer model is checked against the offline model in the CLI test below)
    cfg = lstm.LSTMConfig(num_classes=4, hidden=16, layers=2, dropout=dropout)
    model, variables, norm, rec = _random_recogniser(cfg)
    raw_TF = 3 * np.random.default_rng(1).standard_normal((40, 6)).astype(np.float32) + 1
    # the training path: numpy normaliser, whole (padded) sequence in one batch
    x = np.zeros((1, 48, 6), np.float32)
    x[0, :40] = norm(raw_TF)
    mask = (np.arange(48) < 40).astype(np.float32)[None]
    full_TK = np.asarray(jax.nn.softmax(jax.jit(model.apply)(variables, x, mask)))[0, :40]
    stream_TK = rec.run(raw_TF)
    assert stream_TK.shape == (40, 4)
    assert np.abs(stream_TK - full_TK).max() < 1e-5


def test_step_is_one_program_with_a_donated_carry():
    cfg = lstm.LSTMConfig(num_classes=3, hidden=8)
    *_, rec = _random_recogniser(cfg)
    state = rec.init_state()
    assert state.shape == (1, 2, 8) and state.dtype == jnp.float32
    for i in range(5):
        old = state
        state, probs = rec.step(state, np.full(6, i, np.float32))
        assert old.is_deleted()  # the carry's buffer was donated to the next state
    assert rec.step._cache_size() == 1
    np.testing.assert_allclose(float(probs.sum()), 1.0, rtol=1e-6)
    with pytest.raises(ValueError, match="features"):
        rec.features(np.zeros(7, np.float32))


def test_openpose_features_are_applied_per_frame_as_in_training():
    seq = openpose.read_sequence(FIXTURE).openpose()
    cfg = lstm.LSTMConfig(num_classes=3, hidden=8)
    shapes = jax.eval_shape(lstm.LSTM(cfg).init, jax.random.key(0), jnp.zeros((1, 2, 100)), jnp.ones((1, 2)))
    params = jax.tree_util.tree_map(lambda s: jnp.zeros(s.shape, s.dtype), shapes["params"])
    rec = online.JaxRecogniser.create(cfg, params, data.Normalizer.identity(100))
    expected = skeleton.openpose_features(seq)
    for t in (0, 17, len(seq) - 1):
        np.testing.assert_array_equal(rec.features(seq[t]), expected[t])


# --------------------------------------------------------------------------- command filter

CLASSES = ("a", "b", "c")


def _stream(*segments):
    """(class, probability, frames) segments -> (T, 3) probabilities (the rest shared equally)."""
    rows = []
    for k, p, n in segments:
        row = np.full(3, (1 - p) / 2, np.float32)
        row[k] = p
        rows += [row] * n
    return np.stack(rows)


def _fired(fired):
    return [(t, c) for t, c in enumerate(fired) if c is not None]


def test_filter_needs_n_consecutive_frames_above_threshold():
    cfg = commands.FilterConfig(threshold=0.8, frames=5, release=0.5, refractory=0)
    probs = _stream((1, 0.9, 4), (1, 0.7, 1), (1, 0.9, 5), (0, 0.4, 3))
    assert _fired(commands.filter_stream(probs, CLASSES, cfg)) == [(9, "b")]  # the 5th frame of the second run
    flicker = _stream(*[(k % 2, 0.95, 1) for k in range(30)])  # two classes alternating: never stable
    assert _fired(commands.filter_stream(flicker, CLASSES, cfg)) == []
    assert _fired(commands.filter_stream(_stream((2, 0.79, 50)), CLASSES, cfg)) == []  # just below threshold


def test_filter_latches_until_release_hysteresis():
    cfg = commands.FilterConfig(threshold=0.8, frames=3, release=0.5, refractory=0)
    # held for long, dips to 0.6 (above release) and back: one command only
    probs = _stream((0, 0.9, 20), (0, 0.6, 4), (0, 0.9, 10))
    assert _fired(commands.filter_stream(probs, CLASSES, cfg)) == [(2, "a")]
    # dips below release: re-armed, and 3 more frames above threshold fire again
    probs = _stream((0, 0.9, 5), (0, 0.4, 1), (0, 0.9, 3))
    assert _fired(commands.filter_stream(probs, CLASSES, cfg)) == [(2, "a"), (8, "a")]
    # while "a" is latched another class cannot fire, even above threshold, until "a" is released
    low_release = commands.FilterConfig(threshold=0.8, frames=3, release=0.05, refractory=0)
    probs = _stream((0, 0.9, 5), (1, 0.9, 5))  # "a" then sits at 0.05 = release: still latched
    assert _fired(commands.filter_stream(probs, CLASSES, low_release)) == [(2, "a")]


def test_filter_refractory_period_and_ignored_classes():
    cfg = commands.FilterConfig(threshold=0.8, frames=2, release=0.5, refractory=10)
    probs = _stream((0, 0.9, 3), (1, 0.9, 20))
    # "a" at frame 1; "b" holds from frame 3 on but may fire only once 10 frames have passed
    assert _fired(commands.filter_stream(probs, CLASSES, cfg)) == [(1, "a"), (12, "b")]
    ignore = commands.FilterConfig(threshold=0.8, frames=2, release=0.5, refractory=0, ignore=("a",))
    assert _fired(commands.filter_stream(probs, CLASSES, ignore)) == [(4, "b")]
    with pytest.raises(ValueError, match="release"):
        commands.FilterConfig(threshold=0.5, release=0.6)
    with pytest.raises(ValueError, match="unknown classes"):
        commands.CommandFilter(CLASSES, commands.FilterConfig(ignore=("rest",)))


def test_person_tracker_follows_the_main_person():
    def body(x, conf):
        b = np.zeros((25, 3), np.float32)
        b[:8] = (x, 100.0, conf)
        return b

    tracker = commands.PersonTracker()
    assert tracker.select(np.zeros((0, 25, 3))) is None
    assert tracker.select(np.stack([body(100, 0.5), body(500, 0.9)])) == 1  # first: the most confident
    assert tracker.select(np.stack([body(510, 0.3), body(120, 0.95)])) == 0  # then: the nearest
    assert tracker.select(np.stack([body(0, 0.0), body(130, 0.2)])) == 1  # an undetected person is skipped


# --------------------------------------------------------------------------- the online CLI


@pytest.fixture(scope="module")
def tiny_run(tiny_lstm_run) -> Path:
    return tiny_lstm_run


def _lines(capsys):
    out = [json.loads(l) for l in capsys.readouterr().out.splitlines() if l.strip()]
    return [l for l in out if "summary" not in l], out[-1]["summary"]


def test_online_cli_on_the_real_fixture_equals_the_offline_model(tiny_run, capsys):
    online_cli.main(["--workdir", str(tiny_run), "--keypoints", str(FIXTURE)])
    lines, summary = _lines(capsys)
    frames = [n for n, _ in openpose.frame_files(FIXTURE)]
    assert [l["frame"] for l in lines] == frames  # numeric order, one line per file
    assert summary["frames"] == len(frames) == 115 and summary["missing"] == len(MISSING)
    gaps = {l["frame"]: l["gap"] for l in lines if l["gap"]}
    assert gaps == {11: 1, 60: 1, 79: 1, 87: 1, 90: 1, 97: 4, 105: 1, 107: 1, 115: 1, 124: 2}
    assert {"p50_ms", "p99_ms"} <= set(summary["step"]) and summary["step"]["n"] == 115
    assert all(l["command"] == "none" or l["command"] in ("left", "right") for l in lines)
    # the probabilities are those of the trained model on the whole sequence (training's features and normaliser)
    record = checkpoint.read_run(tiny_run)
    task = lstm.task(lstm.LSTMConfig(**record["model_config"]), "openpose")
    state = checkpoint.restore_state(task, tiny_run, record)
    x_TF = checkpoint.normalizers_of(record)["openpose"](
        skeleton.openpose_features(openpose.read_sequence(FIXTURE).openpose())
    )
    logits = task.model.apply({"params": state.params}, x_TF[None], np.ones((1, len(x_TF)), np.float32))
    probs_TK = np.asarray(jax.nn.softmax(logits))[0]
    top = probs_TK.argmax(-1)
    assert [l["label"] for l in lines] == [record["classes"][k] for k in top]
    np.testing.assert_allclose([l["probability"] for l in lines], probs_TK.max(-1), atol=1e-5)


def test_online_cli_survives_empty_and_broken_frames(tiny_run, tmp_path, capsys):
    d = tmp_path / "kp"
    shutil.copytree(FIXTURE, d)
    (d / "000000000005_keypoints.json").write_text(json.dumps({"version": 1.3, "people": []}))
    (d / "000000000007_keypoints.json").write_text('{"version": 1.3, "people": [{"pose_keypoints_2d": [1, 2')
    online_cli.main(["--workdir", str(tiny_run), "--keypoints", str(d), "--quiet"])
    lines, summary = _lines(capsys)
    assert summary["no_person"] == 1 and summary["unreadable"] == 1 and summary["frames"] == 114
    assert [l["frame"] for l in lines if "error" in l] == [7]


def test_online_cli_follows_a_directory_being_written(tiny_run, tmp_path, capsys):
    live = tmp_path / "live"
    live.mkdir()
    files = openpose.frame_files(FIXTURE)[:12]

    def writer():  # OpenPose writing frames: each file appears partially written first
        for _, src in files:
            text = src.read_text()
            dst = live / src.name
            dst.write_text(text[: len(text) // 2])
            time.sleep(0.01)
            dst.write_text(text)
            time.sleep(0.02)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        online_cli.main(
            ["--workdir", str(tiny_run), "--keypoints", str(live), "--follow", "--idle", "1.0", "--fps", "100"]
        )
    finally:
        thread.join()
    lines, summary = _lines(capsys)
    assert [l["frame"] for l in lines] == [n for n, _ in files]
    assert summary["unreadable"] == 0 and summary["frames"] == 12


def test_online_cli_refuses_a_non_lstm_run(tmp_path):
    (tmp_path / "run.json").write_text(
        json.dumps({"task": "restcn", "train_config": {}, "data_config": {}, "normalizers": {}})
    )
    with pytest.raises(SystemExit, match="LSTM run"):
        online_cli.main(["--workdir", str(tmp_path), "--keypoints", str(FIXTURE)])


def test_online_cli_refuses_a_uniformly_resampled_run(tmp_path):
    record = {
        "task": "lstm",
        "train_config": {"crop": "uniform"},
        "data_config": {"streams": ["openpose"]},
        "normalizers": {},
    }
    (tmp_path / "run.json").write_text(json.dumps(record))
    with pytest.raises(SystemExit, match="--crop uniform"):
        online_cli.main(["--workdir", str(tmp_path), "--keypoints", str(FIXTURE)])


# --------------------------------------------------------------------------- --follow on a directory being written


def _follow(tiny_run, live_dir, writer, capsys, idle="0.6"):
    thread = threading.Thread(target=writer)
    thread.start()
    try:
        online_cli.main(
            ["--workdir", str(tiny_run), "--keypoints", str(live_dir), "--follow", "--idle", idle, "--fps", "200"]
        )
    finally:
        thread.join()
    return _lines(capsys)


def test_follow_leaves_hidden_temp_files_and_fifos_alone(tiny_run, tmp_path, capsys):
    import os

    live = tmp_path / "live"
    live.mkdir()
    files = openpose.frame_files(FIXTURE)[:6]
    os.mkfifo(live / "x_000000000099_keypoints.json")  # a FIFO named like a frame: opening it would block

    def writer():  # write-then-rename, as atomic writers do: a hidden .tmp_* file first
        for _, src in files:
            tmp = live / f".tmp_{src.name}"
            tmp.write_text(src.read_text())
            time.sleep(0.02)
            tmp.rename(live / src.name)

    lines, summary = _follow(tiny_run, live, writer, capsys)
    assert [l["frame"] for l in lines if "frame" in l] == [n for n, _ in files]
    assert summary["unreadable"] == 0 and summary["frames"] == 6
    errors = [l["error"] for l in lines if "error" in l]
    assert len(errors) == 1 and "not a regular file" in errors[0]  # reported once, left out


def test_follow_waits_for_a_folder_not_yet_created(tmp_path):
    live = tmp_path / "not" / "yet"
    src = openpose.frame_files(FIXTURE)[0][1]

    def writer():
        time.sleep(0.3)
        live.mkdir(parents=True)
        (live / src.name).write_text(src.read_text())

    thread = threading.Thread(target=writer)
    thread.start()
    said = []
    try:
        got = list(online_cli.frame_source(live, follow=True, idle=1.0, poll=0.01, emit=said.append))
    finally:
        thread.join()
    assert said == [{"waiting": f"{live} does not exist yet"}]
    assert [p.name for _, p in got] == [src.name]
    (tmp_path / "file").write_text("")
    with pytest.raises(openpose.OpenPoseError, match="not a directory"):
        next(online_cli.frame_source(tmp_path / "file", follow=True, idle=1.0, poll=0.01))


def test_follow_takes_a_frame_that_arrives_after_a_later_one(tmp_path):
    from jaxgest.serving import live

    live_dir = tmp_path / "live"
    live_dir.mkdir()
    files = openpose.frame_files(FIXTURE)[:5]
    order = [files[0], files[1], files[3], files[4], files[2]]  # the third frame arrives after the fourth and fifth

    def writer():
        for _, src in order:
            (live_dir / src.name).write_text(src.read_text())
            time.sleep(0.1)

    thread = threading.Thread(target=writer)
    thread.start()
    try:
        got = [n for n, _ in online_cli.frame_source(live_dir, follow=True, idle=0.5, poll=0.01)]
    finally:
        thread.join()
    assert got == [n for n, _ in order]
    # the loop processes it, marks it late and no longer counts it missing
    rec = online.JaxRecogniser.create(
        lstm.LSTMConfig(num_classes=2, hidden=4),
        _random_recogniser(lstm.LSTMConfig(num_classes=2, hidden=4), f=100)[1]["params"],
        data.Normalizer(np.zeros(100, np.float32), np.ones(100, np.float32)),
    )
    kp = np.zeros((50, 3), np.float32)
    out = []
    summary = live.run(
        rec, [live.LiveFrame(n, kp, 1) for n in (1, 2, 4, 5, 3)], commands.CommandFilter(rec.classes), emit=out.append
    )
    assert [l.get("late", False) for l in out[:-1]] == [False, False, False, False, True]
    assert summary["missing"] == 0 and summary["late"] == 1 and summary["frames"] == 5


def test_window_mode_runs_any_model_on_a_sliding_window(tiny_run, capsys):
    from jaxgest import serving
    from jaxgest.serving import live

    online_cli.main(["--workdir", str(tiny_run), "--keypoints", str(FIXTURE), "--window", "16", "--stride", "4"])
    lines, summary = _lines(capsys)
    assert summary["frames"] == len(lines) == len(openpose.frame_files(FIXTURE))
    # the probabilities change every --stride frames only, and equal the classifier's on the window
    clf = serving.load_classifier(tiny_run)
    rec = live.WindowRecogniser(clf, 16, 4)
    seq = openpose.read_sequence(FIXTURE).openpose()
    state, got = rec.init_state(), []
    for t in range(12):
        state, p = rec.step(state, rec.features(seq[t]))
        got.append(p)
    np.testing.assert_allclose(got[7], clf.probabilities([seq[:8]])[0], atol=1e-5)
    np.testing.assert_array_equal(got[8], got[10])  # held between classifications
    np.testing.assert_allclose(got[11], clf.probabilities([seq[:12]])[0], atol=1e-5)


def test_a_fifo_named_like_a_frame_is_unreadable_not_a_hang(tiny_run, tmp_path, capsys):
    import os

    d = tmp_path / "kp"
    shutil.copytree(FIXTURE, d)
    os.mkfifo(d / "000000000500_keypoints.json")
    online_cli.main(["--workdir", str(tiny_run), "--keypoints", str(d), "--quiet"])
    lines, summary = _lines(capsys)
    assert summary["unreadable"] == 1 and "not a regular file" in lines[-1]["error"]
