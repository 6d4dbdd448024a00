"""ST-GCN++ (Duan et al. 2022, PYSKL's "Towards Good Practices for Skeleton Action Recognition"), for (B, T, F) frames.

What each number is, from PYSKL's model code (``pyskl/models/gcns/stgcn.py``, ``utils/gcn_utils.py``)
and its ST-GCN++ configs (``configs/stgcn++/*/j.py``: ``gcn_adaptive='init'``, ``gcn_with_res=True``,
``tcn_type='mstcn'``, ``graph_cfg=dict(layout=..., mode='spatial')``):

- input: F = M*J*D per frame, read as M persons x J joints x D coordinates; first a BatchNorm over
  the J*D features whose statistics pool frames, samples and persons (``data_bn_type='VC'``, the
  default: ``BatchNorm1d(D * J)`` over ``(N*M, J*D, T)``);
- 10 blocks, channels 64 x4, 128 x3, 256 x3 (``base_channels=64``, ``ch_ratio=2``,
  ``inflate_stages=[5, 8]``), temporal stride 2 at blocks 5 and 8 (``down_stages=[5, 8]``); the
  first block has no residual;
- block = ``unit_gcn`` -> ``mstcn`` -> + residual -> ReLU. ``unit_gcn``: a 1x1 conv to 3 x C_out
  channels, one per subset of the spatial adjacency (self, inward, outward; ``jaxgest.skeleton.graphs``),
  mixed over joints by a learnable (3, J, J) adjacency initialised from the skeleton graph
  (``adaptive='init'``), BatchNorm, + a residual (identity, or 1x1 conv + BN where the channels
  change), ReLU. ``mstcn``: six branches of C_out/6 channels (the first takes the remainder):
  1x1 conv + BN + ReLU then a 3-frame temporal conv with dilation 1, 2, 3 or 4; 1x1 conv + BN +
  ReLU + 3-frame max pool; a plain strided 1x1 conv; concatenated, BN + ReLU + 1x1 conv, BN.
  The block residual: identity, or a strided 1x1 conv + BN;
- head: global average pool over frames and joints, mean over persons, Linear (``GCNHead``).

BatchNorm as PyTorch's (momentum 0.1, eps 1e-5); initialised as PYSKL's ST-GCN++ is: convs at
PyTorch's default (kernel and bias U(+-1/sqrt(fan_in))), the head normal(0.01) with zero bias.
Variable length through the frame mask, as in Res-TCN: padded frames are zeroed before every
temporal convolution (what zero padding sees past a sequence's end), excluded from every BatchNorm's
statistics, from the max pool (as -inf, PyTorch's pad value) and from the pool of the head, so a
sequence's logits do not depend on the padding after it. Temporal convolutions pad symmetrically
(PyTorch's ``padding=d``), so output frame i is centred on input frame i * stride, and the mask is
downsampled the same way.

Registered as ``stgcn`` (the interface of ``jaxgest.models.base``).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jaxgest.errors import UserError
from jaxgest.models import base, losses
from jaxgest.models.st_gcn_spec import FLAGS, NAME, STREAMS, TRAIN_DEFAULTS  # noqa: F401 (the registry interface)
from jaxgest.models.task import Task, count_params  # noqa: F401 (count_params: the model's API)
from jaxgest.skeleton import graphs, layouts

BLOCKS_DEFAULT: tuple[tuple[int, int], ...] = (
    (64, 1),
    (64, 1),
    (64, 1),
    (64, 1),
    (128, 2),
    (128, 1),
    (128, 1),
    (256, 2),
    (256, 1),
    (256, 1),
)
MSTCN_BRANCHES: tuple[tuple[str, int], ...] = (
    ("conv", 1),
    ("conv", 2),
    ("conv", 3),
    ("conv", 4),
    ("max", 0),
    ("1x1", 0),
)


@dataclasses.dataclass(frozen=True)
class STGCNConfig:
    """ST-GCN++ hyperparameters; defaults are PYSKL's for NTU-60 joints (2 persons x 25 joints x 3)."""

    num_classes: int = 60
    persons: int = 2  # M
    joints: int = 25  # J
    coords: int = 3  # D
    adjacency: tuple[tuple[tuple[float, ...], ...], ...] | None = None  # (3, J, J) initial adjacency; None: graph below
    graph: str = "NTU25"  # a layout name (jaxgest.skeleton.layouts.LAYOUTS), or "custom" with parents
    parents: tuple[int, ...] | None = None  # a custom layout's parent list
    blocks: tuple[tuple[int, int], ...] = BLOCKS_DEFAULT  # (channels, temporal stride) per block
    temporal_kernel: int = 3
    dropout: float = 0.0  # before the head (GCNHead's default)
    bn_momentum: float = 0.9  # flax convention: PyTorch's momentum 0.1
    bn_epsilon: float = 1e-5
    dtype: str = "float32"  # compute dtype ("bfloat16" on GPU); parameters stay float32

    def __post_init__(self):
        if self.persons < 1 or self.joints < 1 or self.coords < 1:
            raise UserError(
                f"ST-GCN++ needs persons, joints, coords >= 1, got {self.persons}, {self.joints}, {self.coords}"
            )
        if self.graph_adjacency().shape != (3, self.joints, self.joints):
            raise UserError(
                f"graph {self.graph!r} has {self.graph_adjacency().shape[1]} joints, the input {self.joints}"
            )

    @property
    def layer_names(self) -> tuple[str, ...]:
        """Capture layers: the pre-pool activation."""
        return ("final",)

    def activation_geometry(self, layer: str) -> tuple[int, int]:
        """(channels, total temporal stride) of the captured activation: M * J * C_last per frame."""
        stride = 1
        for _, s in self.blocks:
            stride *= s
        return self.persons * self.joints * self.blocks[-1][0], stride

    def graph_adjacency(self) -> np.ndarray:
        """(3, J, J) initial adjacency: given, or the spatial partition of the layout's graph."""
        if self.adjacency is not None:
            return np.asarray(self.adjacency, np.float32)
        graph = (
            graphs.from_parents(self.parents, "custom") if self.parents is not None else graphs.layout_graph(self.graph)
        )
        return graphs.spatial_adjacency(graph)


