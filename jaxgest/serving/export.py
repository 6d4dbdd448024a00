"""A trained run as ONNX graphs plus a JSON sidecar: what a JAX-free deployment ships (docs/DEPLOY.md).

    paths = export.export_run("runs/lstm", "deploy/lstm.onnx")
    # deploy/lstm.onnx        whole sequence: x (B, T, F), mask (B, T) -> probs
    # deploy/lstm.step.onnx   LSTM only: one frame x (B, F), state (L, 2, B, H) -> probs, state
    # deploy/lstm.json        classes, stream, feature function, frames, graph names
    #                         (jaxgest.serving.onnx_runtime reads it)

The graphs are written node by node with the ``onnx`` helper API from the trained parameters
(the architectures are small and fixed): Res-TCN, ST-GCN++ (its convolutions as MatMuls over channels,
the joint mixing as one Einsum), the hallucination net's 2D-only predictor (the softmax of the fused
net2d + hal logits; no 3D weight is in the file) and the LSTM, as a
``Scan`` over the masked recurrence and as one streaming step with the carried state as an
explicit input and output. Batch and length are symbolic. The run's input normaliser is the
graph's first op (``(x - mean) / std`` in float32, as ``jaxgest.data.pipeline.Normalizer``); the
per-frame feature function (e.g. ``skeleton.openpose_features`` for the ``openpose`` stream)
and the per-sample spatial normalisation (``--center`` / ``--body_rotate`` / ``--body_scale``,
with the resolved reference joints: ``runtime.input_specs``) are written in the sidecar and
applied by ``jaxgest.serving.onnx_runtime``. tests/test_export.py checks every graph against the JAX model
in onnxruntime.

Needs the ``export`` extra (``pip install -e '.[export]'``: onnx, onnxruntime).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import numpy as np

from jaxgest import __version__, models
from jaxgest.data.format import sha256_file
from jaxgest.errors import UserError
from jaxgest.models import hallucination, lstm, res_tcn, st_gcn
from jaxgest.runs import checkpoint
from jaxgest.serving import classifier as inference
from jaxgest.serving import onnx_runtime as runtime

OPSET = 17


class ExportError(UserError):
    """A run that cannot be exported (names the run and the reason)."""


def _onnx():
    try:
        import onnx
    except ImportError as e:
        raise ExportError("ONNX export needs the export extra: pip install -e '.[export]'") from e
    return onnx


class _Graph:
    """Nodes and initializers of one ONNX graph under construction, with unique names."""

    def __init__(self):
        self.onnx = _onnx()
        self.nodes: list[Any] = []
        self.inits: list[Any] = []
        self._n = 0

    def name(self, hint: str) -> str:
        self._n += 1
        return f"{hint}_{self._n}"

    def const(self, value: Any, hint: str = "c", dtype: Any = np.float32) -> str:
        name = self.name(hint)
        self.inits.append(self.onnx.numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def op(self, op_type: str, *inputs: str, outputs: int = 1, out: str | None = None, **attrs) -> Any:
        names = [out] if out else [self.name(op_type.lower()) for _ in range(outputs)]
        self.nodes.append(self.onnx.helper.make_node(op_type, list(inputs), names, **attrs))
        return names[0] if outputs == 1 else names

    def model(self, inputs: list[Any], outputs: list[Any], doc: str) -> Any:
        h = self.onnx.helper
        graph = h.make_graph(self.nodes, "jaxgest", inputs, outputs, self.inits)
        model = h.make_model(
            graph,
            opset_imports=[h.make_opsetid("", OPSET)],
            producer_name="jaxgest",
            producer_version=__version__,
            doc_string=doc,
        )
        self.onnx.checker.check_model(model)
        return model


def _f32(x: Any) -> np.ndarray:
    return np.asarray(x, np.float32)


def _tensor(name: str, shape: list[Any]) -> Any:
    onnx = _onnx()
    return onnx.helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, shape)


def _normalize(g: _Graph, x: str, normalizer: Any) -> str:
    """``(x - mean) / std`` over the last axis, the float32 arithmetic of ``jaxgest.data.pipeline.Normalizer``."""
    return g.op("Div", g.op("Sub", x, g.const(normalizer.mean_F, "mean")), g.const(normalizer.std_F, "std"))


# --------------------------------------------------------------------------- Res-TCN


def _conv(g: _Graph, x_BCT: str, p: dict[str, Any], stride: int) -> str:
    """A flax 'SAME' Conv1D: kernel (k, Cin, Cout) -> ONNX (Cout, Cin, k); SAME_UPPER pads as XLA does."""
    w = _f32(p["kernel"]).transpose(2, 1, 0)
    return g.op("Conv", x_BCT, g.const(w, "w"), g.const(p["bias"], "b"), strides=[stride], auto_pad="SAME_UPPER")


def _batch_norm(
    g: _Graph, x: str, p: dict[str, Any], s: dict[str, Any], eps: float, channels_last: bool = False
) -> str:
    """Inference batch norm ``(x - mean) * (scale * rsqrt(var + eps)) + bias``, flax's order of operations, over
    the channel axis of (B, C, T) frames (Res-TCN) or the last axis (``channels_last``: ST-GCN++)."""
    shape = (lambda v: v) if channels_last else (lambda v: v[:, None])  # noqa: E731
    mul = _f32(p["scale"]) * (1.0 / np.sqrt(_f32(s["var"]) + np.float32(eps))).astype(np.float32)
    y = g.op("Mul", g.op("Sub", x, g.const(shape(_f32(s["mean"])), "mean")), g.const(shape(mul), "mul"))
    return g.op("Add", y, g.const(shape(_f32(p["bias"])), "beta"))


def _res_tcn(g: _Graph, x_BFT: str, m_B1T: str, cfg: res_tcn.ResTCNConfig, params: dict, stats: dict) -> str:
    """Res-TCN logits (B, K) of channels-first (B, F, T) frames and a (B, 1, T) mask (ResTCN.__call__, train=False)."""
    x = _conv(g, g.op("Mul", x_BFT, m_B1T), params["stem"], 1)
    m = m_B1T
    for i, (_filters, stride) in enumerate(cfg.units):
        p, s = params[f"unit{i}"], stats[f"unit{i}"]
        h = g.op("Mul", g.op("Relu", _batch_norm(g, x, p["bn"], s["bn"], cfg.bn_epsilon)), m)
        if cfg.split_residual:
            h = g.op("Concat", _conv(g, h, p["conv_a"], stride), _conv(g, h, p["conv_b"], stride), axis=1)
        else:
            h = _conv(g, h, p["conv"], stride)
        shortcut = _conv(g, x, p["shortcut"], stride) if "shortcut" in p else x
        if stride != 1:  # the mask of output frame i is input frame i*stride's (res_tcn.downsample_mask)
            big = np.iinfo(np.int64).max
            m = g.op(
                "Slice",
                m,
                g.const([0], "s", np.int64),
                g.const([big], "e", np.int64),
                g.const([2], "a", np.int64),
                g.const([stride], "st", np.int64),
            )
        x = g.op("Mul", g.op("Add", shortcut, h), m)
    x = g.op("Mul", g.op("Relu", _batch_norm(g, x, params["bn"], stats["bn"], cfg.bn_epsilon)), m)
    count = g.op("Max", g.op("ReduceSum", m, g.const([2], "ax", np.int64), keepdims=0), g.const(1.0, "one"))
    pooled_BC = g.op("Div", g.op("ReduceSum", x, g.const([2], "ax", np.int64), keepdims=0), count)
    return g.op(
        "Add",
        g.op("MatMul", pooled_BC, g.const(params["head"]["kernel"], "head")),
        g.const(params["head"]["bias"], "hb"),
    )


def _sequence_inputs(g: _Graph, normalizer: Any) -> tuple[str, str]:
    """The normalised, channels-first frames (B, F, T) and the (B, 1, T) mask of the inputs ``x``, ``mask``."""
    x_BFT = g.op("Transpose", _normalize(g, "x", normalizer), perm=[0, 2, 1])
    return x_BFT, g.op("Unsqueeze", "mask", g.const([1], "ax", np.int64))


def _classifier_model(g: _Graph, logits_BK: str, features: int, classes: int, doc: str) -> Any:
    g.op("Identity", logits_BK, out="logits")
    g.op("Softmax", logits_BK, axis=-1, out="probs")
    return g.model(
        [_tensor("x", ["B", "T", features]), _tensor("mask", ["B", "T"])],
        [_tensor("probs", ["B", classes]), _tensor("logits", ["B", classes])],
        doc,
    )


def restcn_graph(cfg: res_tcn.ResTCNConfig, variables: dict, normalizer: Any) -> Any:
    """Res-TCN: x (B, T, F) raw features, mask (B, T) -> probs, logits (B, K)."""
    g = _Graph()
    x_BFT, m_B1T = _sequence_inputs(g, normalizer)
    logits = _res_tcn(g, x_BFT, m_B1T, cfg, variables["params"], variables["batch_stats"])
    return _classifier_model(g, logits, len(normalizer.mean_F), cfg.num_classes, "jaxgest Res-TCN")


def hallucination_graph(cfg: hallucination.HallucinationConfig, variables: dict, normalizer: Any) -> Any:
    """The 2D-only predictor: softmax((net2d + hal) / 2) of x2d (B, T, F); the 3D net is not in the graph."""
    if cfg.backbone != res_tcn.NAME:
        raise ExportError(
            f"no ONNX export for the hallucination net with backbone {cfg.backbone!r}; exportable: {res_tcn.NAME}"
        )
    v2d = hallucination.variables_2d(variables)
    g = _Graph()
    x_BFT, m_B1T = _sequence_inputs(g, normalizer)
    net2d, hal = (
        _res_tcn(g, x_BFT, m_B1T, cfg.net2d, v2d["params"][n], v2d["batch_stats"][n]) for n in ("net2d", "hal")
    )
    fused = g.op("Div", g.op("Add", net2d, hal), g.const(2.0, "two"))
    return _classifier_model(
        g, fused, len(normalizer.mean_F), cfg.num_classes, "jaxgest hallucination 2D-only predictor"
    )


# --------------------------------------------------------------------------- LSTM


def _lstm_cell(g: _Graph, xw: str, h: str, c: str, recurrent: np.ndarray) -> tuple[str, str]:
    """(h, c) after one frame: gates i, f, g, o of ``x @ W + b`` (given) + ``h @ R`` (lstm.lstm_cell)."""
    z = g.op("Add", xw, g.op("MatMul", h, g.const(recurrent, "r")))
    i, f, gg, o = g.op("Split", z, axis=-1, outputs=4)  # four equal parts, the order of lstm.split_gates
    c_new = g.op("Add", g.op("Mul", g.op("Sigmoid", f), c), g.op("Mul", g.op("Sigmoid", i), g.op("Tanh", gg)))
    return g.op("Mul", g.op("Sigmoid", o), g.op("Tanh", c_new)), c_new


def _projection(g: _Graph, x: str, p: dict) -> str:
    return g.op("Add", g.op("MatMul", x, g.const(p["input"]["kernel"], "wx")), g.const(p["input"]["bias"], "bx"))


def _scan_body(recurrent: np.ndarray, hidden: int) -> Any:
    """Scan body: state (h, c) (B, H), scan inputs xw_t (B, 4H), keep_t (B, 1) -> state, h per frame."""
    b = _Graph()
    h_new, c_new = _lstm_cell(b, "xw_t", "h", "c", recurrent)
    keep = b.op("Greater", "m_t", b.const(0.0, "zero"))  # a masked frame keeps the carry (lstm._forward)
    b.op("Where", keep, h_new, "h", out="h_out")
    b.op("Where", keep, c_new, "c", out="c_out")
    b.op("Identity", "h_out", out="y_t")
    onnx = b.onnx
    return onnx.helper.make_graph(
        b.nodes,
        "lstm_step",
        [
            _tensor("h", ["B", hidden]),
            _tensor("c", ["B", hidden]),
            _tensor("xw_t", ["B", 4 * hidden]),
            _tensor("m_t", ["B", 1]),
        ],
        [_tensor("h_out", ["B", hidden]), _tensor("c_out", ["B", hidden]), _tensor("y_t", ["B", hidden])],
        b.inits,
    )


def _head(g: _Graph, h: str, params: dict) -> str:
    return g.op(
        "Add", g.op("MatMul", h, g.const(params["head"]["kernel"], "head")), g.const(params["head"]["bias"], "hb")
    )


def lstm_sequence_graph(cfg: lstm.LSTMConfig, variables: dict, normalizer: Any) -> Any:
    """The LSTM over whole sequences: x (B, T, F), mask (B, T) -> per-frame probs, logits (B, T, K)."""
    g, params, H = _Graph(), variables["params"], cfg.hidden
    h_TBF = g.op("Transpose", _normalize(g, "x", normalizer), perm=[1, 0, 2])
    m_TB1 = g.op("Unsqueeze", g.op("Transpose", "mask", perm=[1, 0]), g.const([2], "ax", np.int64))
    batch = g.op("Gather", g.op("Shape", "x"), g.const([0], "i", np.int64), axis=0)
    zeros_BH = g.op(
        "ConstantOfShape",
        g.op("Concat", batch, g.const([H], "h", np.int64), axis=0),
        value=g.onnx.numpy_helper.from_array(np.zeros(1, np.float32)),
    )
    for l in range(cfg.layers):
        p = params[f"layer_{l}"]
        body = _scan_body(_f32(p["recurrent"]), H)
        _, _, h_TBF = g.op(
            "Scan", zeros_BH, zeros_BH, _projection(g, h_TBF, p), m_TB1, outputs=3, body=body, num_scan_inputs=2
        )
    logits = g.op("Transpose", _head(g, h_TBF, params), perm=[1, 0, 2])
    g.op("Identity", logits, out="logits")
    g.op("Softmax", logits, axis=-1, out="probs")
    K, F = cfg.num_classes, len(normalizer.mean_F)
    return g.model(
        [_tensor("x", ["B", "T", F]), _tensor("mask", ["B", "T"])],
        [_tensor("probs", ["B", "T", K]), _tensor("logits", ["B", "T", K])],
        "jaxgest LSTM, whole sequences",
    )


def lstm_step_graph(cfg: lstm.LSTMConfig, variables: dict, normalizer: Any) -> Any:
    """One streaming frame: x (B, F), state (L, 2, B, H) (h, c per layer) -> probs, logits (B, K), state."""
    g, params = _Graph(), variables["params"]
    h = _normalize(g, "x", normalizer)
    new = []
    for l in range(cfg.layers):
        p = params[f"layer_{l}"]
        layer = g.op("Gather", "state", g.const(l, "l", np.int64), axis=0)
        h0, c0 = (g.op("Gather", layer, g.const(k, "k", np.int64), axis=0) for k in (0, 1))
        h, c = _lstm_cell(g, _projection(g, h, p), h0, c0, _f32(p["recurrent"]))
        new.append(
            g.op(
                "Unsqueeze",
                g.op("Concat", *(g.op("Unsqueeze", t, g.const([0], "ax", np.int64)) for t in (h, c)), axis=0),
                g.const([0], "ax", np.int64),
            )
        )
    g.op("Concat", *new, axis=0, out="state_out")
    logits = _head(g, h, params)
    g.op("Identity", logits, out="logits")
    g.op("Softmax", logits, axis=-1, out="probs")
    L, H, K, F = cfg.layers, cfg.hidden, cfg.num_classes, len(normalizer.mean_F)
    return g.model(
        [_tensor("x", ["B", F]), _tensor("state", [L, 2, "B", H])],
        [_tensor("probs", ["B", K]), _tensor("logits", ["B", K]), _tensor("state_out", [L, 2, "B", H])],
        "jaxgest LSTM, one streaming frame",
    )


# --------------------------------------------------------------------------- ST-GCN++
#
# Channels-last (B, M, T, J, C) throughout (persons are independent until the head), every convolution a
# MatMul over channels as in jaxgest.models.st_gcn (a temporal conv: its taps' strided slices of the padded
# frames stacked on the channel axis), the graph conv's joint mixing one Einsum; the mask (B, 1, T, 1, 1)
# zeroes padded frames before every temporal conv and keeps them out of the max pool and the head's pool.

_BIG = np.iinfo(np.int64).max


def _t_slice(g: _Graph, x: str, start: int, end: int | None, step: int) -> str:
    """Frames start:end:step of a (B, M, T, ...) tensor (``end`` None: to the end; negative: from the end)."""
    i64 = lambda v, h: g.const([v], h, np.int64)  # noqa: E731
    return g.op("Slice", x, i64(start, "s"), i64(_BIG if end is None else end, "e"), i64(2, "ax"), i64(step, "st"))


def _t_pad(g: _Graph, x: str, pad: int, value: float = 0.0) -> str:
    """``pad`` frames of ``value`` on both sides of the time axis of a 5-D tensor."""
    return g.op("Pad", x, g.const([0, 0, pad, 0, 0, 0, 0, pad, 0, 0], "pads", np.int64), g.const(value, "pv"))


def _bn_last(g: _Graph, x: str, p: dict[str, Any], s: dict[str, Any], eps: float) -> str:
    """``_batch_norm`` over the last axis."""
    return _batch_norm(g, x, p, s, eps, channels_last=True)


def _tconv(g: _Graph, x: str, p: dict[str, Any], stride: int = 1, dilation: int = 1) -> str:
    """``st_gcn.temporal_conv`` + bias of a (kernel, 1, C_in, C_out) conv: PyTorch's symmetric padding."""
    kernel = _f32(p["kernel"])
    taps, _, cin, cout = kernel.shape
    if taps == 1:
        cols = _t_slice(g, x, 0, None, stride) if stride > 1 else x
    else:
        pad = (taps - 1) * dilation // 2
        xp = _t_pad(g, x, pad)
        # tap i reads padded frames i*d, i*d + stride, ...: T_out = ceil(T / stride) of them,
        # ending 2*pad - i*d from the end
        cols = g.op(
            "Concat",
            *(_t_slice(g, xp, i * dilation, (i * dilation - 2 * pad) or None, stride) for i in range(taps)),
            axis=-1,
        )
    return g.op(
        "Add", g.op("MatMul", cols, g.const(kernel.reshape(taps * cin, cout), "w")), g.const(_f32(p["bias"]), "b")
    )


