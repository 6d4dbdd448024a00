"""LSTM for online recognition: per-frame logits, the same parameters run a whole batch or one frame.

Per layer, the input projection of every frame is one (B*T, F) x (F, 4H) matmul outside the
time loop; only the recurrent (B, H) x (H, 4H) product and the gate arithmetic run inside
``lax.scan``. Variable length is handled with the frame mask: at a frame whose mask is 0
the carry is kept unchanged (and so is the output), so padded frames never affect valid
outputs, and a missing frame in the middle of a stream is simply "state carried".

Registered as ``lstm`` (the interface of ``jaxgest.models.base``): ``LSTMConfig``, ``LSTM(config)``
with ``__call__(x_BTF, mask_BT, *, train)``, its flags, and ``task``. Streaming adds
``initial_carry(batch)`` and ``step(carry, x_BF) -> (carry, logits_BK)``
(call through ``model.apply(variables, ..., method="step")``), used by ``jaxgest.serving.streaming``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from jaxgest.errors import UserError
from jaxgest.models import base, losses
from jaxgest.models.lstm_spec import FLAGS, NAME, STREAMS, TRAIN_DEFAULTS  # noqa: F401 (the registry interface)
from jaxgest.models.task import Task, count_params  # noqa: F401 (count_params: the model's API)

# Per layer (h_BH, c_BH); a tuple over layers.
Carry = tuple[tuple[jax.Array, jax.Array], ...]


@dataclasses.dataclass(frozen=True)
class LSTMConfig:
    """LSTM hyperparameters; defaults are the thesis's online recogniser (1 x 128, 9 classes)."""

    num_classes: int = 9
    hidden: int = 128
    layers: int = 1
    dropout: float = 0.0  # between layers and before the head, training only
    forget_bias: float = 1.0  # initial forget-gate bias: remember by default early in training
    unroll: int = 1  # lax.scan unroll factor (speed only; results are the same)
    dtype: str = "float32"  # compute dtype of the matmuls; the carry and gates stay float32


# Gates travel as four separate (..., H) arrays, never as slices of one (..., 4H) array:
# XLA:CPU does not vectorise a loop fusion that reads several slices of one operand, which
# made the gate arithmetic inside the time loop ~10x slower than the same work outside it.
Gates = tuple[jax.Array, jax.Array, jax.Array, jax.Array]


def split_gates(z_N4H: jax.Array) -> Gates:
    """(..., 4H) -> four (..., H) arrays in PyTorch's gate order i, f, g, o."""
    return tuple(jnp.split(z_N4H, 4, axis=-1))


def lstm_gates(w4_HH: Gates, xw: Gates, h_BH: jax.Array) -> Gates:
    """Activated gates sigmoid(i), sigmoid(f), tanh(g), sigmoid(o) from the input projection and h."""
    hw = [jnp.dot(h_BH.astype(w.dtype), w, preferred_element_type=jnp.float32) for w in w4_HH]
    i, f, g, o = (x.astype(jnp.float32) + r for x, r in zip(xw, hw))
    return jax.nn.sigmoid(i), jax.nn.sigmoid(f), jnp.tanh(g), jax.nn.sigmoid(o)


def lstm_update(gates: Gates, c_BH: jax.Array) -> tuple[jax.Array, jax.Array]:
    """New (h, c) from activated gates and the previous cell state."""
    i, f, g, o = gates
    c_BH = f * c_BH + i * g
    return o * jnp.tanh(c_BH), c_BH


def lstm_cell(w4_HH: Gates, xw: Gates, h_BH: jax.Array, c_BH: jax.Array) -> tuple[jax.Array, jax.Array]:
    """One LSTM step given the per-gate recurrent kernels and input projections ``x @ W_in + b``."""
    return lstm_update(lstm_gates(w4_HH, xw, h_BH), c_BH)


def _forward(w4_HH: Gates, xw: Gates, m_TB, h0_BH, c0_BH, unroll):
    """The masked recurrence over time-major (T, B, H) gate inputs; also what the backward pass needs."""

    def body(carry, inputs):
        h, c = carry
        xw_t, m_B = inputs
        gates = lstm_gates(w4_HH, xw_t, h)
        h_new, c_new = lstm_update(gates, c)
        keep = m_B[:, None] > 0
        h, c = jnp.where(keep, h_new, h), jnp.where(keep, c_new, c)
        return (h, c), (h, c, gates)

    (h_T, c_T), (h_TBH, c_TBH, gates_T) = jax.lax.scan(body, (h0_BH, c0_BH), (xw, m_TB), unroll=unroll)
    return (h_TBH, h_T, c_T), (h_TBH, c_TBH, gates_T)


