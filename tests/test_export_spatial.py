"""Deployment of runs trained with the default recipe (per-sample spatial normalisation: --center sample
--body_scale, no standardisation): the export's sidecar carries the normalisation, onnxruntime and the
JAX predictor apply it, and both equal the run's own evaluation on the same recordings; a streaming model
needs per-frame centring (--center frame) and is refused otherwise."""

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

from conftest import NTU_FIXTURES, TINY_UNITS  # noqa: E402
from experiments import configs  # noqa: E402
from experiments import export as export_cli  # noqa: E402
from experiments import predict as predict_cli  # noqa: E402
from jaxgest import (
    models,  # noqa: E402
    serving,
)
from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.errors import UserError  # noqa: E402
from jaxgest.models import res_tcn  # noqa: E402
from jaxgest.runs import checkpoint
from jaxgest.serving import classifier as inference
from jaxgest.serving import onnx_runtime as runtime
from jaxgest.serving import recogniser as protocol
from jaxgest.skeleton import layouts as skeleton
from jaxgest.training import loop as train

ATOL = 1e-5  # as tests/test_export.py: onnxruntime vs XLA in float32


def _train(dataset: Path, workdir: Path, model: str, stream: str, *flags: str, modality: str = "joint") -> Path:
    """A run with the CLI's recipe (default unless ``flags`` say otherwise), 4 steps, tiny model."""
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    argv = [
        "--data",
        str(dataset),
        "--model",
        model,
        "--stream",
        stream,
        "--steps",
        "4",
        "--batch_size",
        "4",
        "--frames",
        "40",
        "--eval_every",
        "4",
        "--log_every",
        "2",
        *flags,
    ]
    exp = configs.build(p.parse_args(argv + (["--hidden", "8"] if model == "lstm" else [])))
    task = exp.task
    if model == "restcn":  # the recipe's Res-TCN settings (label smoothing, ...) at a test's size
        task = res_tcn.task(dataclasses.replace(task.config, stem_filters=8, units=TINY_UNITS), stream)
    train.train_and_evaluate(task, dataclasses.replace(exp.data, modality=modality), exp.train, workdir, progress=False)
    return workdir


@pytest.fixture(scope="module")
def runs(tmp_path_factory, ntu_dataset):
    root = tmp_path_factory.mktemp("spatial_runs")
    return {
        "restcn-x3d": _train(ntu_dataset, root / "restcn-x3d", "restcn", "x3d"),  # the default recipe
        "lstm-x2d": _train(ntu_dataset, root / "lstm-x2d", "lstm", "x2d"),
        "lstm-x2d-frame": _train(
            ntu_dataset, root / "lstm-x2d-frame", "lstm", "x2d", "--center", "frame", "--no_body_scale"
        ),
        "restcn-x3d-bone_motion": _train(ntu_dataset, root / "restcn-x3d-bm", "restcn", "x3d", modality="bone_motion"),
        "lstm-x2d-frame-bone": _train(
            ntu_dataset, root / "lstm-x2d-fb", "lstm", "x2d", "--center", "frame", "--no_body_scale", modality="bone"
        ),
    }


def _export(run: Path, out: Path, *flags: str) -> Path:
    export_cli.main(["--workdir", str(run), "--out", str(out), *flags])
    return out


def _raw_split(ds: reader.Dataset, split: str, stream: str) -> tuple[list[np.ndarray], np.ndarray]:
    """The split's raw recordings (T, M, J, D) as stored, and their dataset indices."""
    flat, _, idx = data.load_split(ds, split, [stream])
    shape = ds.streams[stream]["shape"][1:]
    return [flat[stream][i].reshape(-1, *shape) for i in range(len(idx))], idx


def _evaluation(run: Path):
    """The run's JAX evaluation of its test split: training's pipeline (feature functions, normaliser, evaluation
    window) into the model's predictor, checked against the predictions the run wrote when it finished."""
    record, task, variables = inference.restore(run)
    dc = checkpoint.data_config_of(record)
    ds = reader.open_dataset(dc.path)
    streams, _, idx = data.load_split_normalized(dc, ds, dc.test_split, checkpoint.normalizers_of(record), task.streams)
    stream = dc.streams[0]
    x, mask = protocol.prepare([streams[stream][i] for i in range(len(idx))], record["train_config"]["frames"])
    probs = np.asarray(models.get(record["task"]).predictor(task.config, variables)(x, mask))
    probs = protocol.last_valid(probs, mask) if probs.ndim == 3 else probs
    written = np.load(run / "predictions.npz")
    assert written["ids"].tolist() == ds.ids[idx].tolist()
    np.testing.assert_array_equal(probs.argmax(-1), written[task.primary])
    return ds, stream, idx, probs


