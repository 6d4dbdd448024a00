"""The JAX models equal their PyTorch peers (benchmarks/torch_reference.py, benchmarks/torch_stgcn.py).

Per model, at small batch and T but the peers' real channel plans (Res-TCN and the hallucination net's 64-128-256
units, the LSTM's 128 cells, ST-GCN++'s NTU-60 plan): the JAX model's variables (drawn at random in its own
tree, ``draw_variables``) are copied into the peer (every JAX variable and every torch parameter and buffer
mapped once); then the logits in inference mode (running statistics, no dropout), and in one training-mode
forward (batch statistics, dropout 0 on both sides) the logits, the loss, its gradient wrt every parameter and
the updated BatchNorm running statistics must agree; for the hallucination net also each of the six loss
terms, with the peer's weights and its reduction of the hallucination term (summed over channels and frames:
``--hal_reduction sum``). Needs torch (``pip install -e '.[test,bench]'``); skipped without it.

Tolerance: ``max|jax - torch| <= rtol * max|torch|`` per tensor (gradients: or ``rtol`` x the network's largest
gradient, for the leaves that are 0 in exact arithmetic, as a conv bias before a training-mode BatchNorm, where
both sides give rounding noise). In float32, rtol = 1e-5, about 170 units of float32 rounding (6e-8): both sides
sum in other orders (XLA's dots against oneDNN's convolutions and torch's BatchNorm kernels) through 10-30
layers; the measured worst is 9e-7 (logits), 1.9e-6 (gradients, the hallucination net), 1e-7 (statistics). A
structural difference gives far more (measured: 'same' padding on the other side 0.5 of the logits, the peer's
undetached 3D stream 100% of a gradient, the running variance without Bessel's conversion 6e-5).
ST-GCN++'s training step is compared in float64 (rtol 1e-6; measured 2e-8, bounded by the float32 logits and loss
of the JAX task): its float32 gradients are not a function of the weights to float32 rounding. In float64, torch
alone, the input times 1 + 1e-7 N(0, 1) moves them by up to 1.1% of a tensor's largest entry, times 1 + 1e-9 N(0, 1)
by 1e-7: a jump, not a proportional response (presumably a ReLU or max-pool decision within rounding of its tie),
so float32 gradients differ between any two implementations (JAX against torch, and torch's float32 against its
float64) by up to 4%.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from benchmarks import torch_reference, torch_stgcn  # noqa: E402
from jaxgest.models import hallucination, losses, lstm, res_tcn, st_gcn  # noqa: E402

RTOL = 1e-5  # float32: ~170 units of its rounding; measured worst 9e-7 (logits), 1.9e-6 (gradients)
RTOL_FLOAT64 = 1e-6  # float64 (ST-GCN++'s training step): bounded by the float32 logits and loss; measured 2e-8

# flax kernel layout -> torch weight layout (np.transpose's axes)
CONV1D = (2, 1, 0)  # (K, C_in, C_out) -> (C_out, C_in, K)
CONV2D = (3, 2, 0, 1)  # (K, 1, C_in, C_out) -> (C_out, C_in, K, 1)
DENSE = (1, 0)  # (C_in, C_out) -> (C_out, C_in)


@dataclasses.dataclass(frozen=True)
class Leaf:
    """One JAX variable and the torch parameter or buffer that holds it."""

    collection: str  # "params" or "batch_stats"
    path: tuple[str, ...]
    torch_name: str
    axes: tuple[int, ...] | None = None  # np.transpose axes, JAX layout -> torch layout

    def to_torch(self, variables: dict) -> np.ndarray:
        value = np.asarray(_get(variables[self.collection], self.path))
        return value if self.axes is None else np.transpose(value, self.axes)

    def to_jax(self, value: np.ndarray) -> np.ndarray:
        return value if self.axes is None else np.transpose(value, np.argsort(self.axes))


def _get(tree: dict, path: tuple[str, ...]) -> Any:
    for key in path:
        tree = tree[key]
    return tree


def _conv(path: tuple[str, ...], name: str, axes: tuple[int, ...]) -> list[Leaf]:
    return [Leaf("params", (*path, "kernel"), f"{name}.weight", axes), Leaf("params", (*path, "bias"), f"{name}.bias")]


def _dense(path: tuple[str, ...], name: str) -> list[Leaf]:
    return _conv(path, name, DENSE)


def _bn(path: tuple[str, ...], name: str) -> list[Leaf]:
    return [
        Leaf("params", (*path, "scale"), f"{name}.weight"),
        Leaf("params", (*path, "bias"), f"{name}.bias"),
        Leaf("batch_stats", (*path, "mean"), f"{name}.running_mean"),
        Leaf("batch_stats", (*path, "var"), f"{name}.running_var"),
    ]


def restcn_leaves(peer: torch_reference.ResTCN, jax_prefix: tuple[str, ...] = (), torch_prefix: str = "") -> list[Leaf]:
    """Res-TCN: stem, per unit its BN, conv and (where the channels change) 1x1 shortcut, the final BN, the head."""
    j, t = (lambda *p: (*jax_prefix, *p)), (lambda name: torch_prefix + name)
    leaves = _conv(j("stem"), t("stem"), CONV1D)
    for i, unit in enumerate(peer.units):
        leaves += _bn(j(f"unit{i}", "bn"), t(f"units.{i}.bn")) + _conv(
            j(f"unit{i}", "conv"), t(f"units.{i}.conv"), CONV1D
        )
        if unit.short is not None:
            leaves += _conv(j(f"unit{i}", "shortcut"), t(f"units.{i}.short"), CONV1D)
    return leaves + _bn(j("bn"), t("bn")) + _dense(j("head"), t("head"))


def hallucination_leaves(peer: torch_reference.Hallucination) -> list[Leaf]:
    """The three Res-TCN streams under their names (net2d, hal, net3d) on both sides."""
    return [leaf for net in hallucination.NETS for leaf in restcn_leaves(getattr(peer, net), (net,), f"{net}.")]


def lstm_leaves(peer: torch_reference.LSTMClassifier) -> list[Leaf]:
    """The LSTM: the input kernel and bias (F, 4H), the recurrent kernel (H, 4H), both gate order i, f, g, o; the head.
    torch's second bias (bias_hh) has no JAX counterpart: it is set to 0 (``EXTRA``)."""
    layer = ("layer_0",)
    return [
        Leaf("params", (*layer, "input", "kernel"), "lstm.weight_ih_l0", DENSE),
        Leaf("params", (*layer, "input", "bias"), "lstm.bias_ih_l0"),
        Leaf("params", (*layer, "recurrent"), "lstm.weight_hh_l0", DENSE),
        *_dense(("head",), "head"),
    ]


