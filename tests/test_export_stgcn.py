"""ST-GCN++'s ONNX export == the JAX model in onnxruntime, on variable lengths with garbage in the padding."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from conftest import variables_without_compiling  # noqa: E402
from jaxgest import models  # noqa: E402
from jaxgest.data import pipeline as data  # noqa: E402
from jaxgest.models import st_gcn  # noqa: E402
from jaxgest.serving import export
from jaxgest.serving import onnx_runtime as runtime

ATOL = 1e-5  # onnxruntime vs XLA in float32: the same sums in another order
CFG = st_gcn.STGCNConfig(
    num_classes=5,
    persons=2,
    joints=4,
    coords=3,
    parents=(0, 0, 1, 1),
    graph="custom",
    blocks=((12, 1), (12, 1), (24, 2), (24, 1), (36, 2)),
)


def _variables(cfg, seed=0):
    """Parameters drawn at ``init``'s scales (tests/conftest.py), non-trivial batch statistics (fresh ones are mean 0,
    var 1) and the graph's adjacency moved off its initial value."""
    f = cfg.persons * cfg.joints * cfg.coords
    v = variables_without_compiling(st_gcn.STGCN(cfg), jnp.zeros((1, 8, f)), jnp.ones((1, 8)), seed=seed)
    rng = np.random.default_rng(seed)
    stats = jax.tree_util.tree_map_with_path(
        lambda p, a: (
            rng.uniform(0.5, 2.0, a.shape).astype(np.float32)
            if p[-1].key == "var"
            else 0.3 * rng.standard_normal(a.shape).astype(np.float32)
        ),
        v["batch_stats"],
    )
    params = jax.tree_util.tree_map_with_path(
        lambda p, a: (
            cfg.graph_adjacency() + 0.1 * rng.standard_normal(a.shape).astype(np.float32)
            if p[-1].key == "adjacency"
            else np.asarray(a)
        ),
        v["params"],
    )
    return {"params": params, "batch_stats": stats}


@pytest.mark.parametrize("t", [17, 24])
def test_stgcn_graph_equals_jax_and_ignores_padding(t):
    f = CFG.persons * CFG.joints * CFG.coords
    rng = np.random.default_rng(1)
    norm = data.Normalizer(rng.standard_normal(f).astype(np.float32), rng.uniform(0.5, 2.0, f).astype(np.float32))
    v = _variables(CFG)
    lengths = [t, t - 6, 1]
    x = (3 * rng.standard_normal((3, t, f)) + 1).astype(np.float32)
    mask = (np.arange(t)[None] < np.asarray(lengths)[:, None]).astype(np.float32)
    expected = np.asarray(jax.jit(st_gcn.STGCN(CFG).apply)(v, norm(x), mask))
    graph = export.stgcn_graph(CFG, v, norm)
    sess = ort.InferenceSession(graph.SerializeToString(), providers=["CPUExecutionProvider"])
    logits, probs = sess.run(["logits", "probs"], {"x": x, "mask": mask})
    np.testing.assert_allclose(logits, expected, atol=ATOL)
    np.testing.assert_allclose(probs, np.asarray(jax.nn.softmax(expected)), atol=ATOL)
    short = sess.run(["probs"], {"x": x[1:2, : t - 6], "mask": mask[1:2, : t - 6]})[0]  # the same sequence, unpadded
    np.testing.assert_allclose(short, probs[1:2], atol=ATOL)


def test_one_person_and_the_ntu_graph_export():
    cfg = dataclasses.replace(CFG, persons=1, joints=25, parents=None, graph="NTU25", blocks=((8, 1), (16, 2)))
    v = _variables(cfg, seed=3)
    f = 25 * 3
    norm = data.Normalizer(np.zeros(f, np.float32), np.ones(f, np.float32))
    x = np.random.default_rng(2).standard_normal((2, 11, f)).astype(np.float32)
    mask = np.ones((2, 11), np.float32)
    sess = ort.InferenceSession(
        export.stgcn_graph(cfg, v, norm).SerializeToString(), providers=["CPUExecutionProvider"]
    )
    np.testing.assert_allclose(
        sess.run(["logits"], {"x": x, "mask": mask})[0],
        np.asarray(jax.jit(st_gcn.STGCN(cfg).apply)(v, x, mask)),
        atol=ATOL,
    )
    assert models.exporters("stgcn") == {"sequence": export.stgcn_graph} and runtime is not None


def test_a_hallucination_net_of_stgcn_streams_is_refused_in_one_line():
    from jaxgest.models import hallucination

    cfg = hallucination.HallucinationConfig(net2d=CFG, net3d=CFG, backbone="stgcn")
    with pytest.raises(export.ExportError, match="no ONNX export for the hallucination net with backbone 'stgcn'"):
        export.hallucination_graph(cfg, {}, None)


def test_an_exported_stgcn_run_classifies_recordings_like_the_jax_run(stgcn_cli_run, tmp_path):
    from experiments import export as export_cli
    from jaxgest import serving

    _, w = stgcn_cli_run  # trained through the CLI, its blocks those of run.json (tests/conftest.py)
    files = export_cli.main(["--workdir", str(w), "--out", str(tmp_path / "dep" / "g.onnx")])
    assert any(f.endswith("g.json") for f in files)
    raws = [np.random.default_rng(k).normal(size=(9 + 3 * k, 1, 4, 3)).astype(np.float32) for k in range(3)]
    np.testing.assert_allclose(
        serving.load_classifier(tmp_path / "dep" / "g.onnx").probabilities(raws),
        serving.load_classifier(w).probabilities(raws),
        atol=ATOL,
    )
