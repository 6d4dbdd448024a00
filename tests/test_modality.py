"""Bones and motion: the right differences, undetected points stay 0, through DataConfig for any layout."""

import dataclasses

import numpy as np
import pytest

from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.skeleton import features as modality
from jaxgest.skeleton import layouts as skeleton


def test_bones_follow_the_tree_and_the_root_bone_is_zero():
    parents = (0, 0, 1)  # a chain 0 <- 1 <- 2
    x = np.array([[[[1.0, 1.0], [2.0, 3.0], [5.0, 7.0]]]], np.float32)  # (T=1, M=1, J=3, D=2)
    b = modality.bones(x, parents)
    np.testing.assert_array_equal(b[0, 0], [[0, 0], [1, 2], [3, 4]])


def test_an_undetected_end_gives_no_bone_and_no_motion():
    parents = (0, 0, 1)
    x = np.array(
        [
            [[[5.0, 5.0], [1.0, 2.0], [0.0, 0.0]]],  # joint 2 undetected in frame 0
            [[[5.0, 5.0], [2.0, 2.0], [3.0, 3.0]]],
        ],
        np.float32,
    )
    b = modality.bones(x, parents)
    assert (b[0, 0, 2] == 0).all() and (b[1, 0, 2] == [1, 1]).all()
    m = modality.motion(x)
    assert (m[0, 0, 2] == 0).all()  # from undetected to detected: no jump from the origin
    np.testing.assert_array_equal(m[0, 0, 1], [1, 0])
    assert (m[-1] == 0).all()  # the last frame has no next one


def test_detection_is_read_from_the_points_as_converted():
    # centred per frame, a detected root sits exactly at the origin: its bones must still count
    parents = (0, 0)
    raw = np.array([[[[3.0, 4.0], [4.0, 4.0]]]], np.float32)
    centred = raw - raw[:, :, :1]
    seen = skeleton.present(raw)
    np.testing.assert_array_equal(modality.features(centred, "bone", parents, seen)[0, 0, 1], [1, 0])
    assert (modality.features(centred, "bone", parents)[0, 0, 1] == 0).all()  # without it the root reads as undetected


def test_bone_motion_is_the_motion_of_bones():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 2, 25, 3)).astype(np.float32)
    np.testing.assert_allclose(
        modality.features(x, "bone_motion", skeleton.NTU25.parents),
        modality.motion(modality.bones(x, skeleton.NTU25.parents)),
    )


def test_unknown_modality_and_missing_tree_are_clear_errors():
    with pytest.raises(modality.ModalityError, match="unknown modality"):
        modality.check("velocity")
    with pytest.raises(modality.ModalityError, match="kinematic tree"):
        modality.features(np.zeros((2, 1, 3, 2)), "bone")


def _arrays_dataset(tmp_path, name, joints, dims, n=8, seed=1):
    """A dataset of (T, joints, dims) points through the arrays converter; returns (path, the sequences)."""
    import subprocess
    import sys

    rng = np.random.default_rng(seed)
    lengths = np.arange(n) % 4 + 5
    x = rng.normal(size=(n, lengths.max(), joints, dims)).astype(np.float32) + 1
    for i, t in enumerate(lengths):
        x[i, t:] = 0
    npz = tmp_path / f"{name}.npz"
    np.savez(npz, x=x, y=np.arange(n) % 2, lengths=lengths, split=np.array(["train"] * (n - 2) + ["test"] * 2))
    out = tmp_path / name
    subprocess.run(
        [sys.executable, "-m", "data_prep.arrays", "--npz", str(npz), "--out", str(out), "--no_progress"],
        check=True,
        capture_output=True,
    )
    return out, [x[i, :t] for i, t in enumerate(lengths)]


def _first(feats, idx, seqs, shape):
    return feats["x"].values[: len(seqs[idx[0]])].reshape(-1, *shape)


def test_dataconfig_bones_for_a_known_and_a_custom_layout(tmp_path):
    path, seqs = _arrays_dataset(tmp_path, "kinect", 20, 3)  # 20 joints in 3D: Kinect v1 (MSR20)
    ds = reader.open_dataset(path)
    base = data.DataConfig(path=str(path), streams=("x",), train_split="train", test_split="test")
    cfg = dataclasses.replace(base, modality="bone")
    feats, _, idx = data.load_split(ds, "train", ("x",), features=cfg.feature_fns(ds))
    np.testing.assert_allclose(
        _first(feats, idx, seqs, (1, 20, 3)), modality.bones(seqs[idx[0]][:, None], skeleton.MSR20.parents), atol=1e-6
    )
    # motion after per-sample centring: differences of the centred points
    cfg = dataclasses.replace(base, modality="motion", center="sample")
    feats, _, idx = data.load_split(ds, "train", ("x",), features=cfg.feature_fns(ds))
    centred = skeleton.normalize_body(seqs[idx[0]][:, None], cfg.body_ref(ds, "x"), center="sample")
    np.testing.assert_allclose(_first(feats, idx, seqs, (1, 20, 3)), modality.motion(centred), atol=1e-5)

    path, seqs = _arrays_dataset(tmp_path, "custom", 4, 2)  # 4 joints in 2D: no known layout
    ds = reader.open_dataset(path)
    base = dataclasses.replace(base, path=str(path))
    with pytest.raises(reader.DatasetError, match="--parents"):
        dataclasses.replace(base, modality="bone").feature_fns(ds)
    cfg = dataclasses.replace(base, modality="bone", parents=(0, 0, 1, 1))
    feats, _, idx = data.load_split(ds, "train", ("x",), features=cfg.feature_fns(ds))
    np.testing.assert_allclose(
        _first(feats, idx, seqs, (1, 4, 2)), modality.bones(seqs[idx[0]][:, None], (0, 0, 1, 1)), atol=1e-6
    )
    with pytest.raises(reader.DatasetError, match="do not describe"):
        dataclasses.replace(cfg, parents=(0, 0, 1)).feature_fns(ds)
