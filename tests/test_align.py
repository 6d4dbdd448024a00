"""View alignment of 3D skeletons: invariance to the camera, missing joints kept, wired into training data."""

import numpy as np
import pytest

from jaxgest.data import pipeline as data
from jaxgest.data import shards
from jaxgest.skeleton import layouts as skeleton


def _rotation(yaw: float, pitch: float) -> np.ndarray:
    cy, sy, cp, sp = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    r_yaw = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    r_pitch = np.array([[1, 0, 0], [0, cp, -sp], [0, sp, cp]])
    return r_yaw @ r_pitch


def _sample(rng, frames=12, bodies=2):
    x = rng.normal(size=(frames, bodies, 25, 3))
    x[:, :, 20, 1] += 1.0  # SpineShoulder above SpineBase
    x[:, :, 4, 0] += 0.5  # ShoulderLeft to one side of ShoulderRight
    x[:, :, 8, 0] -= 0.5
    x[3, bodies - 1] = 0.0  # last body absent in frame 3 (the second, if there are two)
    x[7] = 0.0  # nobody in frame 7
    x[5, 0, 11] = 0.0  # one untracked joint
    return x.astype(np.float32)


def _view(x, rot, shift):
    present = np.any(x != 0, axis=-1, keepdims=True)
    return np.where(present, x @ rot.T + shift, 0.0).astype(np.float32)


@pytest.mark.parametrize("yaw,pitch", [(0.0, 0.0), (np.pi / 4, 0.0), (-np.pi / 4, 0.2), (2.5, -0.3)])
def test_aligned_joints_do_not_depend_on_the_camera(yaw, pitch):
    x = _sample(np.random.default_rng(0))
    seen = _view(x, _rotation(yaw, pitch), np.array([0.3, -1.2, 3.0]))
    np.testing.assert_allclose(skeleton.align_view(seen), skeleton.align_view(x), atol=2e-5)
    # without alignment the two views differ a lot
    assert np.abs(seen - x).max() > 0.5


def test_missing_joints_stay_zero_and_axes_are_the_body_frame():
    x = _sample(np.random.default_rng(1))
    a = skeleton.align_view(x)
    assert a.shape == x.shape and a.dtype == np.float32
    assert (a[7] == 0).all() and (a[3, 1] == 0).all() and (a[5, 0, 11] == 0).all()
    body = a[np.any(a[:, 0] != 0, axis=(1, 2)), 0]
    assert np.abs(body[:, 1].mean(0)).max() < 1e-5  # origin: mean SpineMid
    up = (body[:, 20] - body[:, 0]).mean(0)
    side = (body[:, 4] - body[:, 8]).mean(0)
    assert abs(up[0]) < 1e-5 and abs(up[2]) < 1e-5 and up[1] > 0  # up is +y
    assert abs(side[2]) < 1e-5 and side[0] > 0  # shoulders span +x


def test_undefined_frame_leaves_the_sample_unchanged_and_bad_shapes_are_errors():
    zeros = np.zeros((4, 1, 25, 3), np.float32)
    np.testing.assert_array_equal(skeleton.align_view(zeros), zeros)
    with pytest.raises(skeleton.AlignmentError, match=r"\(T, M, 25, 3\)"):
        skeleton.align_view(np.zeros((4, 1, 25, 2), np.float32))


def test_align_3d_reaches_the_training_data(tmp_path):
    rng = np.random.default_rng(2)
    samples = [_sample(rng, bodies=1) for _ in range(6)]
    writer = shards.DatasetWriter(
        tmp_path / "ds",
        name="align",
        classes=["a", "b"],
        fingerprint={"align": 1},
        streams={"x3d": shards.StreamSpec((1, 25, 3)), "x2d": shards.StreamSpec((1, 25, 2))},
    )
    shards.convert(
        list(range(6)),
        lambda i: shards.Sample(f"s{i}", i % 2, {"x3d": samples[i], "x2d": samples[i][..., :2]}, {"k": i}),
        writer,
        splits=lambda recs: {
            "train": [r["id"] for r in recs if r["k"] < 4],
            "test": [r["id"] for r in recs if r["k"] >= 4],
        },
        item_id=lambda i: f"s{i}",
        progress=False,
    )
    cfg = data.DataConfig(str(tmp_path / "ds"), ("x3d", "x2d"), "train", "test", standardize=False, align_3d=True)
    prepared = data.prepare_data(cfg)
    last = slice(prepared.test["x3d"].offsets[1], None)
    np.testing.assert_allclose(
        prepared.test["x3d"].values[last], skeleton.align_view(samples[5]).reshape(12, -1), atol=1e-6
    )
    np.testing.assert_array_equal(
        prepared.test["x2d"].values[last], samples[5][..., :2].reshape(12, -1)
    )  # 2D untouched
    with pytest.raises(ValueError, match="align_3d needs"):
        data.prepare_data(data.DataConfig(str(tmp_path / "ds"), ("x2d",), "train", "test", align_3d=True))