def _graph_conv(g: _Graph, x: str, m: str, cfg: st_gcn.STGCNConfig, p: dict, s: dict, features: int) -> str:
    """``GraphConv`` (unit_gcn): 1x1 conv to K subsets, joint mixing by the adjacency, BN, residual, ReLU."""
    a_KVW = _f32(p["adjacency"])
    k = a_KVW.shape[0]
    kernel = _f32(p["conv"]["conv"]["kernel"])[0, 0]
    y = g.op("Add", g.op("MatMul", x, g.const(kernel, "w")), g.const(_f32(p["conv"]["conv"]["bias"]), "b"))
    y = g.op("Reshape", y, g.const([0, 0, 0, 0, k, features], "shape", np.int64))
    # one Einsum: measured in onnxruntime at the NTU shape, T 100, against transposes around one (K*V, W) MatMul,
    # within 5% at B = 1 and 25% faster at B = 16
    y = g.op("Einsum", y, g.const(a_KVW, "adj"), equation="bmtvkc,kvw->bmtwc")
    res = (
        x
        if "down" not in p
        else _bn_last(g, _tconv(g, x, p["down"]["conv"]), p["down_bn"]["bn"], s["down_bn"]["bn"], cfg.bn_epsilon)
    )
    return g.op("Relu", g.op("Add", _bn_last(g, y, p["bn"]["bn"], s["bn"]["bn"], cfg.bn_epsilon), res))