@functools.partial(jax.custom_vjp, nondiff_argnums=(5,))
def _recurrence(w4_HH, xw, m_TB, h0_BH, c0_BH, unroll):
    return _forward(w4_HH, xw, m_TB, h0_BH, c0_BH, unroll)[0]


def _recurrence_fwd(w4_HH, xw, m_TB, h0_BH, c0_BH, unroll):
    out, (h_TBH, c_TBH, gates) = _forward(w4_HH, xw, m_TB, h0_BH, c0_BH, unroll)
    return out, (w4_HH, m_TB, h0_BH, c0_BH, h_TBH, c_TBH, gates)


def _recurrence_bwd(unroll, res, cotangents):
    w4_HH, m_TB, h0_BH, c0_BH, h_TBH, c_TBH, gates = res
    dh_TBH, dh_T, dc_T = cotangents
    w4_T = tuple(w.T for w in w4_HH)
    c_prev = jnp.concatenate([c0_BH[None], c_TBH[:-1]], 0)

    def body(carry, inputs):
        dh_next, dc_next = carry
        dout, m_B, c0, c1, (i, f, g, o) = inputs
        m = m_B[:, None].astype(jnp.float32)
        tc = jnp.tanh(c1)  # recomputed: cheaper than a stored (T, B, H) residual (exact at valid frames)
        dh = dout + dh_next
        dc = dc_next + dh * o * (1 - tc * tc)
        dz = (m * dc * g * i * (1 - i), m * dc * c0 * f * (1 - f), m * dc * i * (1 - g * g), m * dh * tc * o * (1 - o))
        dh_prev = (1 - m) * dh
        for d, w in zip(dz, w4_T):
            dh_prev = dh_prev + jnp.dot(d.astype(w.dtype), w, preferred_element_type=jnp.float32)
        dc_prev = m * dc * f + (1 - m) * dc_next
        return (dh_prev, dc_prev), dz

    (dh0, dc0), dz = jax.lax.scan(
        body,
        (dh_T.astype(jnp.float32), dc_T.astype(jnp.float32)),
        (dh_TBH, m_TB, c_prev, c_TBH, gates),
        reverse=True,
        unroll=unroll,
    )
    h_prev = jnp.concatenate([h0_BH[None], h_TBH[:-1]], 0)
    # the recurrent kernels' gradients: one (H, T*B) x (T*B, H) matmul per gate, outside the loop
    dw4 = tuple(
        jnp.einsum("tbh,tbg->hg", h_prev, d, preferred_element_type=jnp.float32).astype(w.dtype)
        for d, w in zip(dz, w4_HH)
    )
    dxw = tuple(d.astype(x.dtype) for d, x in zip(dz, gates))
    return dw4, dxw, jnp.zeros_like(m_TB), dh0, dc0


_recurrence.defvjp(_recurrence_fwd, _recurrence_bwd)


def recurrence(w4_HH: Gates, xw: Gates, m_TB: jax.Array, h0_BH: jax.Array, c0_BH: jax.Array, unroll: int = 1):
    """Masked LSTM recurrence over time-major inputs: (h_TBH at every frame, final h_BH, final c_BH).

    At a frame with mask 0 the carry is kept. The hand-written backward pass keeps only the
    per-frame (B, 4H) x (4H, H) product inside its scan; the recurrent kernel's gradient is
    one matmul over all T*B rows after it, instead of T small ones inside the loop.
    """
    return _recurrence(tuple(w4_HH), tuple(xw), m_TB, h0_BH, c0_BH, unroll)


def _bias_init(hidden: int, forget_bias: float):
    def init(key, shape, dtype=jnp.float32):
        return jnp.zeros(shape, dtype).at[hidden : 2 * hidden].set(forget_bias)

    return init


class Projection(nn.Module):
    """The input projection ``x @ kernel + bias`` (kernel (F, 4H)), computed gate by gate."""

    hidden: int
    forget_bias: float = 1.0
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x_NF: jax.Array) -> Gates:
        """(..., F) -> four (..., H) float32 arrays: one dot per gate, so no (..., 4H) array is sliced."""
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (x_NF.shape[-1], 4 * self.hidden))
        bias = self.param("bias", _bias_init(self.hidden, self.forget_bias), (4 * self.hidden,))
        dtype = jnp.dtype(self.dtype)
        x = x_NF.astype(dtype)
        return tuple(
            jnp.dot(x, k.astype(dtype), preferred_element_type=jnp.float32) + b
            for k, b in zip(split_gates(kernel), split_gates(bias))
        )


