"""ST-GCN++: the graphs, the pinned parameter count, padding invariance, and training through the generic CLI."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from conftest import SMALL_STGCN_BLOCKS, variables_without_compiling
from jaxgest import models
from jaxgest.models import st_gcn
from jaxgest.runs import checkpoint
from jaxgest.skeleton import graphs

TINY = st_gcn.STGCNConfig(
    num_classes=3,
    persons=2,
    joints=4,
    coords=3,
    parents=(0, 0, 1, 1),
    graph="custom",
    blocks=((8, 1), (12, 2), (12, 1)),
)

# PYSKL's nturgb+d graph (pyskl/utils/graph.py): inward pairs, 1-indexed, each towards joint 21 (SpineShoulder)
PYSKL_NTU_INWARD = [
    (1, 2),
    (2, 21),
    (3, 21),
    (4, 3),
    (5, 21),
    (6, 5),
    (7, 6),
    (8, 7),
    (9, 21),
    (10, 9),
    (11, 10),
    (12, 11),
    (13, 1),
    (14, 13),
    (15, 14),
    (16, 15),
    (17, 1),
    (18, 17),
    (19, 18),
    (20, 19),
    (22, 8),
    (23, 8),
    (24, 12),
    (25, 12),
]


def test_ntu_graph_is_pyskls_spatial_graph():
    inward = [(i - 1, j - 1) for i, j in PYSKL_NTU_INWARD]
    assert sorted(graphs.layout_graph("NTU25").inward()) == sorted(inward)
    a = graphs.spatial_adjacency(graphs.layout_graph("NTU25"))
    assert a.shape == (3, 25, 25)
    np.testing.assert_array_equal(a[0], np.eye(25))
    for k, links in ((1, inward), (2, [(j, i) for i, j in inward])):  # edge2mat + normalize_digraph, by hand
        m = np.zeros((25, 25))
        for i, j in links:
            m[j, i] = 1
        deg = m.sum(0)
        np.testing.assert_allclose(a[k], m / np.where(deg > 0, deg, 1), rtol=1e-6)


@pytest.mark.parametrize(
    "name, joints", [("NTU25", 25), ("MSR20", 20), ("BODY_25", 25), ("COCO", 18), ("OPENPOSE50", 50), ("HAND21", 21)]
)
def test_every_layout_is_a_connected_tree(name, joints):
    g = graphs.layout_graph(name)
    assert g.num_joints == joints and len(g.inward()) == joints - 1  # a tree: every joint but the centre one step in
    a = graphs.spatial_adjacency(g)
    assert np.allclose(a[1].sum(0)[a[1].sum(0) > 0], 1.0) and np.allclose(a[2].sum(0)[a[2].sum(0) > 0], 1.0)


def test_layouts_inferred_from_the_streams_and_custom_parents_checked():
    from jaxgest.skeleton import layouts

    assert layouts.infer_layout("x3d", 25).name == "NTU25" and layouts.point_shape("x3d", (2, 25, 3)) == (2, 25, 3)
    assert layouts.infer_layout("x", 20).name == "MSR20" and layouts.point_shape("x", (20, 3)) == (1, 20, 3)
    assert layouts.infer_layout("body", 25).name == "BODY_25" and layouts.infer_layout("body", 18).name == "COCO"
    assert layouts.infer_layout("openpose", 50).name == "OPENPOSE50" and layouts.point_shape("openpose", (50, 3)) == (
        1,
        50,
        2,
    )
    assert layouts.infer_layout("x3d", 4) is None and layouts.point_shape("x", (7,)) is None
    # a former graph name (run.json before one vocabulary) is read as its layout, never written
    assert layouts.by_name("kinect20") is layouts.MSR20 and layouts.graph_name("ntu25") == "NTU25"
    with pytest.raises(layouts.LayoutError, match="unknown layout 'ntu'; known: NTU25, BODY_25"):
        layouts.by_name("ntu")
    with pytest.raises(graphs.GraphError, match="no known layout has 4 joints"):
        st_gcn.build(
            {"graph": "auto", "graph_parents": None, "dropout": 0.0, "dtype": "float32"},
            num_classes=2,
            streams=("x3d",),
            frame_shapes={"x3d": (1, 4, 3)},
        )
    with pytest.raises(graphs.GraphError, match="one root"):
        graphs.from_parents([1, 0, 1])
    with pytest.raises(graphs.GraphError, match="not connected"):
        graphs.Graph("broken", 3, ((1, 0),), 0).inward()


def test_parameter_count_is_pinned():
    """NTU-60 joints (2 x 25 x 3, 60 classes): 1,403,144 trainable scalars (convs with biases, BN scales and
    offsets, the ten learnable (3, 25, 25) adjacencies, the head), the count of PYSKL's ST-GCN++ module tree."""
    shapes = jax.eval_shape(
        lambda: st_gcn.STGCN(st_gcn.STGCNConfig()).init(jax.random.key(0), jnp.zeros((1, 8, 150)), jnp.ones((1, 8)))
    )
    assert st_gcn.count_params(shapes["params"]) == 1_403_144
    assert shapes["params"]["block0"]["gcn"]["adjacency"].shape == (3, 25, 25)