# PYSKL's ST-GCN++ leaves its convs at PyTorch's default (its backbone's init_weights loads a checkpoint
# or nothing): kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in)) for the kernel and U(+-1/sqrt(fan_in)) for
# the bias, fan_in = C_in x kernel; GCNHead's init_weights: normal(0.01) weights, zero bias.
_conv_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")
_head_init = nn.initializers.normal(0.01)


def _conv_bias_init(fan_in: int):
    """PyTorch's conv bias default: U(+-1/sqrt(fan_in))."""
    bound = 1.0 / float(np.sqrt(fan_in))
    return lambda key, shape, dtype=jnp.float32: jax.random.uniform(key, shape, dtype, -bound, bound)


def downsample_mask(mask_BT: jax.Array, stride: int) -> jax.Array:
    """Mask after a temporal conv of this stride: output frame i is centred on input frame i*stride."""
    return mask_BT[:, ::stride]


class _BatchNorm(nn.Module):
    """BatchNorm over the last axis with statistics of valid frames only (``mask`` broadcast to x)."""

    config: STGCNConfig

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array, *, train: bool) -> jax.Array:
        cfg = self.config
        return nn.BatchNorm(
            use_running_average=not train,
            momentum=cfg.bn_momentum,
            epsilon=cfg.bn_epsilon,
            dtype=jnp.dtype(cfg.dtype),
            name="bn",
        )(x, mask=jnp.broadcast_to(mask, x.shape).astype(bool))


