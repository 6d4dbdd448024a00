"""Res-TCN: the pinned architecture, masking, capture layers, the split-residual option."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgest.models import res_tcn


def _count(features, classes, **kw):
    model = res_tcn.ResTCN(res_tcn.ResTCNConfig(num_classes=classes, **kw))
    shapes = jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros((1, 300, features)), jnp.ones((1, 300))))
    return res_tcn.count_params(shapes["params"]), shapes


def test_parameter_count_is_pinned():
    assert _count(150, 60)[0] == 1_874_492  # NTU 3D: 2 bodies x 25 joints x xyz, 60 classes
    assert _count(100, 9)[0] == 1_835_785  # 2D, the 9 helicopter signals


def test_architecture_layers():
    _, shapes = _count(150, 60)
    p = shapes["params"]
    assert p["stem"]["kernel"].shape == (8, 150, 64)
    assert [p[f"unit{i}"]["conv"]["kernel"].shape[-1] for i in range(9)] == [64, 64, 64, 128, 128, 128, 256, 256, 256]
    assert {i for i in range(9) if "shortcut" in p[f"unit{i}"]} == {3, 6}  # 1x1 convs where channels change
    assert p["unit3"]["shortcut"]["kernel"].shape == (1, 64, 128)
    assert shapes["batch_stats"]["bn"]["mean"].shape == (256,)


def test_l1_covers_conv_kernels_only():
    _, shapes = _count(150, 60)
    mask = res_tcn.l1_mask(shapes["params"])
    flat = jax.tree_util.tree_leaves_with_path(mask)
    chosen = {jax.tree_util.keystr(k) for k, v in flat if v}
    assert len(chosen) == 1 + 9 + 2  # stem, 9 unit convs, 2 shortcuts
    assert not any("bias" in c or "head" in c or "bn" in c for c in chosen)


@pytest.fixture(scope="module")
def small():
    cfg = res_tcn.ResTCNConfig(num_classes=5, stem_filters=8, units=((8, 1), (16, 2), (16, 1), (32, 2)))
    model = res_tcn.ResTCN(cfg)
    x = jax.random.normal(jax.random.key(1), (3, 37, 6))
    variables = model.init(jax.random.key(0), x, jnp.ones((3, 37)))
    return model, variables, x


def test_padding_does_not_change_outputs(small):
    model, variables, x = small
    lengths = jnp.array([[20], [37], [9]])
    mask = (jnp.arange(37)[None] < lengths).astype(jnp.float32)
    ref = model.apply(variables, x, mask)
    for extra in (1, 2, 11):  # odd and even padding: stride-2 alignment must not matter
        xp = jnp.concatenate([x, 5 * jnp.ones((3, extra, 6))], 1)  # garbage in padded frames
        mp = jnp.concatenate([mask, jnp.zeros((3, extra))], 1)
        np.testing.assert_allclose(model.apply(variables, xp, mp), ref, atol=1e-5)
    # and garbage inside the padded region of the original length is ignored as well
    xg = jnp.where(mask[..., None] > 0, x, 100.0)
    np.testing.assert_allclose(model.apply(variables, xg, mask), ref, atol=1e-5)
    # a length-9 sequence on its own gives the same logits as inside the padded batch
    alone = model.apply(variables, x[2:3, :9], jnp.ones((1, 9)))
    np.testing.assert_allclose(alone, ref[2:3], atol=1e-5)


def test_training_batch_stats_ignore_padding(small):
    model, variables, x = small
    mask = (jnp.arange(37)[None] < jnp.array([[20], [37], [9]])).astype(jnp.float32)
    run = lambda xx, mm: model.apply(
        variables, xx, mm, train=True, mutable=["batch_stats"], rngs={"dropout": jax.random.key(0)}
    )
    (_, a) = run(x, mask)
    (_, b) = run(jnp.where(mask[..., None] > 0, x, -50.0), mask)
    for u, v in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_allclose(u, v, atol=1e-5)


def test_capture_layers(small):
    model, variables, x = small
    mask = jnp.ones((3, 37))
    logits, (act, m) = model.apply(variables, x, mask, capture="final")
    assert logits.shape == (3, 5) and act.shape == (3, 10, 32) and m.shape == (3, 10)  # T/4 after two stride-2 units
    _, (act1, _) = model.apply(variables, x, mask, capture="unit1")
    assert act1.shape == (3, 19, 16)
    with pytest.raises(ValueError, match="not in"):
        model.apply(variables, x, mask, capture="unit9")


def test_split_residual_option():
    cfg = res_tcn.ResTCNConfig(num_classes=5, stem_filters=8, units=((8, 1), (16, 2)), split_residual=True)
    model = res_tcn.ResTCN(cfg)
    v = model.init(jax.random.key(0), jnp.zeros((1, 12, 6)), jnp.ones((1, 12)))
    assert v["params"]["unit1"]["conv_a"]["kernel"].shape == (8, 8, 8)
    assert v["params"]["unit1"]["conv_b"]["kernel"].shape == (8, 8, 8)
    assert model.apply(v, jnp.ones((2, 12, 6)), jnp.ones((2, 12))).shape == (2, 5)


def test_bfloat16_compute_keeps_float32_params():
    cfg = res_tcn.ResTCNConfig(num_classes=5, stem_filters=8, units=((8, 1), (16, 2)), dtype="bfloat16")
    model = res_tcn.ResTCN(cfg)
    v = model.init(jax.random.key(0), jnp.zeros((1, 12, 6)), jnp.ones((1, 12)))
    assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(v["params"]))
    out = model.apply(v, jnp.ones((2, 12, 6)), jnp.ones((2, 12)))
    assert out.dtype == jnp.float32 and bool(jnp.isfinite(out).all())