def test_initialisation_is_pyskls():
    """PYSKL's ST-GCN++ keeps PyTorch's conv default (kernel and bias U(+-1/sqrt(fan_in)), fan_in = C_in x kernel)
    and GCNHead's normal(0.01) head with zero bias; BatchNorm scale 1, offset 0; the adjacency is the graph."""
    cfg = dataclasses.replace(TINY, blocks=((64, 1), (128, 2), (128, 1)))
    params = st_gcn.STGCN(cfg).init(jax.random.key(0), jnp.zeros((1, 8, 24)), jnp.ones((1, 8)))["params"]
    convs = [
        (path, leaf)
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
        if path[-1].key == "kernel" and leaf.ndim == 4
    ]
    assert len(convs) > 10
    for path, k in convs:
        kernel, _, cin, _ = k.shape
        bound = 1 / np.sqrt(cin * kernel)
        assert np.abs(k).max() <= bound and np.std(k) == pytest.approx(bound / np.sqrt(3), rel=0.15), path
    biases = [
        leaf
        for path, leaf in jax.tree_util.tree_flatten_with_path(params)[0]
        if path[-1].key == "bias" and path[-2].key not in ("head",) and "bn" not in str(path).lower()
    ]
    assert any(np.abs(b).max() > 0 for b in biases)  # not zeros: PyTorch draws conv biases too
    head = params["head"]
    assert np.std(head["kernel"]) == pytest.approx(0.01, rel=0.3) and not np.any(head["bias"])
    np.testing.assert_allclose(params["block0"]["gcn"]["adjacency"], cfg.graph_adjacency(), rtol=1e-6)


def test_padded_frames_do_not_change_the_logits():
    model = st_gcn.STGCN(TINY)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((3, 9, 24)), jnp.float32)
    variables = variables_without_compiling(model, x, jnp.ones((3, 9)))
    padded = jnp.concatenate([x, jnp.asarray(rng.standard_normal((3, 7, 24)), jnp.float32)], 1)  # junk after the end
    mask = jnp.concatenate([jnp.ones((3, 9)), jnp.zeros((3, 7))], 1)
    infer = jax.jit(model.apply)  # jitted as training and evaluation run it (op by op is slower on 2 cores)
    np.testing.assert_allclose(infer(variables, padded, mask), infer(variables, x, jnp.ones((3, 9))), atol=1e-5)
    train = jax.jit(lambda v, x, mask: model.apply(v, x, mask, train=True, mutable=["batch_stats"]))
    (a, sa), (b, sb) = train(variables, padded, mask), train(variables, x, jnp.ones((3, 9)))
    np.testing.assert_allclose(a, b, atol=1e-4)  # and the batch statistics count valid frames only
    for u, v in zip(jax.tree_util.tree_leaves(sa), jax.tree_util.tree_leaves(sb)):
        np.testing.assert_allclose(u, v, atol=1e-4)


def test_capture_gives_the_pre_pool_activation():
    model = st_gcn.STGCN(TINY)
    x, mask = jnp.ones((2, 8, 24)), jnp.ones((2, 8))
    variables = variables_without_compiling(model, x, mask)
    logits, (act, act_mask) = jax.jit(lambda v, x, mask: model.apply(v, x, mask, capture="final"))(variables, x, mask)
    assert logits.shape == (2, 3) and act.shape == (2, 4, 2 * 4 * 12) and act_mask.shape == (2, 4)


