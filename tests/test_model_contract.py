"""Adding a model is its module and one registry line: a tiny model defined in this file (a per-frame Dense, a
masked mean pool and a Dense head) trains, sweeps, exports to ONNX, predicts, and serves as a hallucination
backbone through the generic CLIs, with nothing of it anywhere else.

This module is the model (its spec and its network at once: ``MODULE`` is left to the base). The fixture adds
its one ``REGISTRY`` line and removes it again. Each of its spec's declarations shows in a run: the recipe
entry in the learning rate, ``TRAIN_DEFAULTS`` in the optimiser, ``EXPORT`` in the ONNX file, ``BACKBONE`` in
``--backbone meanpool``.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxgest import argtypes, models
from jaxgest.errors import UserError
from jaxgest.models import base, losses
from jaxgest.models.base import Flag
from jaxgest.models.task import Task

# --------------------------------------------------------------------------- the model: only what differs

NAME = "meanpool"
STREAMS = ("x3d",)
FLAGS = (Flag("width", argtypes.positive_int, 8, "channels of the per-frame projection", metavar="C"),)
TRAIN_DEFAULTS = {"optimizer": "adam"}
RECIPES = {"default": {"learning_rate": 0.03}}
EXPORT = {"sequence": "onnx_graph"}
BACKBONE = True


@dataclasses.dataclass(frozen=True)
class MeanPoolConfig:
    num_classes: int = 3
    width: int = 8
    dropout: float = 0.0  # a backbone's config has dropout and dtype (the hallucination net sets them)
    dtype: str = "float32"

    @property
    def layer_names(self) -> tuple[str, ...]:
        return ("final",)  # the pre-pool activation, (B, T, width)

    def activation_geometry(self, layer: str) -> tuple[int, int]:
        return self.width, 1


class MeanPool(nn.Module):
    config: MeanPoolConfig

    @nn.compact
    def __call__(self, x_BTF, mask_BT, *, train: bool = False, capture: str | None = None):
        h_BTC = nn.relu(nn.Dense(self.config.width, name="proj")(x_BTF)) * mask_BT[..., None]
        pooled_BC = h_BTC.sum(1) / jnp.maximum(mask_BT.sum(1, keepdims=True), 1.0)
        logits_BK = nn.Dense(self.config.num_classes, name="head")(pooled_BC)
        return logits_BK if capture is None else (logits_BK, (h_BTC, mask_BT))


Config, Model = MeanPoolConfig, MeanPool


def task(config: MeanPoolConfig, streams=STREAMS, weights: Any = None) -> Task:
    """Cross-entropy + l2 * |head kernel|^2 (l2: a loss weight, so a sweep has something to sweep)."""
    if len(tuple(streams)) != 1:
        raise UserError(f"meanpool reads one stream, got {streams}")

    def loss_fn(logits_BK, batch, params, weights):
        ce = losses.cross_entropy(logits_BK, batch["label"], batch["weight"])
        reg = jnp.sum(params["head"]["kernel"] ** 2)
        acc = losses.accuracy(logits_BK, batch["label"], batch["weight"])
        return ce + weights["l2"] * reg, {"ce": ce, "accuracy": acc}

    return Task(
        name=NAME,
        model=MeanPool(config),
        streams=tuple(streams),
        loss_fn=loss_fn,
        predict_fn=lambda logits_BK, batch: {NAME: logits_BK.argmax(-1)},
        primary=NAME,
        weights={"l2": jnp.asarray((weights or {}).get("l2", 1e-3), jnp.float32)},
        config=config,
        scores_fn=lambda logits_BK, batch: jax.nn.softmax(logits_BK, -1),
    )


def build(options, *, num_classes, streams, freeze=None, frame_shapes=None) -> Task:
    return task(MeanPoolConfig(num_classes=num_classes, width=options["width"]), streams)


def onnx_graph(config: MeanPoolConfig, variables: dict, normalizer: Any):
    """x (B, T, F) raw features, mask (B, T) -> probs, logits (B, K), written with the onnx helper API alone."""
    import onnx
    from onnx import helper, numpy_helper

    from jaxgest.serving import export

    p = variables["params"]
    consts = {
        "mean": normalizer.mean_F,
        "std": normalizer.std_F,
        "wp": p["proj"]["kernel"],
        "bp": p["proj"]["bias"],
        "wh": p["head"]["kernel"],
        "bh": p["head"]["bias"],
        "one": 1.0,
    }
    inits = [numpy_helper.from_array(np.asarray(v, np.float32), k) for k, v in consts.items()]
    inits += [numpy_helper.from_array(np.asarray(v, np.int64), k) for k, v in {"t": [1], "c": [2]}.items()]
    n = helper.make_node
    nodes = [
        n("Sub", ["x", "mean"], ["xc"]),
        n("Div", ["xc", "std"], ["xn"]),
        n("MatMul", ["xn", "wp"], ["hw"]),
        n("Add", ["hw", "bp"], ["hb"]),
        n("Relu", ["hb"], ["h"]),
        n("Unsqueeze", ["mask", "c"], ["m"]),
        n("Mul", ["h", "m"], ["hm"]),
        n("ReduceSum", ["hm", "t"], ["s"], keepdims=0),
        n("ReduceSum", ["mask", "t"], ["count"], keepdims=1),
        n("Max", ["count", "one"], ["count1"]),
        n("Div", ["s", "count1"], ["pooled"]),
        n("MatMul", ["pooled", "wh"], ["lw"]),
        n("Add", ["lw", "bh"], ["logits"]),
        n("Softmax", ["logits"], ["probs"], axis=-1),
    ]
    f, k = len(normalizer.mean_F), config.num_classes
    io = lambda name, shape: helper.make_tensor_value_info(name, onnx.TensorProto.FLOAT, shape)  # noqa: E731
    graph = helper.make_graph(
        nodes,
        NAME,
        [io("x", ["B", "T", f]), io("mask", ["B", "T"])],
        [io("probs", ["B", k]), io("logits", ["B", k])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", export.OPSET)])
    onnx.checker.check_model(model)
    return model


__getattr__ = base.supply(__name__)  # config_from_dict, train_defaults, predictor, record_flags, MODULE: the base's

# --------------------------------------------------------------------------- the proof


@pytest.fixture
def registered(monkeypatch):
    """The model's one registry line, for this test only."""
    monkeypatch.setitem(models.REGISTRY, NAME, __name__)
    yield
    assert models.REGISTRY[NAME] == __name__