def stgcn_leaves(peer: torch_stgcn.STGCN) -> list[Leaf]:
    """ST-GCN++: data BN; per block the graph conv (adjacency, 1x1 conv to 3 subsets, BN, down conv + BN), the six
    temporal branches, the transform, the BN and the residual (conv + BN); the head."""
    leaves = _bn(("data_bn", "bn"), "data_bn")
    for i, block in enumerate(peer.blocks):
        g, t, tg, tt = (f"block{i}", "gcn"), (f"block{i}", "tcn"), f"blocks.{i}.gcn", f"blocks.{i}.tcn"
        leaves += [Leaf("params", (*g, "adjacency"), f"{tg}.a")]
        leaves += _conv((*g, "conv", "conv"), f"{tg}.conv", CONV2D) + _bn((*g, "bn", "bn"), f"{tg}.bn")
        if not isinstance(block.gcn.down, torch.nn.Identity):
            leaves += _conv((*g, "down", "conv"), f"{tg}.down.0", CONV2D) + _bn((*g, "down_bn", "bn"), f"{tg}.down.1")
        for b, (kind, _) in enumerate(st_gcn.MSTCN_BRANCHES):
            if kind == "1x1":
                leaves += _conv((*t, f"branch{b}_conv", "conv"), f"{tt}.branches.{b}", CONV2D)
                continue
            leaves += _conv((*t, f"branch{b}_in", "conv"), f"{tt}.branches.{b}.0", CONV2D)
            leaves += _bn((*t, f"branch{b}_bn", "bn"), f"{tt}.branches.{b}.1")
            if kind == "conv":
                leaves += _conv((*t, f"branch{b}_tcn", "conv"), f"{tt}.branches.{b}.3.0", CONV2D)
        leaves += _bn((*t, "transform_bn", "bn"), f"{tt}.transform.0")
        leaves += _conv((*t, "transform", "conv"), f"{tt}.transform.2", CONV2D) + _bn((*t, "bn", "bn"), f"{tt}.bn")
        if isinstance(block.res, torch.nn.Sequential):
            leaves += _conv((f"block{i}", "res", "conv"), f"blocks.{i}.res.0", CONV2D)
            leaves += _bn((f"block{i}", "res_bn", "bn"), f"blocks.{i}.res.1")
    return leaves + _dense(("head",), "head")