def _mstcn(g: _Graph, x: str, m: str, m_out: str, cfg: st_gcn.STGCNConfig, p: dict, s: dict, stride: int) -> str:
    """``MultiScaleTCN`` (mstcn): the six branches, concatenated, BN-ReLU-1x1 conv, BN."""
    eps, outs = cfg.bn_epsilon, []
    for i, (kind, dilation) in enumerate(st_gcn.MSTCN_BRANCHES):
        if kind == "1x1":
            outs.append(_tconv(g, x, p[f"branch{i}_conv"]["conv"], stride))
            continue
        h = g.op(
            "Relu",
            _bn_last(
                g, _tconv(g, x, p[f"branch{i}_in"]["conv"]), p[f"branch{i}_bn"]["bn"], s[f"branch{i}_bn"]["bn"], eps
            ),
        )
        if kind == "conv":
            h = _tconv(g, g.op("Mul", h, m), p[f"branch{i}_tcn"]["conv"], stride, dilation)
        else:  # a 3-frame max pool, padded frames never winning (-inf), a window of padding only back to 0
            valid, valid_out = (g.op("Greater", v, g.const(0.0, "zero")) for v in (m, m_out))
            h = _t_pad(g, g.op("Where", valid, h, g.const(-np.inf, "ninf")), 1, -np.inf)
            h = g.op("Max", *(_t_slice(g, h, i0, (i0 - 2) or None, stride) for i0 in range(3)))
            h = g.op("Where", valid_out, h, g.const(0.0, "zero"))
        outs.append(h)
    y = g.op("Mul", g.op("Concat", *outs, axis=-1), m_out)
    y = g.op("Relu", _bn_last(g, y, p["transform_bn"]["bn"], s["transform_bn"]["bn"], eps))
    return _bn_last(g, _tconv(g, y, p["transform"]["conv"]), p["bn"]["bn"], s["bn"]["bn"], eps)