FAST = ["--frames", "16", "--batch_size", "4", "--log_every", "1", "--no_progress"]


def test_the_base_supplies_the_rest_of_the_contract(registered):
    spec, module = models.spec(NAME), models.get(NAME)
    assert spec is module and module.MODULE == __name__
    cfg = MeanPoolConfig(num_classes=4, width=5)
    assert module.config_from_dict(json.loads(json.dumps(dataclasses.asdict(cfg)))) == cfg
    with pytest.raises(UserError, match="meanpool model_config: unknown fields \\['depth'\\]"):
        module.config_from_dict({"depth": 2})
    assert module.train_defaults(cfg) == {"optimizer": "adam"}
    assert module.record_flags({"num_classes": 4, "width": 5, "dtype": "float32"}, {"l2": 0.1}) == {"width": 5}
    assert NAME in models.backbones() and NAME in models.BACKBONES
    variables = MeanPool(cfg).init(jax.random.key(0), jnp.zeros((1, 3, 6)), jnp.ones((1, 3)))
    x, mask = jnp.ones((2, 3, 6)), jnp.array([[1, 1, 0], [1, 0, 0]], jnp.float32)
    np.testing.assert_allclose(
        module.predictor(cfg, variables)(x, mask),
        jax.nn.softmax(MeanPool(cfg).apply(variables, x, mask), -1),
        atol=1e-6,
    )


def test_a_model_in_one_file_trains_sweeps_exports_and_predicts(registered, tiny_dataset, tmp_path, capsys):
    pytest.importorskip("onnxruntime")
    from experiments import export as export_cli
    from experiments import predict as predict_cli
    from experiments import sweep as sweep_cli
    from experiments import train as train_cli

    run = tmp_path / "run"
    train_cli.main(
        [
            "--model",
            NAME,
            "--width",
            "6",
            "--data",
            str(tiny_dataset),
            "--steps",
            "3",
            "--eval_every",
            "3",
            *FAST,
            "--workdir",
            str(run),
        ]
    )
    record = json.loads((run / "run.json").read_text())
    assert record["task"] == NAME and record["model_config"]["width"] == 6
    assert record["train_config"]["learning_rate"] == 0.03  # the spec's entry of the default recipe
    assert record["train_config"]["optimizer"] == "adam"  # the spec's TRAIN_DEFAULTS, through the base
    # --config RUN_DIR repeats the run: the base's record_flags gives its flags back
    train_cli.main(["--config", str(run), "--workdir", str(tmp_path / "again"), "--steps", "1", "--eval_every", "1"])
    assert json.loads((tmp_path / "again" / "run.json").read_text())["model_config"] == record["model_config"]

    results = sweep_cli.main(
        [
            "--model",
            NAME,
            "--data",
            str(tiny_dataset),
            "--steps",
            "2",
            "--eval_every",
            "2",
            *FAST,
            "--grid",
            "l2=0,0.5",
            "--workdir",
            str(tmp_path / "sweep"),
        ]
    )
    assert sorted(r["weights"]["l2"] for r in results["rows"]) == [0.0, 0.5]

    out = tmp_path / "deploy" / "meanpool.onnx"
    written = export_cli.main(["--workdir", str(run), "--out", str(out)])
    assert sorted(p.rsplit("/", 1)[-1] for p in map(str, written)) == ["meanpool.json", "meanpool.onnx"]

    recording = tmp_path / "one.npz"
    np.savez(recording, x3d=np.random.default_rng(0).normal(size=(20, 1, 4, 3)).astype(np.float32))
    capsys.readouterr()
    tops = {}
    for flag, source in (("--workdir", run), ("--model", out)):  # the JAX predictor (the base's) and the export
        predict_cli.main([flag, str(source), str(recording), "--json", "--top", "3"])
        (line,) = capsys.readouterr().out.splitlines()
        tops[flag] = {t["class"]: t["probability"] for t in json.loads(line)["top"]}  # all 3 classes
    jax_probs, onnx_probs = tops["--workdir"], tops["--model"]
    assert sorted(jax_probs) == sorted(onnx_probs) == ["c0", "c1", "c2"]
    np.testing.assert_allclose([onnx_probs[c] for c in jax_probs], list(jax_probs.values()), atol=1e-5)


def test_a_registered_backbone_carries_the_hallucination_net(registered, tiny_dataset, tmp_path):
    from experiments import train as train_cli

    run = tmp_path / "hal"
    train_cli.main(
        [
            "--model",
            "hallucination",
            "--backbone",
            NAME,
            "--data",
            str(tiny_dataset),
            "--steps",
            "2",
            "--eval_every",
            "2",
            *FAST,
            "--workdir",
            str(run),
        ]
    )
    record = json.loads((run / "run.json").read_text())
    assert record["model_config"]["backbone"] == NAME and record["model_config"]["net2d"]["width"] == 8
    assert models.task_from_record(record).config.net3d == MeanPoolConfig(num_classes=3)