@pytest.mark.parametrize("name, dim", [("restcn-x3d", 3), ("lstm-x2d", 2)])
def test_default_recipe_export_equals_the_runs_evaluation(runs, name, dim, tmp_path):
    run = runs[name]
    out = _export(run, tmp_path / f"{name}.onnx")
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["version"] == runtime.SIDECAR_VERSION == 5 and meta["modality"] is None and meta["crop"] == "start"
    assert meta["spatial"] == {
        "center": "sample",
        "rotate": False,
        "scale": True,
        "point_shape": [2, 25, dim],
        "ref": {"root": 1, "up": [0, 20], "side": [8, 4], "scale": [0, 20]},
        "layout": "NTU25",
    }
    ds, stream, idx, expected = _evaluation(run)
    raws, raw_idx = _raw_split(ds, checkpoint.data_config_of(checkpoint.read_run(run)).test_split, stream)
    assert raw_idx.tolist() == idx.tolist() and len(raws) == 2
    onnx_clf, jax_clf = serving.load_classifier(out), serving.load_classifier(run)
    np.testing.assert_allclose(onnx_clf.probabilities(raws), expected, atol=ATOL)
    np.testing.assert_allclose(jax_clf.probabilities(raws), expected, atol=ATOL)
    # the test can fail: the same graphs without the normalisation answer otherwise
    unnormalised = protocol.Classifier({**onnx_clf.meta, "spatial": None}, onnx_clf.forward)
    assert np.abs(unnormalised.probabilities(raws) - expected).max() > 1e-3
    # the predict CLI on the recordings as an .npz of the arrays layout, from the export and from the run
    n, t = len(raws), max(len(r) for r in raws)
    x = np.zeros((n, t, *raws[0].shape[1:]), np.float32)
    for i, r in enumerate(raws):
        x[i, : len(r)] = r
    np.savez(tmp_path / "test.npz", x=x, y=np.zeros(n, np.int64), lengths=np.array([len(r) for r in raws]))
    for flag, source in (("--model", out), ("--workdir", run)):
        results = predict_cli.main([flag, str(source), str(tmp_path / "test.npz"), "--json", "--top", "2"])
        got = [{t["class"]: t["probability"] for t in r["top"]} for r in results]
        np.testing.assert_allclose([[g[c] for c in onnx_clf.classes] for g in got], expected, atol=ATOL)


def test_predict_on_a_skeleton_file_both_paths_agree(runs, tmp_path, capsys):
    run = runs["restcn-x3d"]
    out = _export(run, tmp_path / "restcn.onnx")
    a, b = (
        predict_cli.main([flag, str(src), *map(str, NTU_FIXTURES), "--json"])
        for flag, src in (("--workdir", run), ("--model", out))
    )
    assert [r["id"] for r in a] == [r["id"] for r in b] == [p.stem for p in NTU_FIXTURES]
    np.testing.assert_allclose(
        [[t["probability"] for t in r["top"]] for r in a], [[t["probability"] for t in r["top"]] for r in b], atol=ATOL
    )
    capsys.readouterr()


def test_the_dataset_manifest_is_read_where_the_run_or_data_says(runs, tmp_path):
    """The reference joints come from the dataset's layout: a moved dataset is named, then found through --data."""
    run = runs["restcn-x3d"]
    moved = tmp_path / "run"
    moved.mkdir()
    record = checkpoint.read_run(run)
    for item in run.iterdir():
        if item.name != "run.json":
            (moved / item.name).symlink_to(item)
    gone = tmp_path / "nowhere"
    (moved / "run.json").write_text(json.dumps({**record, "data_config": {**record["data_config"], "path": str(gone)}}))
    with pytest.raises(SystemExit, match=r"normalised each sample spatially.*no manifest.*--data DIR"):
        export_cli.main(["--workdir", str(moved), "--out", str(tmp_path / "x.onnx")])
    assert not (tmp_path / "x.onnx").exists() and not (tmp_path / "x.json").exists()  # nothing half-written
    copy = tmp_path / "manifest_only"
    copy.mkdir()
    (copy / "manifest.json").write_text((Path(record["data_config"]["path"]) / "manifest.json").read_text())
    out = _export(moved, tmp_path / "x.onnx", "--data", str(copy))
    assert json.loads(out.with_suffix(".json").read_text())["spatial"]["ref"]["root"] == 1
    with pytest.raises(UserError, match="no manifest"):
        serving.load_classifier(moved)
    raw = predict_cli.recordings(NTU_FIXTURES[0], "x3d").__next__()[1]
    np.testing.assert_allclose(
        serving.load_classifier(moved, data=copy).probabilities([raw]),
        serving.load_classifier(out).probabilities([raw]),
        atol=ATOL,
    )


def test_streaming_a_per_sample_normalised_run_is_refused_with_the_flags_to_train(runs, tmp_path):
    run = runs["lstm-x2d"]
    with pytest.raises(UserError, match=r"cannot know frame by frame.*--center frame --no_body_rotate --no_body_scale"):
        serving.load_recogniser(run)
    out = _export(run, tmp_path / "lstm.onnx")
    assert out.with_suffix(".step.onnx").exists()  # whole recordings still classify (test above); the step is refused
    with pytest.raises(UserError, match=r"lstm\.onnx: the run normalised each whole sample.*--center frame"):
        serving.load_recogniser(out)