def test_training_through_the_generic_cli_with_a_custom_graph(stgcn_cli_run):
    results, workdir = stgcn_cli_run
    assert set(results["accuracies"]) == {"stgcn"} and results["test_samples"] > 0
    record = checkpoint.read_run(workdir)
    task = models.task_from_record(record)
    assert task.config.parents == (0, 0, 1, 2) and task.config.graph == "custom" and task.config.joints == 4
    assert task.config.blocks == SMALL_STGCN_BLOCKS  # the network trained is the one run.json rebuilds
    state = checkpoint.restore_state(task, workdir, record)
    assert checkpoint.params_sha256(state.params) == results["params_sha256"]
    json.dumps(results)


def test_hallucination_over_the_graph_backbone():
    """The six-term loss reads ST-GCN++'s pre-pool activations; a run.json round trip keeps the backbone."""
    from jaxgest import serialize as record
    from jaxgest.models import hallucination
    from jaxgest.training import steps

    small = dict(persons=1, joints=25, blocks=((8, 1), (8, 2)), num_classes=3)
    cfg = hallucination.HallucinationConfig(
        net2d=st_gcn.STGCNConfig(coords=2, **small), net3d=st_gcn.STGCNConfig(coords=3, **small), backbone="stgcn"
    )
    assert hallucination.config_from_dict(json.loads(json.dumps(record.jsonable(cfg)))) == cfg
    task = hallucination.task(cfg)
    rng = np.random.default_rng(0)
    batch = {
        "x2d": rng.standard_normal((2, 8, 50)).astype(np.float32),
        "x3d": rng.standard_normal((2, 8, 75)).astype(np.float32),
        "mask": np.ones((2, 8), np.float32),
        "label": np.asarray([0, 2], np.int32),
        "weight": np.ones(2, np.float32),
    }
    tc = steps.TrainConfig(batch_size=2, frames=8, learning_rate=1e-3)
    tx = steps.make_optimizer(tc)
    state = steps.create_state(task, steps.init_variables(task, batch, 0), tc, tx)
    _, metrics = jax.jit(steps.make_train_step(task, tx))(state, batch, task.weights)
    assert np.isfinite(float(metrics["loss"])) and float(metrics["hal"]) > 0
    with pytest.raises(Exception, match="needs two STGCNConfigs"):
        hallucination.HallucinationConfig(backbone="stgcn")


def _xla_conv(x_NTVC, kernel, stride=1, dilation=1):
    """The formulation before the matmul rewrite: ``lax.conv_general_dilated`` with PyTorch's symmetric padding."""
    pad = (kernel.shape[0] - 1) * dilation // 2
    return jax.lax.conv_general_dilated(
        x_NTVC,
        kernel,
        (stride, 1),
        ((pad, pad), (0, 0)),
        rhs_dilation=(dilation, 1),
        dimension_numbers=("NHWC", "HWIO", "NHWC"),
    )


def _flax_max_pool(h, stride):
    import flax.linen as nn

    return nn.max_pool(h, (3, 1), (stride, 1), padding=((1, 1), (0, 0)))


@pytest.mark.parametrize("stride, dilation, frames", [(1, 1, 9), (2, 3, 9), (2, 4, 8), (1, 2, 5)])
def test_matmul_convolution_and_max_pool_equal_xlas(stride, dilation, frames):
    rng = np.random.default_rng(stride * 10 + dilation)
    x = jnp.asarray(rng.standard_normal((2, frames, 3, 5)), jnp.float32)
    for taps in (1, 3):
        k = jnp.asarray(rng.standard_normal((taps, 1, 5, 4)), jnp.float32)
        d = dilation if taps > 1 else 1
        np.testing.assert_allclose(
            st_gcn.temporal_conv(x, k, stride, d), _xla_conv(x, k, stride, d), rtol=1e-5, atol=1e-5
        )
    h = jnp.where(jnp.asarray(rng.random(x.shape)) < 0.3, -jnp.inf, jnp.round(x))  # ties and -inf, as after the mask
    np.testing.assert_array_equal(st_gcn.max_pool3(h, stride), _flax_max_pool(h, stride))
    hf = jnp.round(x)  # many ties: the gradient goes to the window's first maximum in both
    w = jnp.asarray(rng.standard_normal(_flax_max_pool(hf, stride).shape), jnp.float32)
    np.testing.assert_array_equal(
        jax.grad(lambda h: (st_gcn.max_pool3(h, stride) * w).sum())(hf),
        jax.grad(lambda h: (_flax_max_pool(h, stride) * w).sum())(hf),
    )