class _BatchNormVariables(nn.Module):
    """``nn.BatchNorm``'s variables (same names, shapes and init) for a caller that normalises several at once."""

    features: int

    @nn.compact
    def __call__(self):
        mean = self.variable("batch_stats", "mean", lambda s: jnp.zeros(s, jnp.float32), (self.features,))
        var = self.variable("batch_stats", "var", lambda s: jnp.ones(s, jnp.float32), (self.features,))
        scale = self.param("scale", nn.initializers.ones, (self.features,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (self.features,), jnp.float32)
        return scale, bias, mean, var


class _BatchNormSlot(nn.Module):
    """``_BatchNorm``'s variables under the same path (``<name>/bn/...``), applied by ``batch_norm_many``."""

    features: int

    @nn.compact
    def __call__(self):
        return _BatchNormVariables(self.features, name="bn")()


def batch_norm_many(
    x: jax.Array, mask: jax.Array, slots: list[tuple], *, train: bool, update: bool, cfg: STGCNConfig
) -> jax.Array:
    """Several BatchNorms over consecutive channel ranges of ``x`` (the slots' widths, in order) as one: per channel
    it is ``nn.BatchNorm``'s arithmetic (statistics over valid positions, E[x^2] - E[x]^2 clipped at 0, the
    running averages updated with ``cfg.bn_momentum`` unless ``update`` is False, as while initialising), in one
    pass over ``x`` instead of one per slice. ``slots``: ``_BatchNormSlot`` results (scale, bias, mean, var)."""
    dtype = jnp.dtype(cfg.dtype)
    scale, bias = (jnp.concatenate([slot[i] for slot in slots]) for i in (0, 1))
    if train:
        xf = x.astype(jnp.promote_types(dtype, jnp.float32))
        where = jnp.broadcast_to(mask, x.shape).astype(bool)
        axes = tuple(range(x.ndim - 1))
        mean, mean2 = xf.mean(axes, where=where), (xf * xf).mean(axes, where=where)
        var = jnp.maximum(0.0, mean2 - mean * mean)
        if update:
            start = 0
            for _, _, ra_mean, ra_var in slots:
                width = ra_mean.value.shape[0]
                m, v = mean[start : start + width], var[start : start + width]
                ra_mean.value = cfg.bn_momentum * ra_mean.value + (1 - cfg.bn_momentum) * m
                ra_var.value = cfg.bn_momentum * ra_var.value + (1 - cfg.bn_momentum) * v
                start += width
    else:
        mean, var = (jnp.concatenate([slot[i].value for slot in slots]) for i in (2, 3))
    y = (x - mean) * (jax.lax.rsqrt(var + cfg.bn_epsilon) * scale) + bias
    return y.astype(dtype)


FUSED_BRANCH_BN = True  # the temporal module's five branch BatchNorms as one (batch_norm_many); False: one each


def temporal_conv(x_NTVC: jax.Array, kernel_KT11IO: jax.Array, stride: int = 1, dilation: int = 1) -> jax.Array:
    """A (kernel, 1) convolution over (frames, joints) with PyTorch's symmetric padding, as matmuls over channels.

    Equal to ``lax.conv_general_dilated`` (NHWC, HWIO) with that padding, stride and dilation in time; written as
    one matmul (a 1x1 conv, or the kernel's taps stacked on the channel axis, im2col), because XLA:CPU lowers a
    convolution's filter gradient as a convolution whose window spans all frames and joints, at about 0.5 GFLOP/s
    (docs/ST_GCN.md, "Speed on CPU")."""
    taps, _, cin, cout = kernel_KT11IO.shape
    t_out = (x_NTVC.shape[1] - 1) // stride + 1
    if taps == 1:
        return x_NTVC[:, ::stride] @ kernel_KT11IO[0, 0]
    pad = (taps - 1) * dilation // 2
    xp = jnp.pad(x_NTVC, ((0, 0), (pad, pad), (0, 0), (0, 0)))
    cols = jnp.concatenate(
        [xp[:, i * dilation : i * dilation + (t_out - 1) * stride + 1 : stride] for i in range(taps)], -1
    )
    return cols @ kernel_KT11IO.reshape(taps * cin, cout)


def max_pool3(h_NTVC: jax.Array, stride: int) -> jax.Array:
    """A 3-frame max pool over time, padding one frame each side with -inf
    (PyTorch's ``MaxPool2d((3, 1), padding=(1, 0))``).

    As two ``where`` selections rather than ``nn.max_pool``, whose gradient (XLA's select-and-scatter) is slow on
    CPU; ties go to the earliest frame of the window, as select-and-scatter's."""
    t_out = (h_NTVC.shape[1] - 1) // stride + 1
    hp = jnp.pad(h_NTVC, ((0, 0), (1, 1), (0, 0), (0, 0)), constant_values=-jnp.inf)
    a, b, c = (hp[:, i : i + (t_out - 1) * stride + 1 : stride] for i in range(3))
    ab = jnp.where(a >= b, a, b)
    return jnp.where(ab >= c, ab, c)


def mix_joints(y_NTVKC: jax.Array, a_KVW: jax.Array) -> jax.Array:
    """``sum_k sum_v y[n, t, v, k, c] A[k, v, w]``: the K subsets' joint mixing as one dot (the reference order)."""
    return jnp.einsum("ntvkc,kvw->ntwc", y_NTVKC, a_KVW)


BATCHED_MIX_MIN_CHANNELS = 16  # below it (the 3 coordinates of block 0) the plain einsum measured faster


def mix_rows(x_NTVC: jax.Array, m_RV: jax.Array) -> jax.Array:
    """``out[n, t, r, c] = sum_v m[r, v] x[n, t, v, c]``: one small matrix applied to every frame's (V, C) slice.

    A batched dot over the N x T frames with ``m`` broadcast to each, rather than one dot over (joints) with the
    frames and channels as free dimensions: XLA:CPU lowers that one with a transpose of the input and of the result
    (the joint axis is neither major nor minor), two full copies of a block's activation in the forward pass and
    more in the backward; the batched form reads and writes (N, T, V, C) in place (docs/ST_GCN.md, "The profile")."""
    n, t, v, c = x_NTVC.shape
    m_BRV = jnp.broadcast_to(m_RV[None], (n * t, *m_RV.shape))
    out = jax.lax.dot_general(m_BRV, x_NTVC.reshape(n * t, v, c), (((2,), (1,)), ((0,), (0,))))
    return out.reshape(n, t, m_RV.shape[0], c)


def mix_first(cin: int, cout: int) -> bool:
    """Whether the graph conv mixes the joints before its 1x1 conv: the mixing's cost scales with the channels it
    sees (C_in before, C_out after; the conv's is the same either way), so before whenever C_in <= C_out (every
    layer of the default net), also on the tie, where it measured faster on CPU (docs/ST_GCN.md, "Speed on CPU")."""
    return cin <= cout


def graph_conv(
    x_NTVC: jax.Array, kernel_IKO: jax.Array, bias_KO: jax.Array, a_KVW: jax.Array, first: bool | None = None
) -> jax.Array:
    """``unit_gcn``'s core, ``sum_k A_k^T (x W_k + b_k)`` over the joints: a 1x1 conv to K x C_out channels (the
    kernel's columns subset-major, ``(C_in, K * C_out)``) then the joint mixing, or, the same sum in the other order
    (``mix_first``), the mixing of the C_in input channels then one ``(K * C_in, C_out)`` matmul, the bias mixed by
    the adjacency's column sums. ``first``: force the order (None: ``mix_first``'s). The mixing is ``mix_rows``
    (a batched dot over frames) from ``BATCHED_MIX_MIN_CHANNELS`` mixed channels, the einsum below."""
    cin, kc = kernel_IKO.shape
    k, v, w = a_KVW.shape
    cout = kc // k
    if not (mix_first(cin, cout) if first is None else first):
        y = x_NTVC @ kernel_IKO + bias_KO
        if cout < BATCHED_MIX_MIN_CHANNELS:
            return mix_joints(y.reshape(*y.shape[:-1], k, cout), a_KVW)
        y = y.reshape(*y.shape[:-2], v * k, cout)  # rows (joint, subset)
        return mix_rows(y, a_KVW.transpose(2, 1, 0).reshape(w, v * k))
    wk = kernel_IKO.reshape(cin, k, cout).transpose(1, 0, 2).reshape(k * cin, cout)
    if cin < BATCHED_MIX_MIN_CHANNELS:
        z = jnp.einsum("ntvc,kvw->ntwkc", x_NTVC, a_KVW)
    else:  # rows (joint w, subset k): (N, T, W, K, C_in) in place, the matmul's (K * C_in) rows contiguous
        z = mix_rows(x_NTVC, a_KVW.transpose(2, 0, 1).reshape(w * k, v))
    return z.reshape(*x_NTVC.shape[:2], w, k * cin) @ wk + a_KVW.sum(1).T @ bias_KO.reshape(k, cout)


def pointwise_convs(x_NTVC: jax.Array, pairs: list[tuple[jax.Array, jax.Array]]) -> list[jax.Array]:
    """Several 1x1 convs of the same input ((1, 1, C_in, C_i) kernels and biases) as one matmul, split after."""
    kernel = jnp.concatenate([k[0, 0] for k, _ in pairs], -1)
    bias = jnp.concatenate([b for _, b in pairs])
    return jnp.split(x_NTVC @ kernel + bias, np.cumsum([b.shape[0] for _, b in pairs])[:-1].tolist(), -1)


class _ConvParams(nn.Module):
    """The parameters of a (kernel, 1) ``nn.Conv`` (``kernel`` (kernel, 1, C_in, C_out), ``bias``),
    same names and init."""

    features: int
    kernel: int

    @nn.compact
    def __call__(self, cin: int) -> tuple[jax.Array, jax.Array]:
        kernel = self.param("kernel", _conv_init, (self.kernel, 1, cin, self.features), jnp.float32)
        return kernel, self.param("bias", _conv_bias_init(cin * self.kernel), (self.features,), jnp.float32)


class _ConvWeights(nn.Module):
    """``_Conv``'s parameters (same names, ``<name>/conv/{kernel,bias}``) for a caller that applies them itself."""

    features: int
    kernel: int

    @nn.compact
    def __call__(self, cin: int) -> tuple[jax.Array, jax.Array]:
        return _ConvParams(self.features, self.kernel, name="conv")(cin)


class _Conv(nn.Module):
    """A (kernel, 1) convolution over (frames, joints), stride and dilation in time, PyTorch's symmetric padding."""

    features: int
    kernel: int = 1
    stride: int = 1
    dilation: int = 1
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x_NTVC: jax.Array) -> jax.Array:
        dtype = jnp.dtype(self.dtype)
        kernel, bias = _ConvParams(self.features, self.kernel, name="conv")(x_NTVC.shape[-1])
        return temporal_conv(x_NTVC.astype(dtype), kernel.astype(dtype), self.stride, self.dilation) + bias.astype(
            dtype
        )