# torch parameters with no JAX counterpart, and their value
EXTRA = {"lstm.bias_hh_l0": 0.0}


def _paths(tree: dict, prefix: tuple[str, ...] = ()) -> set[tuple[str, ...]]:
    return {
        path
        for key, sub in tree.items()
        for path in (_paths(sub, (*prefix, key)) if isinstance(sub, dict) else [(*prefix, key)])
    }


def load_peer(peer: torch.nn.Module, variables: dict, leaves: list[Leaf]) -> None:
    """Copy the JAX variables into the peer; every JAX leaf and every torch parameter and buffer is mapped once."""
    assert {(leaf.collection, leaf.path) for leaf in leaves} == {
        (col, path) for col in variables for path in _paths(variables[col])
    }, "the mapping misses or invents a JAX variable"
    state = {leaf.torch_name: torch.from_numpy(np.array(leaf.to_torch(variables), copy=True)) for leaf in leaves}
    assert len(state) == len(leaves), "two JAX variables map to one torch name"
    for name, value in peer.state_dict().items():
        if name in EXTRA:
            state[name] = torch.full_like(value, EXTRA[name])
        elif name.endswith("num_batches_tracked"):  # counts steps (a momentum of None would read it): not a value
            state[name] = value
    result = peer.load_state_dict(state, strict=True)
    assert not result.missing_keys and not result.unexpected_keys


def draw_variables(shapes: dict, seed: int) -> dict:
    """Every variable drawn at random in the model's own tree (``jax.eval_shape`` of its init): kernels (output
    axis last) N(0, 1 / fan_in), biases N(0, 0.1^2), BatchNorm scales 1 + N(0, 0.2^2), means N(0, 0.1^2), variances
    U(0.5, 1.5). Not the init's values: its zero biases and BatchNorms at 1, 0, 0, 1 would hide a bias or a mean
    mapped to the wrong place, and XLA takes 3 s (Res-TCN) to 20 s (ST-GCN++) to compile the init's draws."""
    rng = np.random.default_rng(seed)

    def draw(path, leaf):
        name, shape = path[-1].key, leaf.shape
        if name == "scale":
            value = 1.0 + 0.2 * rng.standard_normal(shape)
        elif name == "var":
            value = rng.uniform(0.5, 1.5, shape)
        elif len(shape) == 1:  # biases and means
            value = 0.1 * rng.standard_normal(shape)
        else:  # kernels, the recurrent kernel, the learnable adjacency
            value = rng.standard_normal(shape) / np.sqrt(np.prod(shape[:-1]))
        return value.astype(leaf.dtype)

    return jax.tree_util.tree_map_with_path(draw, shapes)


def assert_close(actual, expected, what: str, rtol: float, scale: float = 0.0) -> None:
    """max|actual - expected| <= rtol * max|expected| (or rtol * ``scale``, the larger)."""
    actual, expected = np.asarray(actual, np.float64), np.asarray(expected, np.float64)
    assert actual.shape == expected.shape, f"{what}: shape {actual.shape} vs {expected.shape}"
    bound = rtol * max(np.abs(expected).max(), scale)
    err = np.abs(actual - expected).max()
    assert err <= bound, f"{what}: max abs difference {err:.3g} > {bound:.3g}"


# --------------------------------------------------------------------------- the four models


@dataclasses.dataclass(frozen=True)
class Case:
    """A JAX task, its peer, a batch, and how the peer gives the logits, the loss and (optionally) each loss term."""

    task: Any
    peer: torch.nn.Module
    batch: dict[str, np.ndarray]
    torch_logits: Callable[[torch.nn.Module, dict], Any]  # (peer, batch) -> logits, as jax_logits(outputs)
    torch_loss: Callable[[torch.nn.Module, dict], Any]  # (peer, batch) -> the scalar loss the JAX task's loss_fn is
    jax_logits: Callable[[Any], Any] = lambda outputs: outputs
    torch_terms: Callable[[torch.nn.Module, dict], dict] | None = None  # -> {JAX metric name: value}