def test_whole_network_and_its_gradients_equal_the_xla_convolution_formulation(monkeypatch):
    """The matmul convolutions, the max pool as selections, the temporal module's fused 1x1 convs and the graph conv's
    joints-first order keep the network's outputs, batch statistics and gradients those of the per-branch
    ``lax.conv_general_dilated`` / ``nn.max_pool`` / conv-then-mix formulation (with padding, strides)."""
    cfg = dataclasses.replace(TINY, blocks=((16, 1), (24, 2), (24, 1), (32, 2)))  # mixing of 3 and of >= 16 channels
    model = st_gcn.STGCN(cfg)
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.standard_normal((3, 11, 24)), jnp.float32)
    mask = jnp.asarray(np.arange(11)[None] < np.asarray([[11], [7], [4]]), jnp.float32)
    variables = variables_without_compiling(model, x, mask)
    labels = jnp.asarray([0, 1, 2])

    def run():
        def loss(params):
            logits, stats = model.apply({**variables, "params": params}, x, mask, train=True, mutable=["batch_stats"])
            return -jax.nn.log_softmax(logits)[jnp.arange(3), labels].sum(), (logits, stats)

        # jitted as a train step is (op by op takes minutes on 2 cores); ``loss`` is a new function on each call,
        # so the second call traces again, through the formulation patched in below
        (_, (logits, stats)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])
        return logits, stats, grads

    new = run()
    monkeypatch.setattr(st_gcn, "temporal_conv", _xla_conv)
    monkeypatch.setattr(st_gcn, "max_pool3", _flax_max_pool)
    monkeypatch.setattr(
        st_gcn, "pointwise_convs", lambda x, pairs: [_xla_conv(x, k) + b for k, b in pairs]
    )  # one per branch
    monkeypatch.setattr(st_gcn, "mix_first", lambda cin, cout: False)  # the 1x1 conv to K x C_out, then the mixing
    monkeypatch.setattr(st_gcn, "BATCHED_MIX_MIN_CHANNELS", 10**9)  # as one einsum over (joint, subset)
    monkeypatch.setattr(st_gcn, "FUSED_BRANCH_BN", False)  # one nn.BatchNorm per temporal branch
    old = run()
    for a, b in zip(jax.tree_util.tree_leaves(new), jax.tree_util.tree_leaves(old)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("cin, cout", [(3, 8), (8, 8), (12, 5), (16, 20), (20, 16), (24, 24)])
def test_graph_conv_orders_agree(cin, cout):
    """Mixing the joints before the 1x1 conv (one (K*C_in, C_out) matmul, the bias mixed by the column sums) is the
    conv to K x C_out channels then the mixing; ``mix_first`` takes the cheaper one (before when C_in <= C_out). From
    ``BATCHED_MIX_MIN_CHANNELS`` mixed channels (16, 20 and 24 here) the mixing is the batched dot over frames."""
    rng = np.random.default_rng(cin * 100 + cout)
    x = jnp.asarray(rng.standard_normal((2, 5, 4, cin)), jnp.float32)
    kernel = jnp.asarray(rng.standard_normal((cin, 3 * cout)), jnp.float32)
    bias = jnp.asarray(rng.standard_normal(3 * cout), jnp.float32)
    a = jnp.asarray(rng.standard_normal((3, 4, 4)), jnp.float32)
    y = (x @ kernel + bias).reshape(2, 5, 4, 3, cout)
    want = np.einsum("ntvkc,kvw->ntwc", np.asarray(y), np.asarray(a))
    for first in (True, False, None):
        np.testing.assert_allclose(st_gcn.graph_conv(x, kernel, bias, a, first), want, rtol=1e-4, atol=1e-4)
    assert st_gcn.mix_first(cin, cout) == (cin <= cout)
