"""Program transformations on jaxprs: convolutions a vmap batches as K plain ones, and output dependencies.

Both follow nested jits exactly. ``unroll_convolutions`` changes how a surrounding ``jax.vmap``
batches convolutions (speed, never values); ``tainted_outputs`` tells which outputs of a traced
function depend on which inputs (the sweep uses it to find what every setting shares).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp


def _unrolled_conv(params: dict[str, Any]) -> Callable:
    """conv_general_dilated whose vmap over (inputs, kernels) is K plain convolutions, not one grouped one."""
    from jax.custom_batching import custom_vmap

    plain = lambda lhs, rhs: jax.lax.conv_general_dilated_p.bind(lhs, rhs, **params)
    conv = custom_vmap(plain)

    @conv.def_vmap
    def rule(axis_size, in_batched, lhs, rhs):
        lhs_b, rhs_b = in_batched
        if lhs_b and rhs_b:
            return jnp.stack([plain(lhs[i], rhs[i]) for i in range(axis_size)]), True
        # one side shared (e.g. the first layer reads the shared batch): XLA's rule folds K into N or O, which is fast
        return jax.vmap(plain, in_axes=(0 if lhs_b else None, 0 if rhs_b else None))(lhs, rhs), True

    return conv


def _eval_unrolling_convs(jaxpr, consts, *args) -> list[Any]:
    """Evaluate a jaxpr, binding every convolution (also inside nested jits) through ``_unrolled_conv``."""
    from jax.extend import core

    env: dict[Any, Any] = {}
    read = lambda v: v.val if isinstance(v, core.Literal) else env[v]
    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        if eqn.primitive is jax.lax.conv_general_dilated_p:
            outvals = [_unrolled_conv(eqn.params)(*invals)]
        elif eqn.primitive.name in ("jit", "pjit"):
            inner = eqn.params["jaxpr"]
            outvals = _eval_unrolling_convs(inner.jaxpr, inner.consts, *invals)
        else:  # other higher-order primitives (scan, cond, custom_jvp) keep XLA's batching for what they hold
            with eqn.ctx.manager:
                outvals = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(eqn.params))
            outvals = outvals if eqn.primitive.multiple_results else [outvals]
        env.update(zip(eqn.outvars, outvals))
    return [read(v) for v in jaxpr.outvars]


def unroll_convolutions(fn: Callable) -> Callable:
    """``fn`` with the same values, whose convolutions a surrounding ``jax.vmap`` batches as K plain ones.

    Vmapping a convolution over inputs *and* kernels gives one grouped convolution
    (feature_group_count=K), which XLA:CPU runs 1.4-3x slower than K separate convolutions
    (measured on the Res-TCN's layer shapes, forward and both gradients). The gradient is taken
    inside ``fn`` (the train step), so the traced program already holds every backward
    convolution and this rewrite covers them too.
    """

    def wrapped(*args):
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        out = _eval_unrolling_convs(closed.jaxpr, closed.consts, *jax.tree_util.tree_leaves(args))
        return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(out_shape), out)

    return wrapped


def tainted_outputs(jaxpr, tainted_in: Sequence[bool]) -> list[bool]:
    """Which outputs of ``jaxpr`` depend on the inputs flagged in ``tainted_in`` (nested jits followed exactly;
    any other primitive conservatively makes all its outputs depend on each of its inputs)."""
    from jax.extend import core

    hit = lambda v: not isinstance(v, core.Literal) and v in tainted
    tainted = {v for v, t in zip(jaxpr.invars, tainted_in) if t}
    for eqn in jaxpr.eqns:
        ins = [hit(v) for v in eqn.invars]
        if not any(ins):
            continue
        if eqn.primitive.name in ("jit", "pjit"):
            outs = tainted_outputs(eqn.params["jaxpr"].jaxpr, ins)
        else:
            outs = [True] * len(eqn.outvars)
        tainted.update(v for v, t in zip(eqn.outvars, outs) if t)
    return [hit(v) for v in jaxpr.outvars]