def _batch(rng, streams: dict[str, tuple[int, int, int]], classes: int) -> dict[str, np.ndarray]:
    batch = {s: rng.standard_normal(shape, dtype=np.float32) for s, shape in streams.items()}
    b, t, _ = next(iter(streams.values()))
    labels = rng.integers(0, classes, b).astype(np.int32)
    return {**batch, "mask": np.ones((b, t), np.float32), "label": labels, "weight": np.ones(b, np.float32)}


def _t(batch: dict, name: str) -> Any:
    return torch.from_numpy(batch[name])


def _ce(logits, labels) -> Any:
    return torch.nn.functional.cross_entropy(logits, labels.long())


def restcn_case(dtype: str) -> Case:
    """Res-TCN at F = 150 (NTU 3D), T = 32, batch 4; the loss cross-entropy + 1e-4 x L1 of the conv kernels."""
    task = res_tcn.task(res_tcn.ResTCNConfig(num_classes=60, dropout=0.0, dtype=dtype), weights={"l1": 1e-4})
    return Case(
        task,
        torch_reference.ResTCN(features=150, classes=60, dropout=0.0),
        _batch(np.random.default_rng(0), {"x3d": (4, 32, 150)}, 60),
        lambda peer, b: peer(_t(b, "x3d")),
        lambda peer, b: _ce(peer(_t(b, "x3d")), _t(b, "label")) + torch_reference.l1_penalty(peer, 1e-4),
    )


def lstm_case(dtype: str) -> Case:
    """The online LSTM (F = 100, hidden 128, 9 classes) at T = 12, batch 3, per-frame labels as the peer trains."""
    task = lstm.task(lstm.LSTMConfig(num_classes=9, hidden=128, dtype=dtype), ("openpose", lstm.FRAME_LABELS))
    rng = np.random.default_rng(1)
    batch = _batch(rng, {"openpose": (3, 12, 100)}, 9)
    labels_BT = rng.integers(0, 9, (3, 12))
    batch[lstm.FRAME_LABELS] = np.eye(9, dtype=np.float32)[labels_BT]
    return Case(
        task,
        torch_reference.LSTMClassifier(features=100, hidden=128, classes=9),
        batch,
        lambda peer, b: peer(_t(b, "openpose")),
        lambda peer, b: _ce(peer(_t(b, "openpose")).reshape(-1, 9), torch.from_numpy(labels_BT).reshape(-1)),
    )


WEIGHTS = (5.0, 1.0, 1.0, 1.0, 2.0, 2.0)  # the peer's default loss weights a, b, g, d, p, e (a = 5: the thesis's)
TERMS = ("hal", "ce_2d", "ce_hal", "ce_3d", "ce_hal_2d", "ce_2d_3d")  # the JAX metrics of the six terms, in order


def hallucination_case(dtype: str) -> Case:
    """The three Res-TCN streams (2D F = 100, 3D F = 150) at T = 32, batch 3; the six-term loss with the peer's
    weights and its hallucination-term reduction (summed over channels and frames: ``hal_reduction="sum"``)."""
    net = res_tcn.ResTCNConfig(num_classes=60, dropout=0.0, dtype=dtype)
    config = hallucination.HallucinationConfig(net2d=net, net3d=net, hal_reduction="sum")
    task = hallucination.task(config, ("x2d", "x3d"), losses.LossWeights(*WEIGHTS))
    peer_loss = lambda peer, b, w: peer.loss(_t(b, "x2d"), _t(b, "x3d"), _t(b, "label").long(), w)  # noqa: E731
    one_hot = lambda i: tuple(float(i == j) for j in range(len(TERMS)))  # noqa: E731
    return Case(
        task,
        torch_reference.Hallucination(classes=60, dropout=0.0),
        _batch(np.random.default_rng(2), {"x2d": (3, 32, 100), "x3d": (3, 32, 150)}, 60),
        lambda peer, b: (peer.net2d(_t(b, "x2d")), peer.hal(_t(b, "x2d")), peer.net3d(_t(b, "x3d"))),
        lambda peer, b: peer_loss(peer, b, WEIGHTS),
        lambda out: (out.logits_2d_BK, out.logits_hal_BK, out.logits_3d_BK),
        lambda peer, b: {name: peer_loss(peer, b, one_hot(i)) for i, name in enumerate(TERMS)},
    )