def stgcn_logits(g: _Graph, x_BTF: str, mask_BT: str, cfg: st_gcn.STGCNConfig, params: dict, stats: dict) -> str:
    """ST-GCN++ logits (B, K) of normalised frames (B, T, F) and their mask (B, T) (STGCN.__call__, train=False)."""
    m_, j, d = cfg.persons, cfg.joints, cfg.coords
    i64 = lambda v, h="shape": g.const(v, h, np.int64)  # noqa: E731
    x = g.op("Mul", x_BTF, g.op("Unsqueeze", mask_BT, i64([2], "ax")))
    x = g.op("Reshape", x, i64([0, 0, m_, j * d]))
    x = _bn_last(g, x, params["data_bn"]["bn"], stats["data_bn"]["bn"], cfg.bn_epsilon)
    x = g.op("Transpose", g.op("Reshape", x, i64([0, 0, m_, j, d])), perm=[0, 2, 1, 3, 4])  # (B, M, T, J, D)
    m = g.op("Unsqueeze", mask_BT, i64([1, 3, 4], "ax"))  # (B, 1, T, 1, 1)
    for i, (features, stride) in enumerate(cfg.blocks):
        p, s = params[f"block{i}"], stats[f"block{i}"]
        x = g.op("Mul", x, m)
        m_out = _t_slice(g, m, 0, None, stride) if stride > 1 else m
        y = _mstcn(
            g,
            g.op("Mul", _graph_conv(g, x, m, cfg, p["gcn"], s["gcn"], features), m),
            m,
            m_out,
            cfg,
            p["tcn"],
            s["tcn"],
            stride,
        )
        if i > 0:  # the block residual: identity, or a strided 1x1 conv + BN
            y = g.op(
                "Add",
                y,
                x
                if "res" not in p
                else _bn_last(
                    g, _tconv(g, x, p["res"]["conv"], stride), p["res_bn"]["bn"], s["res_bn"]["bn"], cfg.bn_epsilon
                ),
            )
        x, m = g.op("Mul", g.op("Relu", y), m_out), m_out
    frames = g.op("Max", g.op("ReduceSum", m, i64([1, 2, 3, 4], "ax"), keepdims=0), g.const(1.0, "one"))  # (B,)
    pooled_BMC = g.op("ReduceSum", x, i64([2, 3], "ax"), keepdims=0)
    pooled_BC = g.op(
        "Div",
        g.op("ReduceMean", pooled_BMC, axes=[1], keepdims=0),
        g.op("Mul", g.op("Unsqueeze", frames, i64([1], "ax")), g.const(float(j), "joints")),
    )
    return g.op(
        "Add",
        g.op("MatMul", pooled_BC, g.const(params["head"]["kernel"], "head")),
        g.const(params["head"]["bias"], "hb"),
    )