class LSTMLayer(nn.Module):
    """One recurrent layer: input kernel + bias (F, 4H), recurrent kernel (H, 4H); gate order i, f, g, o."""

    hidden: int
    forget_bias: float = 1.0
    dtype: str = "float32"

    def setup(self):
        h = self.hidden
        self.input = Projection(h, self.forget_bias, self.dtype)
        self.recurrent = self.param("recurrent", nn.initializers.orthogonal(), (h, 4 * h))

    def project(self, x_NF: jax.Array) -> Gates:
        """Input projection of every frame at once: (..., F) -> four (..., H) float32 arrays."""
        return self.input(x_NF)

    def kernel(self) -> Gates:
        """The recurrent kernel per gate, four (H, H), in the compute dtype."""
        return split_gates(self.recurrent.astype(jnp.dtype(self.dtype)))

    def scan(self, xw: Gates, mask_TB: jax.Array, carry: tuple[jax.Array, jax.Array], unroll: int):
        """The recurrence over time-major inputs: (h_TBH at every frame, final (h, c))."""
        unroll = max(1, min(unroll, mask_TB.shape[0]))
        h_TBH, h_BH, c_BH = recurrence(self.kernel(), xw, mask_TB, *carry, unroll)
        return h_TBH, (h_BH, c_BH)


class LSTM(nn.Module):
    """LSTM classifier: (B, T, F) frames and a (B, T) mask -> (B, T, K) per-frame logits."""

    config: LSTMConfig

    def setup(self):
        cfg = self.config
        if cfg.layers < 1 or cfg.hidden < 1:
            raise UserError(f"LSTM needs layers >= 1 and hidden >= 1, got {cfg.layers} x {cfg.hidden}")
        self.layer = [LSTMLayer(cfg.hidden, cfg.forget_bias, cfg.dtype) for _ in range(cfg.layers)]
        self.head = nn.Dense(cfg.num_classes, dtype=jnp.dtype(cfg.dtype))
        self.drop = nn.Dropout(cfg.dropout)

    def initial_carry(self, batch: int) -> Carry:
        """All-zero state for ``batch`` streams."""
        z = jnp.zeros((batch, self.config.hidden), jnp.float32)
        return tuple((z, z) for _ in range(self.config.layers))

    def __call__(self, x_BTF: jax.Array, mask_BT: jax.Array, *, train: bool = False) -> jax.Array:
        """Per-frame logits; frames with mask 0 repeat the previous frame's output."""
        cfg = self.config
        # time-major inside: the transposes touch the narrow (F and K wide) tensors only
        mask_TB = jnp.swapaxes(mask_BT, 0, 1).astype(jnp.float32)
        h = jnp.swapaxes(x_BTF, 0, 1).astype(jnp.dtype(cfg.dtype))
        carry = self.initial_carry(x_BTF.shape[0])
        for layer, cell in enumerate(self.layer):
            if layer:
                h = self.drop(h, deterministic=not train)
            h, _ = cell.scan(cell.project(h), mask_TB, carry[layer], cfg.unroll)
        h = self.drop(h, deterministic=not train)
        logits_TBK = self.head(h.astype(jnp.dtype(cfg.dtype))).astype(jnp.float32)
        return jnp.swapaxes(logits_TBK, 0, 1)

    def step(self, carry: Carry, x_BF: jax.Array) -> tuple[Carry, jax.Array]:
        """One frame for every stream: the same arithmetic as one iteration of ``__call__``."""
        cfg = self.config
        h = x_BF.astype(jnp.dtype(cfg.dtype))
        new = []
        for layer, cell in enumerate(self.layer):
            h, c = lstm_cell(cell.kernel(), cell.project(h), *carry[layer])
            new.append((h, c))
        return tuple(new), self.head(h.astype(jnp.dtype(cfg.dtype))).astype(jnp.float32)


# --------------------------------------------------------------------------- predictions


def last_frame_logits(logits_BTK: jax.Array, mask_BT: jax.Array) -> jax.Array:
    """(B, K) logits at each sequence's last valid frame (frame 0 for an empty sequence)."""
    last_B = jnp.maximum(jnp.round(mask_BT.sum(1)).astype(jnp.int32) - 1, 0)
    return jnp.take_along_axis(logits_BTK, last_B[:, None, None], axis=1)[:, 0]


