"""ONNX export == the JAX models in onnxruntime: Res-TCN, the 2D-only hallucination predictor (no 3D weights
in the file), the LSTM over whole sequences and as a streaming step, on variable lengths with padding."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from jaxgest import data, export, online, runtime  # noqa: E402
from jaxgest.models import hallucination, lstm, res_tcn  # noqa: E402

# onnxruntime vs XLA, float32: the same arithmetic in another order (measured max differences ~1e-7)
ATOL = 1e-5
F, K = 6, 5
UNITS = ((8, 1), (8, 1), (16, 2), (16, 1), (24, 2))


def _session(model):
    return ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])


def _normalizer(f=F, seed=0):
    rng = np.random.default_rng(seed)
    return data.Normalizer(rng.standard_normal(f).astype(np.float32), rng.uniform(0.5, 2.0, f).astype(np.float32))


def _batch(t, lengths, f=F, seed=1):
    """Raw frames with garbage past each length (the mask must hide it) and the (B, T) mask."""
    rng = np.random.default_rng(seed)
    x = (3 * rng.standard_normal((len(lengths), t, f)) + 1).astype(np.float32)
    mask = (np.arange(t)[None] < np.asarray(lengths)[:, None]).astype(np.float32)
    return x, mask


def _restcn_variables(cfg, f=F, seed=0):
    """Initialised parameters with non-trivial batch statistics (fresh ones are mean 0, var 1)."""
    v = jax.jit(res_tcn.ResTCN(cfg).init)(jax.random.key(seed), jnp.zeros((1, 8, f)), jnp.ones((1, 8)))
    rng = np.random.default_rng(seed)
    stats = jax.tree_util.tree_map_with_path(
        lambda p, a: rng.uniform(0.5, 2.0, a.shape).astype(np.float32) if p[-1].key == "var"
        else 0.3 * rng.standard_normal(a.shape).astype(np.float32), v["batch_stats"])
    return {"params": jax.tree_util.tree_map(np.asarray, v["params"]), "batch_stats": stats}


@pytest.mark.parametrize("split", [False, True])
@pytest.mark.parametrize("t", [17, 24])
def test_restcn_graph_equals_jax(t, split):
    cfg = res_tcn.ResTCNConfig(num_classes=K, stem_filters=8, units=UNITS, split_residual=split)
    v, norm = _restcn_variables(cfg), _normalizer()
    x, mask = _batch(t, [t, t - 5, 1])
    expected = np.asarray(res_tcn.ResTCN(cfg).apply(v, norm(x), mask))
    logits, probs = _session(export.restcn_graph(cfg, v, norm)).run(["logits", "probs"], {"x": x, "mask": mask})
    np.testing.assert_allclose(logits, expected, atol=ATOL)
    np.testing.assert_allclose(probs, np.asarray(jax.nn.softmax(expected)), atol=ATOL)


def test_restcn_graph_ignores_padding():
    cfg = res_tcn.ResTCNConfig(num_classes=K, stem_filters=8, units=UNITS)
    sess = _session(export.restcn_graph(cfg, _restcn_variables(cfg), _normalizer()))
    x, mask = _batch(30, [11])
    short = sess.run(["probs"], {"x": x[:, :11], "mask": mask[:, :11]})[0]
    padded = sess.run(["probs"], {"x": x, "mask": mask})[0]
    np.testing.assert_allclose(short, padded, atol=ATOL)


def test_hallucination_graph_is_2d_only_and_equals_jax():
    net2d = res_tcn.ResTCNConfig(num_classes=K, stem_filters=8, units=UNITS)
    cfg = hallucination.HallucinationConfig(net2d=net2d, net3d=net2d)
    model = hallucination.Hallucination(cfg)
    v = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 8, F)), jnp.zeros((1, 8, 9)), jnp.ones((1, 8)))
    v = jax.tree_util.tree_map(np.asarray, v)
    norm = _normalizer()
    x, mask = _batch(20, [20, 9, 3])
    graph = export.hallucination_graph(cfg, v, norm)
    probs = _session(graph).run(["probs"], {"x": x, "mask": mask})[0]
    np.testing.assert_allclose(probs, np.asarray(hallucination.predictor_2d(cfg, v)(norm(x), mask)), atol=ATOL)
    size = lambda tree: sum(a.size for a in jax.tree_util.tree_leaves(tree))  # noqa: E731
    stored = sum(np.prod(i.dims, dtype=np.int64) for i in graph.graph.initializer)
    assert stored < size(hallucination.variables_2d(v)) + 1000 < size(v)  # BN scale and variance are folded into one
    assert not [i.name for i in graph.graph.initializer if list(i.dims) == [8, 9, 8]]  # net3d's stem (9 input features)


def _lstm(layers=2, hidden=8, f=F, seed=0):
    cfg = lstm.LSTMConfig(num_classes=K, hidden=hidden, layers=layers)
    v = jax.jit(lstm.LSTM(cfg).init)(jax.random.key(seed), jnp.zeros((1, 4, f)), jnp.ones((1, 4)))
    return cfg, jax.tree_util.tree_map(np.asarray, v)


def test_lstm_sequence_graph_equals_jax_with_holes_and_padding():
    cfg, v = _lstm()
    norm = _normalizer()
    x, mask = _batch(23, [23, 12, 1])
    mask[0, 5:8] = 0  # a hole inside a sequence: the carry is kept there
    expected = np.asarray(jax.nn.softmax(lstm.LSTM(cfg).apply(v, norm(x), mask)))
    probs = _session(export.lstm_sequence_graph(cfg, v, norm)).run(["probs"], {"x": x, "mask": mask})[0]
    np.testing.assert_allclose(probs, expected, atol=ATOL)  # every frame, the masked ones included


def test_lstm_step_graph_streams_like_the_jax_recogniser(tmp_path):
    cfg, v = _lstm()
    norm = _normalizer()
    step = export.lstm_step_graph(cfg, v, norm)
    sess = _session(step)
    x, _ = _batch(30, [30])
    jax_TK = online.Recogniser.create(cfg, v["params"], norm, stream="x").run(x[0])
    meta = {"classes": [str(k) for k in range(K)], "stream": "x", "num_features": F, "state_shape": [2, 2, 1, 8]}
    onnx_TK = runtime.Recogniser(meta, sess).run(x[0])
    np.testing.assert_allclose(onnx_TK, jax_TK, atol=ATOL)
    # batch of two streams at once, state as an explicit (L, 2, B, H) input and output
    state = np.zeros((2, 2, 2, 8), np.float32)
    for t in range(5):
        probs, state = sess.run(["probs", "state_out"], {"x": np.stack([x[0, t], x[0, t]]), "state": state})
        np.testing.assert_allclose(probs, np.stack([jax_TK[t]] * 2), atol=ATOL)
