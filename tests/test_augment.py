"""Augmentation inside the step: masks and undetected points kept, deterministic in (seed, step),
flips are involutions."""

import argparse
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgest.skeleton import layouts as skeleton
from jaxgest.training import augment

B, T = 4, 12


def _points(d: int, m: int = 1, j: int = 25, seed: int = 0):
    """(B, T, M*J*D) points with padding after each sample's length, some undetected 2D points / an absent 3D body."""
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(B, T, m, j, d)).astype(np.float32)
    lengths = np.array([T, 9, 5, 1])
    mask = (np.arange(T)[None] < lengths[:, None]).astype(np.float32)
    if d == 2:
        x[rng.random((B, T, m, j)) < 0.2] = 0.0  # undetected points
    if m > 1:
        x[:, :, 1] = 0.0  # an absent second body
    x[mask == 0] = 0.0
    return x, mask


def _geometry(shape, layout=skeleton.NTU25):
    f = int(np.prod(shape))
    return {
        "x": augment.StreamGeometry(shape, skeleton.mirror_map(layout), np.zeros(f, np.float32), np.ones(f, np.float32))
    }


def _run(ops, x, mask, key=0, **kw):
    fn = augment.make_augment(augment.AugmentConfig(ops=tuple(ops), **kw), _geometry(x.shape[2:]))
    batch = {"x": jnp.asarray(x.reshape(B, T, -1)), "mask": jnp.asarray(mask)}
    return np.asarray(jax.jit(fn)(batch, jax.random.key(key))["x"]).reshape(x.shape)


@pytest.mark.parametrize("d, m", [(2, 1), (3, 2)])
def test_padded_frames_and_absent_points_stay_zero(d, m):
    x, mask = _points(d, m)
    spatial = [o for o in augment.OPS if o not in ("crop_resize", "flip")]
    out = _run(spatial, x, mask)
    assert np.all(out[mask == 0] == 0)  # padding
    if d == 2:
        assert np.all(out[np.all(x == 0, -1)] == 0)  # undetected stays undetected (joint_drop may add more)
        flipped = _run(["flip"], x, mask, flip=1.0)  # a flip moves each undetected point to its mirror joint
        mirror = skeleton.mirror_map(skeleton.NTU25)
        np.testing.assert_array_equal(np.all(flipped == 0, -1), np.all(x == 0, -1)[..., mirror])
    else:
        assert np.all(out[:, :, 1] == 0)  # the absent body stays absent under rotation, translation, jitter
        assert not np.allclose(out[:, :, 0][mask > 0], x[:, :, 0][mask > 0])
    with_crop = _run(augment.OPS, x, mask)
    assert np.all(with_crop[mask == 0] == 0)
    if m > 1:
        assert np.all(with_crop[:, :, 1] == 0)


def test_a_2d_stream_gets_in_plane_motions_only():
    x, mask = _points(2)
    out = _run(["rotate"], x, mask)
    assert out.shape[-1] == 2
    np.testing.assert_allclose(np.linalg.norm(out, axis=-1), np.linalg.norm(x, axis=-1), rtol=1e-5, atol=1e-6)


def test_3d_rotation_keeps_bone_lengths_and_the_whole_sample_turns_together():
    x, mask = _points(3)
    out = _run(["rotate"], x, mask)
    bones = lambda p: np.linalg.norm(
        p[..., [c for c, _ in skeleton.NTU25.bones], :] - p[..., [q for _, q in skeleton.NTU25.bones], :], axis=-1
    )
    np.testing.assert_allclose(bones(out), bones(x), rtol=1e-4, atol=1e-5)


def test_deterministic_in_the_key_and_different_across_steps():
    x, mask = _points(3)
    a, b = _run(augment.OPS, x, mask, key=3), _run(augment.OPS, x, mask, key=3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, _run(augment.OPS, x, mask, key=4))


