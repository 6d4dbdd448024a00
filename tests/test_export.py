"""ONNX export == the JAX models in onnxruntime: Res-TCN, the 2D-only hallucination predictor (no 3D weights
in the file), the LSTM over whole sequences and as a streaming step, on variable lengths with padding."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("onnx")
ort = pytest.importorskip("onnxruntime")

from conftest import NTU_FIXTURES, OPENPOSE_FIXTURE  # noqa: E402
from experiments import export as export_cli  # noqa: E402
from experiments import online as online_cli  # noqa: E402
from experiments import predict as predict_cli  # noqa: E402
from jaxgest import serving  # noqa: E402
from jaxgest.data import pipeline as data  # noqa: E402
from jaxgest.errors import UserError  # noqa: E402
from jaxgest.models import hallucination, lstm, res_tcn  # noqa: E402
from jaxgest.serving import export
from jaxgest.serving import onnx_runtime as runtime
from jaxgest.serving import streaming as online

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
        lambda p, a: (
            rng.uniform(0.5, 2.0, a.shape).astype(np.float32)
            if p[-1].key == "var"
            else 0.3 * rng.standard_normal(a.shape).astype(np.float32)
        ),
        v["batch_stats"],
    )
    return {"params": jax.tree_util.tree_map(np.asarray, v["params"]), "batch_stats": stats}


@pytest.mark.parametrize("t, split", [(17, False), (24, True)])
def test_restcn_graph_equals_jax_and_ignores_padding(t, split):
    cfg = res_tcn.ResTCNConfig(num_classes=K, stem_filters=8, units=UNITS, split_residual=split)
    v, norm = _restcn_variables(cfg), _normalizer()
    x, mask = _batch(t, [t, t - 5, 1])
    expected = np.asarray(jax.jit(res_tcn.ResTCN(cfg).apply)(v, norm(x), mask))
    sess = _session(export.restcn_graph(cfg, v, norm))
    logits, probs = sess.run(["logits", "probs"], {"x": x, "mask": mask})
    np.testing.assert_allclose(logits, expected, atol=ATOL)
    np.testing.assert_allclose(probs, np.asarray(jax.nn.softmax(expected)), atol=ATOL)
    short = sess.run(["probs"], {"x": x[1:2, : t - 5], "mask": mask[1:2, : t - 5]})[0]  # the same sequence, unpadded
    np.testing.assert_allclose(short, probs[1:2], atol=ATOL)


def test_hallucination_graph_is_2d_only_and_equals_jax():
    net2d = res_tcn.ResTCNConfig(num_classes=K, stem_filters=8, units=UNITS[2:4])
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
    jax_TK = online.JaxRecogniser.create(cfg, v["params"], norm, stream="x").run(x[0])
    meta = {"classes": [str(k) for k in range(K)], "stream": "x", "num_features": F, "state_shape": [2, 2, 1, 8]}
    onnx_TK = runtime.OnnxRecogniser(meta, sess).run(x[0])
    np.testing.assert_allclose(onnx_TK, jax_TK, atol=ATOL)
    # batch of two streams at once, state as an explicit (L, 2, B, H) input and output
    state = np.zeros((2, 2, 2, 8), np.float32)
    for t in range(5):
        probs, state = sess.run(["probs", "state_out"], {"x": np.stack([x[0, t], x[0, t]]), "state": state})
        np.testing.assert_allclose(probs, np.stack([jax_TK[t]] * 2), atol=ATOL)


# --------------------------------------------------------------------------- a run's export, the CLIs


def _export(run, tmp_path, name):
    out = tmp_path / f"{name}.onnx"
    written = export_cli.main(["--workdir", str(run), "--out", str(out)])
    return out, [Path(w).name for w in written]


def test_exported_runs_classify_recordings_like_the_jax_runs(
    tiny_restcn_run, tiny_hallucination_run, tiny_lstm_run, tmp_path
):
    cases = [
        (tiny_restcn_run, "restcn", NTU_FIXTURES),
        (tiny_hallucination_run, "hal", NTU_FIXTURES),
        (tiny_lstm_run, "lstm", (OPENPOSE_FIXTURE,)),
    ]
    for run, name, inputs in cases:
        out, written = _export(run, tmp_path, name)
        assert written == ([f"{name}.onnx", f"{name}.step.onnx"] if name == "lstm" else [f"{name}.onnx"]) + [
            f"{name}.json"
        ]
        onnx_clf, jax_clf = serving.load_classifier(out), serving.load_classifier(run)
        assert onnx_clf.meta["graphs"]["sequence"] == f"{name}.onnx" and onnx_clf.classes == jax_clf.classes
        raws = [raw for path in inputs for _, raw in predict_cli.recordings(Path(path), onnx_clf.stream)]
        np.testing.assert_allclose(onnx_clf.probabilities(raws), jax_clf.probabilities(raws), atol=ATOL)


def test_predict_cli_both_paths_and_input_kinds(tiny_restcn_run, tmp_path, capsys):
    out, _ = _export(tiny_restcn_run, tmp_path, "restcn")
    capsys.readouterr()
    x3d = predict_cli.recordings(NTU_FIXTURES[1], "x3d").__next__()[1]
    np.savez(tmp_path / "one.npz", x3d=x3d)
    np.savez(
        tmp_path / "arrays.npz", x=np.stack([x3d[:40], x3d[:40]]), y=np.zeros(2, np.int64), lengths=np.array([40, 25])
    )
    inputs = [str(NTU_FIXTURES[0]), str(tmp_path / "one.npz"), str(tmp_path / "arrays.npz")]
    by_source = {}
    for flag, source in (("--workdir", tiny_restcn_run), ("--model", out)):
        predict_cli.main([flag, str(source), *inputs, "--json", "--top", "2"])
        by_source[flag] = [json.loads(l) for l in capsys.readouterr().out.splitlines()]
    a, b = by_source["--workdir"], by_source["--model"]
    assert [(r["input"], r["id"], r["frames"], r["window"]) for r in a] == [  # the run's window: its first 40 frames
        (inputs[0], NTU_FIXTURES[0].stem, 82, 40),
        (inputs[1], "one", 70, 40),
        (inputs[2], "0", 40, 40),
        (inputs[2], "1", 25, 25),
    ]
    assert [[t["class"] for t in r["top"]] for r in a] == [[t["class"] for t in r["top"]] for r in b]
    np.testing.assert_allclose(
        [[t["probability"] for t in r["top"]] for r in a], [[t["probability"] for t in r["top"]] for r in b], atol=ATOL
    )
    # the npz of one recording equals the .skeleton file it came from
    np.testing.assert_allclose(
        a[1]["top"][0]["probability"],
        predict_cli.main(["--model", str(out), str(NTU_FIXTURES[1]), "--json"])[0]["top"][0]["probability"],
        atol=ATOL,
    )
    capsys.readouterr()


def test_predict_cli_names_bad_inputs_and_goes_on(tiny_restcn_run, tmp_path, capsys):
    bad = tmp_path / "bad.skeleton"
    bad.write_text("2\r\n1\r\n")
    (tmp_path / "junk.npz").write_text("not a zip")
    np.savez(tmp_path / "other.npz", openpose=np.zeros((5, 50, 3), np.float32))
    (tmp_path / "empty").mkdir()
    inputs = [
        str(bad),
        str(tmp_path / "junk.npz"),
        str(tmp_path / "other.npz"),
        str(OPENPOSE_FIXTURE),
        str(tmp_path / "nothing.txt"),
        str(tmp_path / "gone.skeleton"),
        str(tmp_path / "empty"),
        str(NTU_FIXTURES[0]),
    ]
    with pytest.raises(SystemExit) as e:
        predict_cli.main(["--workdir", str(tiny_restcn_run), *inputs])
    assert e.value.code == 1  # unreadable inputs are user errors; the readable one is still classified
    out, err = capsys.readouterr()
    assert out.startswith(f"{NTU_FIXTURES[0]}[{NTU_FIXTURES[0].stem}]: ") and len(out.splitlines()) == 1
    errors = err.splitlines()
    assert len(errors) == 7 and all(l.startswith("error: ") for l in errors)
    for path, line in zip(inputs, errors):
        assert path in line
    assert "the model reads 'x3d'" in errors[3]
    with pytest.raises(SystemExit, match="no such model file"):
        predict_cli.main(["--model", str(tmp_path / "none.onnx"), str(NTU_FIXTURES[0])])


def test_online_cli_from_the_export_prints_the_jax_lines(tiny_lstm_run, tmp_path, capsys):
    out, _ = _export(tiny_lstm_run, tmp_path, "lstm")
    capsys.readouterr()
    runs = {}
    for flag, source in (("--workdir", tiny_lstm_run), ("--model", out), ("--model", out.with_suffix(".step.onnx"))):
        online_cli.main([flag, str(source), "--keypoints", str(OPENPOSE_FIXTURE)])
        runs[str(source)] = [json.loads(l) for l in capsys.readouterr().out.splitlines()]
    jax_lines, onnx_lines, step_lines = runs.values()
    assert len(jax_lines) == len(onnx_lines) == 116
    same = lambda lines: [{k: v for k, v in l.items() if k not in ("step_ms", "probability")} for l in lines[:-1]]  # noqa: E731
    assert same(jax_lines) == same(onnx_lines) == same(step_lines)
    np.testing.assert_allclose(
        [l["probability"] for l in jax_lines[:-1]], [l["probability"] for l in onnx_lines[:-1]], atol=2e-5
    )
    assert jax_lines[-1]["summary"]["commands"] == onnx_lines[-1]["summary"]["commands"]


def test_one_protocol_both_backends_through_one_loader(tiny_lstm_run, tmp_path):
    from jaxgest.serving import live
    from jaxgest.serving import recogniser as protocol

    out, _ = _export(tiny_lstm_run, tmp_path, "lstm")
    recs = [serving.load_recogniser(p) for p in (tiny_lstm_run, out, out.with_suffix(".step.onnx"))]  # chosen by path
    assert [type(r).__name__ for r in recs] == ["JaxRecogniser", "OnnxRecogniser", "OnnxRecogniser"]
    windows = [live.WindowRecogniser(serving.load_classifier(p), 8, 3) for p in (tiny_lstm_run, out)]
    assert all(isinstance(r, protocol.Recogniser) for r in recs + windows)
    assert len({(r.classes, r.stream) for r in recs + windows}) == 1 and recs[0].num_features == recs[1].num_features
    frames = predict_cli.recordings(OPENPOSE_FIXTURE, "openpose").__next__()[1][:20]  # raw (T, 50, 3) keypoints
    for group in (recs, windows):
        probs = []
        for rec in group:
            rec.warm_up()
            run_TK = rec.run(np.stack([rec.features(f) for f in frames]))
            state, by_step = rec.init_state(), []
            for f in frames:
                state, p = rec.step(state, rec.features(f))
                by_step.append(np.asarray(p))
            np.testing.assert_allclose(run_TK, np.stack(by_step), atol=1e-6)  # run is the loop over step
            probs.append(run_TK)
        assert probs[0].shape == (len(frames), len(group[0].classes))
        for other in probs[1:]:
            np.testing.assert_allclose(other, probs[0], atol=ATOL)  # the same frames, the same probabilities
    bad = frames[0].copy()
    bad[4] = [np.inf, 0.0, 1.0]  # a detected wrist beyond float32 (not a reference joint: those zero the frame)
    for rec in recs + windows:  # one frame check: a wrong frame is one UserError, never a step
        with pytest.raises(UserError, match=r"7, 3\)"):
            rec.features(np.zeros((7, 3), np.float32))
        with pytest.raises(UserError, match="NaN or inf"):
            rec.features(bad)
    with pytest.raises(UserError, match="step and data apply to a run directory"):
        serving.load_recogniser(out, step=1)
    with pytest.raises(UserError, match="run.json"):  # the flag names the backend, whatever the path looks like
        serving.load_classifier(out, backend="jax")


def test_the_runtime_clis_never_import_jax(tiny_lstm_run, tmp_path):
    out, _ = _export(tiny_lstm_run, tmp_path, "lstm")
    shim = tmp_path / "shim" / "jax"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ImportError('jax is blocked in this test')\n")
    root = Path(__file__).parent.parent
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(shim.parent), str(root)])}
    probe = subprocess.run([sys.executable, "-c", "import jax"], env=env, capture_output=True, text=True)
    assert "jax is blocked" in probe.stderr
    for argv in (
        ["experiments.online", "--model", str(out), "--keypoints", str(OPENPOSE_FIXTURE), "--quiet"],
        ["experiments.predict", "--model", str(out), str(OPENPOSE_FIXTURE), "--json"],
    ):
        done = subprocess.run(
            [sys.executable, "-m", *argv], env=env, capture_output=True, text=True, cwd=root, timeout=120
        )
        assert done.returncode == 0, done.stderr
        last = json.loads(done.stdout.splitlines()[-1])
        assert last["summary"]["frames"] == 115 if "summary" in last else last["window"] == 64
    code = (
        "import sys; from jaxgest import serving; r = serving.load_recogniser(sys.argv[1]); "
        "c = serving.load_classifier(sys.argv[1]); print(type(r).__name__, len(c.classes), 'jax' in sys.modules)"
    )
    done = subprocess.run(
        [sys.executable, "-c", code, str(out)], env=env, capture_output=True, text=True, cwd=root, timeout=120
    )
    assert done.returncode == 0 and done.stdout.split()[::2] == ["OnnxRecogniser", "False"], (
        done.stderr
    )  # chosen by path


def test_latency_benchmark_runs_both_paths():
    from benchmarks import online_latency

    lines = online_latency.main(
        ["--frames", "5", "--warmup", "1", "--hidden", "8", "--window", "16", "--window_calls", "1", "--async_dispatch"]
    )
    assert [(l["benchmark"], l["impl"]) for l in lines] == [
        ("online_latency", "jax"),
        ("online_latency", "onnxruntime"),
        ("restcn_window", "jax"),
        ("restcn_window", "onnxruntime"),
    ]
    assert all(l["frames"] >= 1 and l["p99_ms"] > 0 for l in lines)
