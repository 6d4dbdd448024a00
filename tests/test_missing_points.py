"""Undetected points in a researcher's own arrays (NaN, OpenPose's (0, 0), a confidence channel): the
converter marks them, and the normalisation the model sees ignores them."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from data_prep import arrays
from experiments import configs
from jaxgest.data import pipeline as data
from jaxgest.data import reader

WRIST = 4  # COCO-18 RWrist


def _coco_pixels(n: int = 6, t: int = 12, seed: int = 0) -> np.ndarray:
    """(N, T, 18, 2) COCO-18 points in pixels: a body near (640, 360), shoulders ~120 px apart."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-80, 80, (18, 2)) + [640.0, 360.0]
    base[1] = [640.0, 300.0]  # neck
    base[2], base[5] = [580.0, 300.0], [700.0, 300.0]  # shoulders
    drift = rng.normal(0, 3, (n, t, 1, 2)).cumsum(1)
    return (base + drift + rng.normal(0, 1, (n, t, 18, 2))).astype(np.float32)


def _convert(tmp_path: Path, x: np.ndarray, name: str = "d", **kw) -> Path:
    n = x.shape[0]
    npz = tmp_path / f"{name}.npz"
    np.savez(npz, x=x, y=np.arange(n) // 2 % 2, split=np.array(["train", "test"] * (n // 2)))
    out = tmp_path / name
    arrays.convert_arrays(npz, out, progress=False, **kw)
    return out


def _stored(out: Path, stream: str) -> np.ndarray:
    ds = reader.open_dataset(out)
    r, _, _ = data.load_split(ds, None, [stream])
    return r[stream].values.reshape(len(ds.ids), -1, *ds.streams[stream]["shape"][1:])


def _features(out: Path, **cfg) -> np.ndarray:
    """Every sample's model input under the default recipe's normalisation (centre on the root, body scale)."""
    ds = reader.open_dataset(out)
    c = data.DataConfig(
        path=str(out),
        streams=("x",),
        train_split="train",
        test_split="test",
        standardize=False,
        center="sample",
        scale=True,
        **cfg,
    )
    r, _, _ = data.load_split(ds, None, ["x"], features=c.feature_fns(ds))
    return r["x"].values.reshape(len(ds.ids), -1, 18, 2)


def test_nan_and_zero_points_are_undetected_and_do_not_move_the_normalisation(tmp_path):
    x = _coco_pixels()
    clean = _features(_convert(tmp_path, x, "clean"))
    hole = x.copy()
    hole[:, ::2, WRIST] = np.nan  # a missed wrist as NaN in every other frame,
    hole[:, 1::4, WRIST] = 0.0  # as OpenPose's (0, 0) in others
    hole[0, :, 1] = np.nan  # sample 0 never sees its neck (the root): the centre is then the mean body position
    out = _convert(tmp_path, hole, "hole")
    stored = _stored(out, "x")
    conf = _stored(out, "x_conf")
    gone = np.isnan(hole).any(-1) | (hole == 0).all(-1)
    assert np.all(stored[gone] == 0) and np.array_equal(stored[~gone], hole[~gone])
    assert conf.shape == (6, 12, 18) and np.array_equal(conf, (~gone).astype(np.float32))
    m = json.loads((out / "manifest.json").read_text())
    assert m["info"]["confidence"] == {"x": "x_conf"}
    assert m["info"]["undetected"]["points"] == int(gone.sum())
    feats = _features(out)
    assert np.isfinite(feats).all()
    assert np.all(feats[:, ::2, WRIST] == 0)  # undetected stays exactly 0 for the model
    # every other point of samples 1..5 is where it was without the hole: the centre and scale did not move
    keep = ~gone
    keep[:, :, WRIST] = False
    np.testing.assert_allclose(feats[1:][keep[1:]], clean[1:][keep[1:]], rtol=1e-5, atol=1e-5)
    # sample 0 never sees its root (COCO-18's neck): it is centred on its mean body position instead
    ref = data.DataConfig(path="", streams=("x",), train_split="", test_split="").body_ref(
        reader.open_dataset(out), "x"
    )
    assert ref.root == 1
    assert np.abs(feats[0][~gone[0]].mean(0)).max() < 0.2 and np.abs(feats[0]).max() < 3
    assert np.abs(hole[0][~gone[0]] / 120).min() > 2  # uncentred it would lie ~5 shoulder widths from 0


def test_a_confidence_channel_is_recognised_in_pixel_arrays(tmp_path):
    xy = _coco_pixels()
    c = np.random.default_rng(1).uniform(0.2, 1.0, xy.shape[:-1]).astype(np.float32)
    c[:, 3:6, WRIST] = 0.0  # undetected: OpenPose writes (0, 0, 0); here the coordinates are left as they were
    xyc = np.concatenate([xy, c[..., None]], -1)
    out = _convert(tmp_path, xyc, "xyc")
    ds = reader.open_dataset(out)
    assert ds.streams["x"]["shape"] == [None, 18, 2] and ds.streams["x_conf"]["shape"] == [None, 18]
    stored, conf = _stored(out, "x"), _stored(out, "x_conf")
    assert np.all(stored[:, 3:6, WRIST] == 0) and np.all(conf[:, 3:6, WRIST] == 0)
    np.testing.assert_array_equal(conf[:, :3], c[:, :3])
    # the layout hint and the model input are those of a 2D stream: the x_conf stream is not an input
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    args = p.parse_args(["--data", str(out)])
    assert configs.resolve_streams(args, ds.manifest, out) == ("x",)
    # --confidence none keeps the three values as 3D coordinates
    out3 = _convert(tmp_path, xyc, "xyz", confidence="none")
    assert reader.open_dataset(out3).streams["x"]["shape"] == [None, 18, 3]


def test_metres_with_a_small_third_value_are_not_taken_for_confidences(tmp_path):
    x = np.random.default_rng(0).uniform(0, 1, (4, 5, 18, 3)).astype(np.float32)  # 3D in [0, 1] units
    out = _convert(tmp_path, x, "unit")
    assert reader.open_dataset(out).streams["x"]["shape"] == [None, 18, 3]


def test_3d_nan_points_are_interpolated_in_time_and_absent_bodies_stay_absent(tmp_path):
    rng = np.random.default_rng(0)
    t = np.arange(10, dtype=np.float32)
    x = np.broadcast_to(rng.normal(0, 0.3, (1, 1, 2, 20, 3)), (4, 10, 2, 20, 3)).copy()
    x[..., 0] += t[None, :, None, None] * 0.1  # everything moves along x linearly in time
    x[:, 4:6, 0, 7] = np.nan  # a marker lost for two frames: recovered exactly (linear motion)
    x[:, :, 0, 9] = np.nan  # a marker never seen: its body's mean point of each frame
    x[:, 2:, 1] = 0.0  # the second body leaves: an absent body stays all zero
    out = _convert(tmp_path, x.astype(np.float32), "mocap", missing="zero")
    stored = _stored(out, "x")
    assert np.isfinite(stored).all()
    lerp = x[:, 3, 0, 7][:, None] + (x[:, 6, 0, 7] - x[:, 3, 0, 7])[:, None] * np.array([1, 2])[None, :, None] / 3
    np.testing.assert_allclose(stored[:, 4:6, 0, 7], lerp, rtol=1e-5, atol=1e-5)
    seen = np.delete(x[:, :, 0], 9, axis=2)
    np.testing.assert_allclose(stored[:, :, 0, 9], np.nanmean(seen, 2), rtol=1e-5, atol=1e-5)
    assert np.all(stored[:, 2:, 1] == 0)
    conf = _stored(out, "x_conf")
    assert np.all(conf[:, 4:6, 0, 7] == 0) and np.all(conf[:, 2:, 1] == 0) and np.all(conf[:, :2, 1] == 1)


def test_feature_vectors_with_nan_and_the_strict_mode(tmp_path, capsys):
    x = np.random.default_rng(0).normal(size=(4, 6, 24)).astype(np.float32)
    x[1, 2, 5] = np.nan
    out = _convert(tmp_path, x, "feat")
    assert "1 of 576 values are NaN: stored as 0" in capsys.readouterr().err
    assert _stored(out, "x")[1, 2, 5] == 0 and "x_conf" not in reader.open_dataset(out).streams
    with pytest.raises(arrays.ArraysError, match="'x' has NaN or inf"):
        _convert(tmp_path, x, "strict", missing="none")


def test_cli_flags(tmp_path, capsys):
    x = _coco_pixels(n=4, t=5)
    x[0, 0, WRIST] = np.nan
    npz = tmp_path / "a.npz"
    np.savez(npz, x=x, y=np.arange(4) // 2 % 2, split=np.array(["train", "test"] * 2))
    assert arrays.main(["--npz", str(npz), "--out", str(tmp_path / "o"), "--no_progress", "--missing", "nan"]) == 0
    assert "1 of 360 points undetected (1 NaN); confidences in stream 'x_conf'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        arrays.main(["--npz", str(npz), "--out", str(tmp_path / "p"), "--missing", "maybe"])