class _MixConv(nn.Module):
    """The graph conv's 1x1 conv to K x C_out channels (``_Conv``'s parameters and names) and its joint mixing."""

    features: int
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x_NTVC: jax.Array, a_KVW: jax.Array) -> jax.Array:
        dtype = jnp.dtype(self.dtype)
        kernel, bias = _ConvParams(self.features, 1, name="conv")(x_NTVC.shape[-1])
        return graph_conv(x_NTVC.astype(dtype), kernel[0, 0].astype(dtype), bias.astype(dtype), a_KVW.astype(dtype))


class GraphConv(nn.Module):
    """``unit_gcn``: 1x1 conv to 3 subsets, joint mixing by a learnable adjacency, BN, residual, ReLU."""

    features: int
    config: STGCNConfig

    @nn.compact
    def __call__(self, x_NTVC: jax.Array, m_NT11: jax.Array, *, train: bool) -> jax.Array:
        cfg = self.config
        a_KVW = self.param("adjacency", lambda key: jnp.asarray(cfg.graph_adjacency()))
        k = a_KVW.shape[0]
        if x_NTVC.shape[-1] == self.features:
            res = x_NTVC
        else:
            res = _BatchNorm(cfg, name="down_bn")(
                _Conv(self.features, dtype=cfg.dtype, name="down")(x_NTVC), m_NT11, train=train
            )
        y = _MixConv(self.features * k, cfg.dtype, name="conv")(x_NTVC, a_KVW)
        return nn.relu(_BatchNorm(cfg, name="bn")(y, m_NT11, train=train) + res)