def test_crop_resize_keeps_the_mask_and_the_first_and_last_valid_frames_inside_the_sample():
    x, mask = _points(3)
    out = _run(["crop_resize"], x, mask, crop_min=1.0)  # a full-length crop is the identity
    np.testing.assert_allclose(out, x, atol=1e-6)
    i0, i1, w = (np.asarray(a) for a in augment.crop_positions(jax.random.key(0), jnp.asarray(mask), 0.5))
    lengths = mask.sum(1).astype(int)
    for bb in range(B):
        assert i0[bb, : lengths[bb]].min() >= 0 and i1[bb, : lengths[bb]].max() <= lengths[bb] - 1
        assert np.all((w >= 0) & (w < 1))


@pytest.mark.parametrize("layout", list(skeleton.LAYOUTS.values()), ids=lambda l: l.name)
def test_mirror_maps_are_involutions_that_swap_left_and_right(layout):
    m = skeleton.mirror_map(layout)
    assert sorted(m) == list(range(layout.num_joints))
    assert all(m[m[j]] == j for j in range(layout.num_joints))
    for j, name in enumerate(layout.joints):
        if m[j] != j:
            assert ("Left" in name) != ("Left" in layout.joints[m[j]]) or name[0] != layout.joints[m[j]][0]


def test_flip_twice_is_the_identity():
    x, mask = _points(3, j=25)
    fn = augment.make_augment(augment.AugmentConfig(ops=("flip",), flip=1.0), _geometry(x.shape[2:]))
    batch = {"x": jnp.asarray(x.reshape(B, T, -1)), "mask": jnp.asarray(mask)}
    once = fn(batch, jax.random.key(0))
    twice = fn({**batch, "x": once["x"]}, jax.random.key(1))
    assert not np.allclose(np.asarray(once["x"]), x.reshape(B, T, -1))
    np.testing.assert_allclose(np.asarray(twice["x"]), x.reshape(B, T, -1), atol=1e-5)


def test_unknown_ops_and_spatial_ops_on_non_point_streams_are_user_errors():
    with pytest.raises(augment.AugmentError, match="unknown augmentation"):
        augment.AugmentConfig(ops=("spin",))
    g = {"conf": augment.StreamGeometry(None, None, np.zeros(3, np.float32), np.ones(3, np.float32))}
    with pytest.raises(augment.AugmentError, match="no \\(M, J, D\\) points"):
        augment.make_augment(augment.AugmentConfig(ops=("rotate",)), g)
    augment.make_augment(augment.AugmentConfig(ops=("crop_resize",)), g)  # temporal ops fit any stream


def test_jitter_draws_are_standard_normal():
    z = np.asarray(augment._normal16(jax.random.key(3), (200, 501)))  # an odd count: the last pair is cut
    assert z.shape == (200, 501) and np.all(np.isfinite(z)) and np.abs(z).max() < 4.8
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1.0) < 0.01
    assert abs((np.abs(z) < 1).mean() - 0.6827) < 0.005  # the normal's mass within one sd, not just its moments
    assert abs(np.corrcoef(z.reshape(-1)[:-1:2], z.reshape(-1)[1::2])[0, 1]) < 0.01