def test_a_run_centred_per_frame_streams_like_its_whole_recording(runs, tmp_path):
    run = runs["lstm-x2d-frame"]
    out = _export(run, tmp_path / "lstm.onnx")
    spatial = json.loads(out.with_suffix(".json").read_text())["spatial"]
    assert (spatial["center"], spatial["rotate"], spatial["scale"]) == ("frame", False, False)
    raw = predict_cli.recordings(NTU_FIXTURES[1], "x2d").__next__()[1][:40]  # the run's window
    expected = serving.load_classifier(run).probabilities([raw])[0]  # the JAX classifier over the whole recording
    np.testing.assert_allclose(serving.load_classifier(out).probabilities([raw])[0], expected, atol=ATOL)
    for rec in (serving.load_recogniser(run), serving.load_recogniser(out)):
        feats = np.stack([rec.features(frame) for frame in raw])
        np.testing.assert_allclose(feats, protocol.sequence_features(raw, "x2d", spatial=spatial), atol=1e-6)
        assert np.abs(feats - raw.reshape(len(raw), -1)).max() > 0.1  # centred, not the raw points
        np.testing.assert_allclose(np.asarray(rec.run(feats))[-1], expected, atol=ATOL)


def test_the_sidecar_spatial_entry_is_checked(tmp_path):
    good = {
        "center": "sample",
        "rotate": False,
        "scale": True,
        "point_shape": [2, 25, 3],
        "ref": {"root": 1, "up": [0, 20], "side": [8, 4], "scale": [0, 20]},
        "layout": "NTU25",
    }
    assert runtime.check_spatial(good, "m.json") == good and runtime.check_spatial(None, "m.json") is None
    for bad in (
        {**good, "center": "mean"},
        {**good, "point_shape": [2, 25]},
        {**good, "ref": {"root": "1"}},
        {**good, "ref": {"root": 30}},
        {**good, "ref": {"scale": [0]}},
        [1, 2],
    ):
        with pytest.raises(runtime.ModelFileError, match="m.json"):
            runtime.check_spatial(bad, "m.json")
    ref = skeleton.BodyRef(root=None, side=(2, 5))
    assert skeleton.BodyRef.from_dict(ref.to_dict()) == ref
    # a recording that is not the stream's points is refused, not reshaped into something else
    with pytest.raises(UserError, match=r"is not \(T, 2, 25, 3\) points"):
        protocol.sequence_features(np.zeros((5, 25, 2, 3), np.float32), "x3d", spatial=good)
    one_body = {**good, "point_shape": [1, 25, 3]}
    assert protocol.sequence_features(np.ones((5, 25, 3), np.float32), "x3d", spatial=one_body).shape == (5, 75)


def test_a_bone_motion_run_exports_with_its_modality_and_equals_its_evaluation(runs, tmp_path):
    run = runs["restcn-x3d-bone_motion"]
    out = _export(run, tmp_path / "bm.onnx")
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["modality"] == {
        "name": "bone_motion",
        "point_shape": [2, 25, 3],
        "parents": list(skeleton.NTU25.parents),
    }
    assert meta["spatial"]["center"] == "sample"  # the normalisation under the modality is resolved too
    ds, stream, idx, expected = _evaluation(run)
    raws, _ = _raw_split(ds, checkpoint.data_config_of(checkpoint.read_run(run)).test_split, stream)
    onnx_clf = serving.load_classifier(out)
    np.testing.assert_allclose(onnx_clf.probabilities(raws), expected, atol=ATOL)
    np.testing.assert_allclose(serving.load_classifier(run).probabilities(raws), expected, atol=ATOL)
    as_joints = protocol.Classifier({**onnx_clf.meta, "modality": None}, onnx_clf.forward)
    assert np.abs(as_joints.probabilities(raws) - expected).max() > 1e-3  # the modality matters
    with pytest.raises(UserError, match="a frame late"):  # motion cannot stream
        protocol.check_streamable(meta["spatial"], out, meta["modality"])


def test_bones_stream_frame_by_frame_as_the_whole_recording(runs, tmp_path):
    run = runs["lstm-x2d-frame-bone"]
    rec = serving.load_recogniser(run)
    ds, stream, idx, expected = _evaluation(run)
    raws, _ = _raw_split(ds, checkpoint.data_config_of(checkpoint.read_run(run)).test_split, stream)
    frames = checkpoint.read_run(run)["train_config"]["frames"]
    for raw, want in zip(raws, expected):
        feats = np.stack([rec.features(f) for f in raw[:frames]])
        np.testing.assert_allclose(rec.run(feats)[-1], want, atol=ATOL)
    out = _export(run, tmp_path / "lstm-bone.onnx")
    assert json.loads(out.with_suffix(".json").read_text())["modality"]["name"] == "bone"
    step = serving.load_recogniser(out)
    feats = np.stack([step.features(f) for f in raws[0][:frames]])
    np.testing.assert_allclose(step.run(feats)[-1], expected[0], atol=ATOL)
