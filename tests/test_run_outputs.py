"""What a finished run leaves: class scores and top-5 / mean-class metrics, provenance, timestamps and
TensorBoard events, the resume message and a mismatch that names its fields; fusion and the seeds command."""

import dataclasses
import json

import numpy as np
import pytest

from conftest import make_tiny_dataset
from jaxgest.data import pipeline as data
from jaxgest.evaluation import metrics
from jaxgest.models import res_tcn
from jaxgest.runs import metrics_log as runlog
from jaxgest.training import loop as train
from jaxgest.training import steps

TINY = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))
CFG = steps.TrainConfig(steps=4, batch_size=4, frames=16, eval_every=2, log_every=2)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("outputs_data")
    make_tiny_dataset(path)
    return path


def _run(dataset, workdir, cfg=CFG, data_kw=None, task=None):
    dc = data.DataConfig(str(dataset), ("x3d",), "train", "test", **(data_kw or {}))
    return train.train_and_evaluate(task or res_tcn.task(TINY, "x3d"), dc, cfg, workdir, progress=False)


def test_scores_metrics_provenance_and_logs(dataset, tmp_path):
    results = _run(dataset, tmp_path / "r")
    z = np.load(tmp_path / "r" / "predictions.npz")
    scores, labels = z["scores"], z["labels"]
    assert scores.shape == (len(labels), 3)
    np.testing.assert_allclose(scores.sum(1), 1.0, rtol=1e-5)  # probabilities
    np.testing.assert_array_equal(scores.argmax(1), z["restcn"])  # of the primary prediction
    m = results["test_metrics"]
    assert m["top1"] == results["test_accuracy"] == pytest.approx(float((z["restcn"] == labels).mean()))
    assert m["top5"] == 1.0  # 3 classes: the label is always among the best 5
    assert m["mean_class"] == pytest.approx(metrics.mean_class_accuracy(z["restcn"], labels))
    assert results["test_ce"] is not None and results["test_ce"] <= results["test_loss"]  # the loss adds L1
    record = json.loads((tmp_path / "r" / "run.json").read_text())
    assert record["provenance"]["argv"] and record["provenance"]["versions"]["jax"]
    lines = [json.loads(line) for line in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert all(isinstance(r["time"], float) for r in lines)
    assert {"top5", "mean_class"} <= set(next(r for r in lines if r["event"] == "test"))
    assert list((tmp_path / "r" / runlog.TENSORBOARD_DIR).glob("events.out.tfevents.*"))


def test_lstm_scores_are_of_the_last_valid_frame(tiny_lstm_run):
    z = np.load(tiny_lstm_run / "predictions.npz")
    np.testing.assert_array_equal(z["scores"].argmax(1), z["last"])


def test_resume_says_so_and_a_mismatch_names_the_fields(dataset, tmp_path, capsys):
    _run(dataset, tmp_path / "r", dataclasses.replace(CFG, steps=2))
    dc = data.DataConfig(str(dataset), ("x3d",), "train", "test")
    train.train_and_evaluate(res_tcn.task(TINY, "x3d"), dc, CFG, tmp_path / "r", progress=True)
    err = capsys.readouterr().err  # tqdm.write: beside the bar
    assert f"resuming {tmp_path / 'r'} from step 2 of 4" in err
    with pytest.raises(train.ResumeMismatchError, match=r"train_config\.learning_rate: 0\.01 -> 0\.5") as e:
        _run(dataset, tmp_path / "r", dataclasses.replace(CFG, learning_rate=0.5))
    assert "data_config" not in str(e.value)  # only what differs


def test_bone_runs_fuse_with_joint_runs(dataset, tmp_path, capsys):
    from experiments import fuse

    _run(dataset, tmp_path / "joint")
    _run(dataset, tmp_path / "motion", data_kw={"modality": "motion"})
    out = fuse.main(
        [
            str(tmp_path / "joint"),
            str(tmp_path / "motion"),
            "--weights",
            "2,1",
            "--json",
            "--out",
            str(tmp_path / "fused.npz"),
        ]
    )
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert [r["run"] for r in rows] == [str(tmp_path / "joint"), str(tmp_path / "motion"), "fused"]
    a, b = (np.load(tmp_path / r / "predictions.npz")["scores"] for r in ("joint", "motion"))
    labels = np.load(tmp_path / "joint" / "predictions.npz")["labels"]
    assert out["top1"] == pytest.approx(float(((2 * a + b).argmax(1) == labels).mean()))
    np.testing.assert_allclose(np.load(tmp_path / "fused.npz")["scores"], 2 * a + b, rtol=1e-5)
    with pytest.raises(SystemExit, match="no predictions"):
        fuse.main([str(tmp_path / "joint"), str(tmp_path / "nothing")])


def test_seeds_command_trains_each_seed_and_summarises(dataset, tmp_path, capsys):
    from experiments import seeds

    out = seeds.main(
        [
            "--seeds",
            "0-1",
            "--workdir",
            str(tmp_path / "s"),
            "--",
            "--data",
            str(dataset),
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
        ]
    )
    assert out["seeds"] == [0, 1]
    runs = {k: json.loads((tmp_path / "s" / f"seed{k}" / "results.json").read_text()) for k in (0, 1)}
    mean, std = metrics.mean_std([r["test_accuracy"] for r in runs.values()])
    assert out["summary"]["test top-1"] == {"mean": pytest.approx(mean), "std": pytest.approx(std), "n": 2}
    assert "mean +- std" in (tmp_path / "s" / "seeds.md").read_text()
    with pytest.raises(SystemExit, match="--seed"):
        seeds.main(["--workdir", str(tmp_path / "t"), "--", "--seed", "3"])
    capsys.readouterr()