class MultiScaleTCN(nn.Module):
    """``mstcn``: six temporal branches (dilations 1-4, max pool, 1x1), concatenated, BN-ReLU-1x1 conv, BN."""

    features: int
    stride: int
    config: STGCNConfig

    @nn.compact
    def __call__(self, x_NTVC: jax.Array, m_NT11: jax.Array, *, train: bool) -> jax.Array:
        cfg = self.config
        n = len(MSTCN_BRANCHES)
        mid = self.features // n
        m_out = downsample_mask(m_NT11, self.stride)
        dtype = jnp.dtype(cfg.dtype)
        widths = [self.features - mid * (n - 1) if i == 0 else mid for i in range(n)]
        # the branches' 1x1 convs on x (the strided 1x1 branch too, at stride 1) as one matmul, split after
        fused = [i for i, (kind, _) in enumerate(MSTCN_BRANCHES) if kind != "1x1" or self.stride == 1]
        pairs = [
            _ConvWeights(widths[i], 1, name=f"branch{i}_conv" if MSTCN_BRANCHES[i][0] == "1x1" else f"branch{i}_in")(
                x_NTVC.shape[-1]
            )
            for i in fused
        ]
        pairs = [(k.astype(dtype), b.astype(dtype)) for k, b in pairs]
        first = dict(zip(fused, pointwise_convs(x_NTVC.astype(dtype), pairs)))
        normed = [i for i, (kind, _) in enumerate(MSTCN_BRANCHES) if kind != "1x1"]  # 0-4, consecutive in `first`
        if FUSED_BRANCH_BN:  # one BatchNorm + ReLU pass over the five branches' channels, split after
            slots = [_BatchNormSlot(widths[i], name=f"branch{i}_bn")() for i in normed]
            h_all = batch_norm_many(
                jnp.concatenate([first[i] for i in normed], -1),
                m_NT11,
                slots,
                train=train,
                update=not self.is_initializing(),
                cfg=cfg,
            )
            split = jnp.split(nn.relu(h_all), np.cumsum([widths[i] for i in normed])[:-1].tolist(), -1)
            hidden = dict(zip(normed, split))
        outs = []
        for i, (kind, dilation) in enumerate(MSTCN_BRANCHES):
            c = widths[i]
            if kind == "1x1":
                outs.append(
                    first[i]
                    if i in first
                    else _Conv(c, stride=self.stride, dtype=cfg.dtype, name=f"branch{i}_conv")(x_NTVC)
                )
                continue
            if FUSED_BRANCH_BN:
                h = hidden[i]
            else:
                h = nn.relu(_BatchNorm(cfg, name=f"branch{i}_bn")(first[i], m_NT11, train=train))
            if kind == "conv":
                h = _Conv(c, cfg.temporal_kernel, self.stride, dilation, cfg.dtype, name=f"branch{i}_tcn")(h * m_NT11)
            else:  # padded frames never win the max (PyTorch pads max pools with -inf)
                h = jnp.where(m_NT11 > 0, h, -jnp.inf)
                h = max_pool3(h, self.stride)
                h = jnp.where(m_out > 0, h, 0.0)  # a window of padded frames only: -inf, back to the padding's zero
            outs.append(h)
        y = jnp.concatenate(outs, -1) * m_out
        y = nn.relu(_BatchNorm(cfg, name="transform_bn")(y, m_out, train=train))
        y = _Conv(self.features, dtype=cfg.dtype, name="transform")(y)
        return _BatchNorm(cfg, name="bn")(y, m_out, train=train)