def stgcn_graph(cfg: st_gcn.STGCNConfig, variables: dict, normalizer: Any) -> Any:
    """ST-GCN++: x (B, T, F) raw features, mask (B, T) -> probs, logits (B, K)."""
    g = _Graph()
    logits = stgcn_logits(g, _normalize(g, "x", normalizer), "mask", cfg, variables["params"], variables["batch_stats"])
    return _classifier_model(g, logits, len(normalizer.mean_F), cfg.num_classes, "jaxgest ST-GCN++")


# --------------------------------------------------------------------------- a run


def graphs_of(task_name: str, config: Any, variables: dict, normalizer: Any) -> dict[str, Any]:
    """{"sequence": ModelProto, and for a streaming model (the LSTM) "step": ModelProto} of one trained model:
    the exporters its spec's ``EXPORT`` names (``jaxgest.models.exporters``)."""
    try:
        exporters = models.exporters(task_name)
    except models.NoExporterError as e:
        raise ExportError(str(e)) from e
    return {kind: fn(config, variables, normalizer) for kind, fn in exporters.items()}


def export_run(
    workdir: str | Path, out: str | Path | None = None, step: int | None = None, data: str | Path | None = None
) -> list[Path]:
    """Write a run's graphs and sidecar (default ``WORKDIR/export/model.onnx``); returns the files written.
    ``data``: the run's dataset directory (its manifest names the layout that a spatially normalised
    run's reference joints come from) when it is not at the path recorded in run.json."""
    onnx = _onnx()
    workdir = Path(workdir)
    record, task, variables = inference.restore(workdir, step)
    variables = jax.tree_util.tree_map(np.asarray, variables)
    norm = checkpoint.normalizers_of(record)[record["data_config"]["streams"][0]]
    out = Path(out) if out else workdir / "export" / "model.onnx"
    if out.suffix != ".onnx":
        raise ExportError(f"--out {out}: the file name must end in .onnx")
    graphs = graphs_of(record["task"], task.config, variables, norm)
    files = {kind: out.name if kind == "sequence" else out.with_suffix(f".{kind}.onnx").name for kind in graphs}
    meta = {
        **runtime.model_meta(record, files, workdir, data),
        "opset": OPSET,
        "jaxgest": __version__,
    }  # before any write
    out.parent.mkdir(parents=True, exist_ok=True)
    written = []
    for kind, model in graphs.items():
        path = out.parent / files[kind]
        onnx.save_model(model, str(path))
        written.append(path)
    side = runtime.sidecar_path(out)
    meta["sha256"] = {files[kind]: sha256_file(out.parent / files[kind]) for kind in graphs}
    meta["sidecar_sha256"] = runtime.sidecar_digest(meta)
    side.write_text(json.dumps(meta, indent=1) + "\n")
    return [*written, side]