def majority_vote(logits_BTK: jax.Array, mask_BT: jax.Array) -> jax.Array:
    """(B,) class predicted at the most valid frames (the lowest class index on a tie)."""
    votes_BTK = jax.nn.one_hot(logits_BTK.argmax(-1), logits_BTK.shape[-1]) * mask_BT[..., None]
    return votes_BTK.sum(1).argmax(-1)


def frame_correct(logits_BTK: jax.Array, labels_B: jax.Array, mask_BT: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per sequence: (correctly classified valid frames, valid frames), both (B,) float32."""
    mask_BT = mask_BT.astype(jnp.float32)
    labels_BT = labels_B if labels_B.ndim == 2 else labels_B[:, None]  # per-frame labels (streams) or the sequence's
    hit_BT = (logits_BTK.argmax(-1) == labels_BT).astype(jnp.float32)
    return (hit_BT * mask_BT).sum(1), mask_BT.sum(1)


# --------------------------------------------------------------------------- registry interface

# NAME, STREAMS, FLAGS, TRAIN_DEFAULTS: jaxgest.models.lstm_spec (what the CLIs read without JAX); config_from_dict,
# train_defaults (the spec's: Adam 1e-3, crop start) and predictor (the per-frame softmax: a sequence's answer is its
# last valid frame): the base's
FRAME_LABELS = "frame_label"  # jaxgest.data.streams.FRAME_LABELS: per-frame one-hot labels of a stream dataset
Config = LSTMConfig
Model = LSTM


def build(
    options: dict[str, Any],
    *,
    num_classes: int,
    streams: tuple[str, ...],
    freeze: tuple[str, ...] | None = None,
    frame_shapes: dict[str, tuple[int, ...]] | None = None,
) -> Task:
    """The Task of the flags' values (``FLAGS`` names) on the first of ``streams`` (any stream:
    frames flattened to F)."""
    cfg = LSTMConfig(
        num_classes=num_classes,
        hidden=options["hidden"],
        layers=options["layers"],
        dropout=options["dropout"],
        dtype=options["dtype"],
    )
    return task(cfg, streams)


def task(config: LSTMConfig, streams: str | tuple[str, ...] = STREAMS, weights: Any = None) -> Task:
    """LSTM on one stream: per-frame cross-entropy against the sequence label over valid frames.

    Predictions: ``last`` (last valid frame, what a stream reports at its end; the primary),
    ``majority`` (vote over valid frames) and ``frame`` (per-frame accuracy, through the
    ``frame/correct`` and ``frame/count`` sums that ``jaxgest.training.loop.evaluate`` pools over frames).
    """
    streams = (streams,) if isinstance(streams, str) else tuple(streams)
    if len(streams) == 2 and streams[1] == FRAME_LABELS:  # a stream dataset (data_prep.streams): labels per frame
        streams = streams[:1]
    if len(streams) != 1:
        raise UserError(
            f"the LSTM reads one stream (its frames are flattened to F), plus optionally {FRAME_LABELS} "
            f"(per-frame labels), got {','.join(streams)}"
        )

    def targets(batch):
        """(B, T) per-frame labels where the batch has them (the argmax of the one-hot, standardised or not),
        else (B,)."""
        return batch[FRAME_LABELS].argmax(-1).astype(jnp.int32) if FRAME_LABELS in batch else batch["label"]

    def loss_fn(logits_BTK, batch, params, weights):
        mask_BT = batch["mask"]
        ce = losses.frame_cross_entropy(logits_BTK, targets(batch), mask_BT)
        correct_B, count_B = frame_correct(logits_BTK, targets(batch), mask_BT)
        return ce, {"ce": ce, "accuracy": correct_B.sum() / jnp.maximum(count_B.sum(), 1.0)}

    def predict_fn(logits_BTK, batch):
        mask_BT = batch["mask"]
        correct_B, count_B = frame_correct(logits_BTK, targets(batch), mask_BT)
        return {
            "last": last_frame_logits(logits_BTK, mask_BT).argmax(-1),
            "majority": majority_vote(logits_BTK, mask_BT),
            "frame/correct": correct_B,
            "frame/count": count_B,
        }

    return Task(
        name=NAME,
        model=LSTM(config),
        streams=streams,
        loss_fn=loss_fn,
        predict_fn=predict_fn,
        primary="last",
        weights={},
        config=config,
        scores_fn=lambda logits_BTK, batch: jax.nn.softmax(
            last_frame_logits(logits_BTK, batch["mask"]).astype(jnp.float32), axis=-1
        ),
    )


__getattr__ = base.supply(__name__)  # the rest of the contract (jaxgest.models.base)