class Block(nn.Module):
    """``STGCNBlock``: graph conv -> multi-scale temporal conv -> + residual -> ReLU."""

    features: int
    stride: int
    residual: bool
    config: STGCNConfig

    @nn.compact
    def __call__(self, x_NTVC: jax.Array, m_NT11: jax.Array, *, train: bool) -> jax.Array:
        cfg = self.config
        y = MultiScaleTCN(self.features, self.stride, cfg, name="tcn")(
            GraphConv(self.features, cfg, name="gcn")(x_NTVC, m_NT11, train=train) * m_NT11, m_NT11, train=train
        )
        if not self.residual:
            res = 0.0
        elif x_NTVC.shape[-1] == self.features and self.stride == 1:
            res = x_NTVC
        else:
            m_out = downsample_mask(m_NT11, self.stride)
            res = _BatchNorm(cfg, name="res_bn")(
                _Conv(self.features, stride=self.stride, dtype=cfg.dtype, name="res")(x_NTVC), m_out, train=train
            )
        return nn.relu(y + res)


class STGCN(nn.Module):
    """ST-GCN++ classifier: (B, T, F) frames (F = M*J*D) and a (B, T) mask -> (B, K) logits."""

    config: STGCNConfig

    @nn.compact
    def __call__(self, x_BTF: jax.Array, mask_BT: jax.Array, *, train: bool = False, capture: str | None = None):
        """Logits; with ``capture="final"`` also (activation (B, T', M*J*C), mask (B, T')) before the pool."""
        cfg, dtype = self.config, jnp.dtype(self.config.dtype)
        if capture not in (None, "final"):
            raise UserError(f"capture layer {capture!r}: ST-GCN++ captures 'final' only")
        b, t, f = x_BTF.shape
        m, j, d = cfg.persons, cfg.joints, cfg.coords
        if f != m * j * d:
            raise UserError(
                f"ST-GCN++ configured for {m} x {j} x {d} = {m * j * d} features per frame, the input has {f}"
            )
        mask_BT = mask_BT.astype(dtype)
        x = (x_BTF * mask_BT[..., None]).astype(dtype).reshape(b, t, m, j * d)
        x = _BatchNorm(cfg, name="data_bn")(
            x, mask_BT[..., None, None], train=train
        )  # J*D features, persons pooled ('VC')
        x = x.reshape(b, t, m, j, d).transpose(0, 2, 1, 3, 4).reshape(b * m, t, j, d)
        mask_NT11 = jnp.repeat(mask_BT, m, axis=0)[:, :, None, None]
        for i, (features, stride) in enumerate(cfg.blocks):
            x = Block(features, stride, i > 0, cfg, name=f"block{i}")(x * mask_NT11, mask_NT11, train=train)
            mask_NT11 = downsample_mask(mask_NT11, stride)
            x = x * mask_NT11
        t_out, c = x.shape[1], x.shape[-1]
        mask_out_BT = mask_NT11[::m, :, 0, 0]
        frames = jnp.maximum(mask_out_BT.sum(1), 1.0)[:, None]
        pooled_BMC = x.reshape(b, m, t_out, j, c).sum((2, 3)) / (frames[:, None] * j)
        pooled_BC = nn.Dropout(cfg.dropout, deterministic=not train)(pooled_BMC.mean(1))
        logits_BK = nn.Dense(cfg.num_classes, dtype=dtype, kernel_init=_head_init, name="head")(pooled_BC).astype(
            jnp.float32
        )
        if capture is None:
            return logits_BK
        act = x.reshape(b, m, t_out, j, c).transpose(0, 2, 1, 3, 4).reshape(b, t_out, m * j * c)
        return logits_BK, (act, mask_out_BT)


