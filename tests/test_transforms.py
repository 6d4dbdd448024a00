"""jaxgest.training.jaxpr_rewrites: the convolution rewrite changes speed, never values;
dependencies follow nested jits."""

import jax
import jax.numpy as jnp
import numpy as np

from jaxgest.training import jaxpr_rewrites as transforms


def test_unrolled_convolutions_equal_vmapped_ones():
    """The sweep's conv rewrite changes how K convolutions run, not what they compute (forward and gradients)."""
    x = jax.random.normal(jax.random.key(0), (3, 2, 9, 4))  # K, B, T, C
    w = jax.random.normal(jax.random.key(1), (3, 5, 4, 6))  # K, width, C, O

    def f(x, w, scale):  # forward, input-gradient and kernel-gradient convolutions (stride 2)
        def loss(x, w):
            y = jax.lax.conv_general_dilated(x, w, (2,), "SAME", dimension_numbers=("NWC", "WIO", "NWC"))
            return scale * (jax.nn.relu(y) ** 2).sum()

        return jax.value_and_grad(loss, argnums=(0, 1))(x, w)

    want = jax.jit(jax.vmap(f, in_axes=(0, 0, None)))(x, w, 2.0)
    got = jax.jit(jax.vmap(transforms.unroll_convolutions(f), in_axes=(0, 0, None)))(x, w, 2.0)
    for a, b in zip(jax.tree_util.tree_leaves(want), jax.tree_util.tree_leaves(got)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
    shared = jax.jit(jax.vmap(transforms.unroll_convolutions(f), in_axes=(None, 0, None)))(
        x[0], w, 2.0
    )  # shared input: XLA's rule
    np.testing.assert_allclose(shared[0], jax.jit(jax.vmap(f, in_axes=(None, 0, None)))(x[0], w, 2.0)[0], rtol=1e-5)
    jaxpr = str(jax.make_jaxpr(jax.vmap(transforms.unroll_convolutions(f), in_axes=(0, 0, None)))(x, w, 2.0))
    assert "feature_group_count=3" not in jaxpr and jaxpr.count("conv_general_dilated") == 3 * 3  # 3 convs x K


def test_tainted_outputs_follows_nested_jits_exactly():
    """The sweep shares a frozen layer's statistics only if they do not depend on a setting's own inputs."""

    def f(a, b, c):
        inner = jax.jit(lambda x, y: (x + 1.0, y * 3.0))(b, a)
        return a * 2.0, inner[0], inner[1], c, b + jnp.sum(c)

    jaxpr = jax.make_jaxpr(f)(1.0, 2.0, jnp.ones(3)).jaxpr
    assert transforms.tainted_outputs(jaxpr, [True, False, False]) == [True, False, True, False, False]
    assert transforms.tainted_outputs(jaxpr, [False, False, True]) == [False, False, False, True, True]