def stgcn_case(dtype: str) -> Case:
    """ST-GCN++ at the peer's NTU-60 plan (2 persons x 25 joints x 3, 60 classes) at T = 16, batch 2."""
    m, j, d = torch_stgcn.PERSONS, torch_stgcn.JOINTS, torch_stgcn.COORDS
    config = st_gcn.STGCNConfig(num_classes=torch_stgcn.CLASSES, persons=m, joints=j, coords=d, dtype=dtype)

    def peer_input(b):  # (B, T, M*J*D) -> the peer's (N, M, T, V, C)
        x = b["x3d"]
        return torch.from_numpy(np.ascontiguousarray(x.reshape(*x.shape[:2], m, j, d).transpose(0, 2, 1, 3, 4)))

    return Case(
        st_gcn.task(config),
        torch_stgcn.STGCN(),
        _batch(np.random.default_rng(3), {"x3d": (2, 16, m * j * d)}, torch_stgcn.CLASSES),
        lambda peer, b: peer(peer_input(b)),
        lambda peer, b: _ce(peer(peer_input(b)), _t(b, "label")),
    )


CASES = {
    "restcn": (restcn_case, restcn_leaves),
    "lstm": (lstm_case, lstm_leaves),
    "hallucination": (hallucination_case, hallucination_leaves),
    "stgcn": (stgcn_case, stgcn_leaves),
}


@functools.cache
def model_variables(name: str) -> dict:
    """The JAX model's variables (float32 numpy, ``draw_variables``), once per model."""
    task = CASES[name][0]("float32").task
    example = [np.zeros((1, 8, features), np.float32) for features in STREAM_FEATURES[name]]
    init = lambda *inputs: task.model.init(jax.random.key(0), *inputs, train=False)  # noqa: E731
    return draw_variables(jax.eval_shape(init, *example, np.ones((1, 8), np.float32)), seed=len(name))


STREAM_FEATURES = {"restcn": (150,), "lstm": (100,), "hallucination": (100, 150), "stgcn": (150,)}


def build(name: str, dtype: str = "float32") -> tuple[Case, list[Leaf], dict]:
    """The case, its mapping and the JAX variables, copied into the peer; in ``dtype``."""
    make, leaves_of = CASES[name]
    torch.manual_seed(0)
    case = make(dtype)
    leaves = leaves_of(case.peer)
    variables = model_variables(name)
    load_peer(case.peer, variables, leaves)
    if dtype == "float64":
        variables = jax.tree_util.tree_map(lambda a: a.astype(np.float64), variables)
        batch = {k: v.astype(np.float64) if v.dtype == np.float32 else v for k, v in case.batch.items()}
        case = dataclasses.replace(case, peer=case.peer.double(), batch=batch)
    return case, leaves, variables


def _apply(case: Case, variables: dict, train: bool) -> tuple[Any, dict]:
    """(outputs, updated variables: the batch statistics of a training forward, else none)."""
    inputs = [jnp.asarray(case.batch[s]) for s in case.task.streams]
    apply = lambda **kw: case.task.model.apply(variables, *inputs, jnp.asarray(case.batch["mask"]), train=train, **kw)  # noqa: E731
    return apply(mutable=["batch_stats"]) if train and "batch_stats" in variables else (apply(), {})


def _numpy(tree) -> Any:
    return jax.tree_util.tree_map(lambda t: t.detach().numpy() if isinstance(t, torch.Tensor) else np.asarray(t), tree)


def _assert_logits(got, expected, what: str, rtol: float) -> None:
    got, expected = jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(_numpy(expected))
    assert len(got) == len(expected)
    for i, (a, b) in enumerate(zip(got, expected)):
        assert_close(a, b, f"{what} {i}", rtol=rtol)


def check_inference(name: str) -> None:
    """Running statistics, no dropout: the same logits from the same weights (and, for the hallucination net,
    each of the six loss terms and their weighted sum)."""
    case, _, variables = build(name)
    outputs, _ = jax.jit(lambda v: _apply(case, v, train=False))(variables)
    case.peer.eval()
    with torch.no_grad():
        _assert_logits(case.jax_logits(outputs), case.torch_logits(case.peer, case.batch), f"{name} logits", RTOL)
        if case.torch_terms is not None:
            total, terms = case.task.loss_fn(outputs, case.batch, variables["params"], case.task.weights)
            for term, value in case.torch_terms(case.peer, case.batch).items():
                assert_close(terms[term], value.item(), f"{name} loss term {term}", rtol=RTOL)
            assert_close(total, case.torch_loss(case.peer, case.batch).item(), f"{name} loss", rtol=RTOL)