# --------------------------------------------------------------------------- registry interface

# NAME, STREAMS, FLAGS, TRAIN_DEFAULTS: jaxgest.models.st_gcn_spec (what the CLIs read without JAX);
# config_from_dict, train_defaults (the spec's) and predictor (the softmax of the logits): the base's
Config = STGCNConfig
Model = STGCN


def build(
    options: dict[str, Any],
    *,
    num_classes: int,
    streams: tuple[str, ...],
    freeze: tuple[str, ...] | None = None,
    frame_shapes: dict[str, tuple[int, ...]] | None = None,
) -> Task:
    """The Task of the flags' values; the graph and (M, J, D) from the stream's frame shape in the manifest."""
    if len(streams) != 1:
        raise UserError(f"ST-GCN++ reads one stream, got {','.join(streams)}")
    (stream,) = streams
    shape = (frame_shapes or {}).get(stream, (2, 25, 3))
    points = layouts.point_shape(stream, shape)
    if points is None:
        raise graphs.GraphError(
            f"stream {stream!r}: a graph model needs frames of (M, J, D) or (J, D) points, got {list(shape)}"
        )
    m, j, d = points
    parents = None
    if options["graph_parents"] is not None:
        parents = tuple(int(p) for p in options["graph_parents"].split(",") if p.strip())
        layout = "custom"
    elif options["graph"] == "auto":
        inferred = layouts.infer_layout(stream, j)
        if inferred is None:
            raise graphs.GraphError(
                f"stream {stream!r}: no known layout has {j} joints (known: "
                f"{', '.join(layouts.LAYOUTS)}); give the dataset's parent list (--graph_parents)"
            )
        layout = inferred.name
    else:
        layout = layouts.by_name(options["graph"]).name
    cfg = STGCNConfig(
        num_classes=num_classes,
        persons=m,
        joints=j,
        coords=d,
        graph=layout,
        parents=parents,
        dropout=options["dropout"],
        dtype=options["dtype"],
    )
    return task(cfg, streams)


def task(config: STGCNConfig, streams: str | tuple[str, ...] = STREAMS, weights: Any = None) -> Task:
    """ST-GCN++ on one stream: masked cross-entropy (weight decay comes from the optimiser)."""
    streams = (streams,) if isinstance(streams, str) else tuple(streams)
    if len(streams) != 1:
        raise UserError(f"ST-GCN++ reads one stream, got {','.join(streams)}")

    def loss_fn(logits_BK, batch, params, weights):
        ce = losses.cross_entropy(logits_BK, batch["label"], batch["weight"])
        return ce, {"ce": ce, "accuracy": losses.accuracy(logits_BK, batch["label"], batch["weight"])}

    def predict_fn(logits_BK, batch):
        return {NAME: logits_BK.argmax(-1)}

    return Task(
        name=NAME,
        model=STGCN(config),
        streams=streams,
        loss_fn=loss_fn,
        predict_fn=predict_fn,
        primary=NAME,
        weights={},
        config=config,
        scores_fn=lambda logits_BK, batch: jax.nn.softmax(logits_BK.astype(jnp.float32), axis=-1),
    )


__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
