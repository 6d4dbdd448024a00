"""Several modalities in one training command: one run each, their score fusion, resume, evaluate."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from experiments import multistream, train
from jaxgest.evaluation import metrics

TINY = [
    "--stream",
    "x3d",
    "--steps",
    "2",
    "--batch_size",
    "4",
    "--frames",
    "16",
    "--model",
    "lstm",
    "--hidden",
    "8",
    "--recipe",
    "thesis",
    "--no_progress",
    "--host_devices",
    "1",
    "--parents",
    "0,0,1,2",
]


def test_several_modalities_train_one_run_each_and_fuse_their_scores(tiny_dataset, tmp_path, capsys):
    w = tmp_path / "ms"
    argv = ["--data", str(tiny_dataset), *TINY, "--modality", "joint,bone_motion", "--workdir", str(w)]
    out = train.main(argv)
    for m in ("joint", "bone_motion"):
        run = json.loads((w / m / "run.json").read_text())
        assert run["data_config"]["modality"] == m
    rec = multistream.read_record(w)
    assert [(m["modality"], m["weight"]) for m in rec["members"]] == [("joint", 2.0), ("bone_motion", 1.0)]
    # the fusion is PYSKL's weighted sum of the members' test probabilities, sample by sample
    preds = {m: np.load(w / m / "predictions.npz") for m in ("joint", "bone_motion")}
    fused = 2.0 * preds["joint"]["scores"] + 1.0 * preds["bone_motion"]["scores"]
    expect = metrics.classification_metrics(fused, preds["joint"]["labels"])
    res = json.loads((w / "results.json").read_text())
    assert res["test_accuracy"] == pytest.approx(expect["top1"]) == out["test_accuracy"]
    assert res["samples"] == len(preds["joint"]["labels"]) and set(res["members"]) == {"joint", "bone_motion"}
    with np.load(w / "predictions.npz") as z:
        np.testing.assert_allclose(z["scores"], fused, rtol=1e-6)
    assert "fused joint+bone_motion: test accuracy" in capsys.readouterr().out
    # the same command again resumes every member (nothing left to train) and fuses the same way
    again = train.main(argv)
    assert again["test_accuracy"] == out["test_accuracy"] and again["steps"] == out["steps"]
    # experiments.evaluate on the multi-stream workdir: every member, then the same fusion
    from experiments import evaluate

    ev = evaluate.main(["--workdir", str(w)])
    assert ev["accuracy"] == pytest.approx(out["test_accuracy"]) and ev["samples"] == res["samples"]
    assert json.loads((w / "eval-test" / "metrics.json").read_text())["weights"] == {"joint": 2.0, "bone_motion": 1.0}
    # one model: serving.load_classifier fuses the members; the export is the members' graphs and one sidecar
    from experiments import export
    from jaxgest import serving

    clf = serving.load_classifier(w)
    raws = [np.random.default_rng(k).normal(size=(12, 1, 4, 3)).astype(np.float32) for k in range(3)]
    members = [serving.load_classifier(w / m) for m in ("joint", "bone_motion")]
    expect = (2 * members[0].probabilities(raws) + members[1].probabilities(raws)) / 3
    np.testing.assert_allclose(clf.probabilities(raws), expect, rtol=1e-6)
    files = export.main(["--workdir", str(w), "--out", str(tmp_path / "dep" / "ms.onnx")])
    assert sorted(Path(f).name for f in files if f.endswith(".json")) == [
        "ms.bone_motion.json",
        "ms.joint.json",
        "ms.json",
    ]
    for name in ("ms.json", "ms.onnx"):  # the fused model by its sidecar or by the name given to export
        onnx_clf = serving.load_classifier(tmp_path / "dep" / name)
        np.testing.assert_allclose(onnx_clf.probabilities(raws), expect, rtol=1e-4, atol=1e-5)
    # a workdir of other modalities is refused, not mixed
    with pytest.raises(SystemExit, match="holds modalities"):
        train.main([*argv[:-4], "--modality", "joint,bone", "--workdir", str(w)])


def test_a_command_stopped_before_its_later_members_started_resumes(tmp_path):
    """Stopped while the first member trained: multistream.json is there, the other members' runs are not."""
    trained = []

    def train_main(argv):  # stands for experiments.train's main: records each member it is asked to train
        trained.append(argv[argv.index("--workdir") + 1])
        raise KeyboardInterrupt if len(trained) == 1 else SystemExit("stop")

    w = tmp_path / "ms"
    with pytest.raises(KeyboardInterrupt):
        multistream.train_streams(["--workdir", str(w)], ("joint", "bone"), None, w, train_main)
    assert (w / multistream.RECORD).is_file() and not (w / "bone").exists()
    with pytest.raises(SystemExit, match="stop"):  # the same command again: it goes on to train, not refuse
        multistream.train_streams(["--workdir", str(w)], ("joint", "bone"), None, w, train_main)
    assert trained == [str(w / "joint"), str(w / "joint")]
    with pytest.raises(multistream.MultiStreamError, match="has no run"):  # evaluating it needs every member
        multistream.read_record(w)


def test_flags_of_several_modalities(tiny_dataset, tmp_path):
    base = ["--data", str(tiny_dataset), *TINY, "--workdir", str(tmp_path / "x")]
    with pytest.raises(SystemExit, match="2 weights for 3 modalities"):
        train.main([*base, "--modality", "joint,bone,motion", "--fusion_weights", "1,1"])
    with pytest.raises(SystemExit, match="finite, >= 0 and not all 0"):
        train.main([*base, "--modality", "joint,bone", "--fusion_weights", "nan,1"])
    with pytest.raises(SystemExit) as e:  # argparse: an unknown modality, and fusion weights of one run
        train.main([*base, "--modality", "joint,elbow"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        train.main([*base, "--fusion_weights", "1"])
    assert e.value.code == 2
    assert multistream.member_argv(
        ["--modality=a,b", "--workdir", "W", "--seed", "1", "--fusion_weights", "1,2"], "bone", tmp_path
    ) == ["--seed", "1", "--modality", "bone", "--workdir", str(tmp_path / "bone")]


def test_sweep_refuses_several_modalities(tiny_dataset, tmp_path):
    from experiments import sweep

    with pytest.raises(SystemExit, match="several modalities train one run each"):
        sweep.main(
            [
                "--data",
                str(tiny_dataset),
                *TINY,
                "--modality",
                "joint,bone",
                "--grid",
                "lr=0.1,0.01",
                "--workdir",
                str(tmp_path / "sw"),
            ]
        )