def check_training(name: str, dtype: str) -> None:
    """Batch statistics, dropout 0: the same logits and loss, a gradient per parameter, and the same updated BN
    running statistics (torch mixes in the unbiased batch variance, flax the biased one: converted here)."""
    rtol = RTOL if dtype == "float32" else RTOL_FLOAT64
    with jax.enable_x64(dtype == "float64"):
        case, leaves, variables = build(name, dtype)

        def loss(params):
            outputs, updates = _apply(case, {**variables, "params": params}, train=True)
            value, _ = case.task.loss_fn(outputs, case.batch, params, case.task.weights)
            return value, (outputs, updates)

        (value, (outputs, updates)), grads = jax.jit(jax.value_and_grad(loss, has_aux=True))(variables["params"])

    peer = copy.deepcopy(case.peer).train()  # the training-mode logits, on a copy (they update the statistics)
    with torch.no_grad():
        _assert_logits(case.jax_logits(outputs), case.torch_logits(peer, case.batch), f"{name} logits", rtol)

    sizes = {}  # per torch BatchNorm: how many values each channel's batch statistics pool (Bessel's correction)
    hooks = [
        m.register_forward_pre_hook(
            lambda _, args, key=key: sizes.__setitem__(key, args[0].numel() // args[0].shape[1])
        )
        for key, m in case.peer.named_modules()
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
    ]
    case.peer.train()
    torch_value = case.torch_loss(case.peer, case.batch)
    torch_value.backward()
    for hook in hooks:
        hook.remove()
    assert_close(value, torch_value.item(), f"{name} loss", rtol=rtol)

    torch_params = dict(case.peer.named_parameters())
    scale = max(np.abs(p.grad.numpy()).max() for p in torch_params.values())
    for leaf in leaves:
        if leaf.collection == "params":
            expected = leaf.to_jax(torch_params[leaf.torch_name].grad.numpy())
            what = f"{name} d loss / d {'/'.join(leaf.path)}"
            assert_close(_get(grads, leaf.path), expected, what, rtol=rtol, scale=scale)
    for extra in EXTRA:  # torch's second LSTM bias adds to the same gate inputs as the first: the same gradient
        if extra in torch_params:
            first = torch_params[extra.replace("_hh_", "_ih_")].grad.numpy()
            assert_close(torch_params[extra].grad.numpy(), first, extra, rtol=rtol)

    buffers = dict(case.peer.named_buffers())
    for leaf in leaves:
        if leaf.collection != "batch_stats":
            continue
        module_name = leaf.torch_name.rpartition(".")[0]
        module = case.peer.get_submodule(module_name)
        momentum = 1.0 - module.momentum  # flax keeps momentum x the old value, torch mixes in momentum x the new
        config = case.task.config.net2d if name == "hallucination" else case.task.config
        assert (config.bn_momentum, config.bn_epsilon) == pytest.approx((momentum, module.eps))
        old, new = _get(variables["batch_stats"], leaf.path), np.asarray(_get(updates["batch_stats"], leaf.path))
        if leaf.path[-1] == "var":  # the batch's biased variance, made unbiased as torch mixes it in
            n = sizes[module_name]
            new = momentum * old + (new - momentum * old) * n / (n - 1)
        assert_close(new, buffers[leaf.torch_name].numpy(), f"{name} running {'/'.join(leaf.path)}", rtol=rtol)


@pytest.mark.parametrize("name", ["restcn", "lstm", "hallucination"])
def test_inference_logits_equal_the_peers(name):
    check_inference(name)


@pytest.mark.parametrize("name", ["restcn", "lstm", "hallucination"])
def test_a_training_forward_its_gradients_and_running_statistics_equal_the_peers(name):
    check_training(name, "float32")


def test_stgcn_inference_logits_equal_the_peers():
    check_inference("stgcn")


def test_stgcn_training_forward_gradients_and_running_statistics_equal_the_peers_in_float64():
    """In float64 on both sides (the JAX model computing in float64 under JAX's x64 mode): see the module's
    docstring for why ST-GCN++'s float32 gradients cannot be compared."""
    check_training("stgcn", "float64")