@pytest.mark.parametrize("signs", [(1.0, -1.0), (-1.0, 1.0)])
def test_a_paired_2d_stream_stays_the_projection_of_its_augmented_3d_stream(signs):
    """x2d = the 3D points' (x, y) with the axes' signs (2D pixels y-down, 3D y-up): after every spatial op and the
    crop, the augmented 2D stream is still the projection of the augmented 3D stream, sample by sample."""
    x3, mask = _points(3, m=2)
    f = np.asarray(signs, np.float32)
    x2 = x3[..., :2] * f
    assert augment.pair_signs(x2.reshape(-1, 2), x3.reshape(-1, 3)) == signs
    ops = ("rotate", "scale", "shear", "translate", "jitter", "flip", "crop_resize")
    geometry = {
        "x3d": augment.StreamGeometry(
            x3.shape[2:], skeleton.mirror_map(skeleton.NTU25), np.zeros(x3[0, 0].size), np.ones(x3[0, 0].size)
        ),
        "x2d": augment.StreamGeometry(
            x2.shape[2:],
            skeleton.mirror_map(skeleton.NTU25),
            np.zeros(x2[0, 0].size),
            np.ones(x2[0, 0].size),
            pair=("x3d", signs),
        ),
    }
    fn = augment.make_augment(augment.AugmentConfig(ops=ops, rotate=0.5, scale=0.3, shear=0.3, jitter=0.05), geometry)
    batch = {
        "x3d": jnp.asarray(x3.reshape(B, T, -1)),
        "x2d": jnp.asarray(x2.reshape(B, T, -1)),
        "mask": jnp.asarray(mask),
    }
    out = jax.jit(fn)(batch, jax.random.key(3))
    a3 = np.asarray(out["x3d"]).reshape(x3.shape)
    a2 = np.asarray(out["x2d"]).reshape(x2.shape)
    assert np.abs(a3 - x3).max() > 0.1  # it did augment
    np.testing.assert_allclose(a2, a3[..., :2] * f, atol=1e-5)
    # unpaired (as before): unrelated draws, the projection is lost
    geometry["x2d"] = dataclasses.replace(geometry["x2d"], pair=None)
    out = jax.jit(augment.make_augment(augment.AugmentConfig(ops=ops, rotate=0.5, scale=0.3, shear=0.3), geometry))(
        batch, jax.random.key(3)
    )
    assert (
        np.abs(np.asarray(out["x2d"]).reshape(x2.shape) - np.asarray(out["x3d"]).reshape(x3.shape)[..., :2] * f).max()
        > 0.1
    )


def test_pairs_finds_the_projection_and_ignores_unrelated_streams():
    x3, _ = _points(3)
    flat3 = x3.reshape(-1, 25 * 3)
    shapes = {"x3d": (1, 25, 3), "x2d": (1, 25, 2), "other": (1, 25, 2)}
    vals = {
        "x3d": flat3,
        "x2d": (x3[..., :2] * [1, -1]).reshape(-1, 50),
        "other": np.random.default_rng(9).normal(size=(len(flat3), 50)),
    }
    assert augment.pairs(shapes, vals) == {"x2d": ("x3d", (1.0, -1.0))}


@pytest.mark.parametrize("pairing", ["projected", "independent"])
def test_the_training_cli_pairs_the_2d_stream_with_its_3d_stream_unless_told_not_to(tiny_dataset, pairing):
    """--augment_pairing: the run's augmentation keeps x2d the projection of the augmented x3d (the tiny set's x2d is
    x3d's x, y), or, 'independent', draws each stream's own transform."""
    from experiments import configs
    from jaxgest.data import pipeline
    from jaxgest.training import loop

    p = argparse.ArgumentParser()
    configs.add_flags(p)
    flags = ["--data", str(tiny_dataset), "--model", "hallucination", "--augment", "rotate,scale"]
    exp = configs.build(p.parse_args([*flags, "--augment_pairing", pairing]))
    assert exp.train.augment.paired == (pairing == "projected")
    data_cfg = dataclasses.replace(exp.data, center="none", scale=False, standardize=False)
    data = pipeline.prepare_data(data_cfg, standardize_train=False)
    fn = loop.augmentation(exp.train, data, ("x2d", "x3d"))
    x3 = data.train["x3d"].values[: B * T].reshape(B, T, -1)
    batch = {"x3d": jnp.asarray(x3), "x2d": jnp.asarray(data.train["x2d"].values[: B * T].reshape(B, T, -1))}
    out = jax.jit(fn)({**batch, "mask": jnp.ones((B, T))}, jax.random.key(1))
    a3 = np.asarray(out["x3d"]).reshape(B, T, -1, 3)
    a2 = np.asarray(out["x2d"]).reshape(B, T, -1, 2)
    assert np.abs(a3 - x3.reshape(a3.shape)).max() > 0.01  # it did augment
    gap = np.abs(a2 - a3[..., :2]).max()
    assert gap < 1e-5 if pairing == "projected" else gap > 0.01
