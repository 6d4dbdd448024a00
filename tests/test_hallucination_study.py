"""The hallucination study's control: a 2D teacher with the 3D teacher's inputs and parameters, no 3D information."""

import argparse
import json
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import configs
from experiments import hallucination_study as study
from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.errors import UserError
from jaxgest.models.task import count_params
from jaxgest.training import steps


@pytest.fixture(scope="module")
def flat(tiny_dataset, tmp_path_factory) -> Path:
    return study.flat_2d_dataset(tiny_dataset, tmp_path_factory.mktemp("flat") / "dataset")


def test_flat_stream_is_the_2d_stream_with_a_zero_depth(tiny_dataset, flat):
    src, ds = reader.open_dataset(tiny_dataset), reader.open_dataset(flat, verify=True)  # sha256 of every shard
    assert ds.streams[study.FLAT] == src.streams["x3d"]  # (None, 1, 4, 3): the 3D stream's shape and dtype
    assert set(ds.streams) == {"x2d", "x3d", study.FLAT} and ds.splits == src.splits
    assert ds.ids.tolist() == src.ids.tolist() and ds.labels.tolist() == src.labels.tolist()
    # what the control's 3D net reads, through the training pipeline (standardised with the training frames)
    cfg = data.DataConfig(path=str(flat), streams=("x2d", study.FLAT, "x3d"), train_split="train", test_split="test")
    prepared = data.prepare_data(cfg)
    for split in (prepared.train, prepared.test):
        x2d = split["x2d"].values.reshape(-1, 1, 4, 2)
        xf = split[study.FLAT].values.reshape(-1, 1, 4, 3)
        assert np.abs(split["x3d"].values.reshape(-1, 1, 4, 3)[..., 2]).min() > 0  # the real stream has a depth
        np.testing.assert_array_equal(xf[..., 2], 0)  # no depth: nothing beyond the 2D stream
        np.testing.assert_allclose(xf[..., :2], x2d, rtol=1e-6, atol=1e-6)
    # a second call reuses the copy; another source into the same place is refused
    mtime = (flat / "manifest.json").stat().st_mtime_ns
    assert study.flat_2d_dataset(tiny_dataset, flat) == flat
    assert (flat / "manifest.json").stat().st_mtime_ns == mtime
    with pytest.raises(UserError, match="another dataset"):
        study.flat_2d_dataset(flat, flat)


def test_flat_2d_dataset_refuses_unpaired_streams(tiny_dataset, tmp_path):
    with pytest.raises(UserError, match="not paired 2D and 3D"):
        study.flat_2d_dataset(tiny_dataset, tmp_path / "d", stream_2d="x3d", stream_3d="x2d")
    with pytest.raises(UserError, match="no stream 'openpose'"):
        study.flat_2d_dataset(tiny_dataset, tmp_path / "d", stream_2d="openpose")


def _params(dataset: Path, streams: str) -> dict:
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    args = p.parse_args(["--recipe", "thesis", "--model", "hallucination", "--data", str(dataset), "--stream", streams])
    task = configs.build(args).task
    example = steps.example_batch({s: 4 * (2 if s == "x2d" else 3) for s in task.streams}, 16)
    return jax.eval_shape(lambda: steps.init_variables(task, example, 0))["params"]


def test_control_teacher_has_the_3d_teachers_parameters(flat):
    real, control = _params(flat, "x2d,x3d"), _params(flat, f"x2d,{study.FLAT}")
    shapes = lambda tree: jax.tree_util.tree_map(lambda a: a.shape, tree)  # noqa: E731
    assert shapes(control) == shapes(real)  # every parameter of every stream, net3d included
    assert count_params(control["net3d"]) == count_params(real["net3d"])
    # the zero channel is what makes them equal: a plain second 2D stream has a smaller stem
    assert count_params(_params(flat, "x2d,x2d")["net3d"]) < count_params(real["net3d"])


def _args(**kw) -> argparse.Namespace:
    base = dict(steps=30, finetune=12, backbone="restcn", train_split="tr", test_split="te", batch_size=8, seed=3)
    return argparse.Namespace(**{**base, "no_progress": True, "align_3d": True, **kw})


def _flag(flags: list[str], name: str) -> str | None:
    return flags[flags.index(name) + 1] if name in flags else None


def test_control_row_is_the_staged_row_with_the_2d_teacher(tmp_path):
    runs = study.run_flags(_args(), tmp_path, "DATA")
    assert list(runs) == [r for r in study.ROWS if r != "sweep"]  # the order they run in
    hal, control = runs["hal-staged"], runs["hal-staged-2dteacher"]
    assert all(_flag(f, "--data") == "DATA" and _flag(f, "--seed") == "3" for f in runs.values())
    assert _flag(control, "--init_3d") == str(tmp_path / "restcn-2d-flat")
    assert _flag(hal, "--init_3d") == str(tmp_path / "restcn-3d")
    assert _flag(control, "--init_2d") == _flag(hal, "--init_2d") == str(tmp_path / "restcn-2d")
    assert _flag(control, "--stream") == f"x2d,{study.FLAT}" and _flag(hal, "--stream") is None  # x2d,x3d
    assert _flag(control, "--steps") == _flag(hal, "--steps") == "12"  # the same budget
    assert _flag(runs["restcn-2d-flat"], "--steps") == _flag(runs["restcn-3d"], "--steps") == "30"
    assert _flag(runs["restcn-2d-flat"], "--stream") == study.FLAT
    # the alignment is for 3D joints: the real teacher's rows get it, the flat teacher's do not
    assert "--align_3d" in hal and "--align_3d" in runs["restcn-3d"]
    assert "--align_3d" not in control and "--align_3d" not in runs["restcn-2d-flat"]
    gcn = study.run_flags(_args(backbone="stgcn"), tmp_path, "DATA")
    assert _flag(gcn["restcn-2d-flat"], "--model") == "stgcn" and _flag(gcn["hal-staged-2dteacher"], "--backbone") == (
        "stgcn"
    )


def test_skip_keeps_the_controls_stage1_runs(tmp_path, capsys):
    with pytest.raises(SystemExit):
        study.main(["--workdir", str(tmp_path), "--skip", "restcn-2d-flat"])
    assert "hal-staged-2dteacher starts from restcn-2d and restcn-2d-flat" in capsys.readouterr().err
    assert not (tmp_path / study.DERIVED).exists()


@pytest.mark.slow
def test_study_json_names_the_dataset_it_trained_on(tiny_dataset, tmp_path):
    out = study.main(
        [
            *("--workdir", str(tmp_path), "--data", str(tiny_dataset), "--train_split", "train"),
            *("--test_split", "test", "--steps", "2", "--finetune", "1", "--batch_size", "4", "--no_progress"),
            *("--skip", "restcn-3d,hal-staged,restcn-2d-long,hal-onestage,sweep"),
        ]
    )
    assert out["trained_on"] == str(tmp_path / study.DERIVED) and out["backbone"] == "restcn"
    assert list(out["rows"]) == ["restcn-2d", "restcn-2d-flat", "hal-staged-2dteacher"]
    run = json.loads((tmp_path / "hal-staged-2dteacher" / "run.json").read_text())
    assert run["data_config"]["streams"] == ["x2d", study.FLAT] and run["data_config"]["align_3d"] is False


def test_mcnemar_exact():
    # the v3 study's numbers (docs/HALLUCINATION.md): 15 vs 6 -> 0.078, 5 vs 2 -> 0.45, 55 vs 29 -> 0.006
    assert study.mcnemar(15, 6) == pytest.approx(0.0784, abs=5e-4)
    assert study.mcnemar(2, 5) == pytest.approx(0.453, abs=1e-3)
    assert study.mcnemar(55, 29) == pytest.approx(0.0060, abs=5e-4)
    assert study.mcnemar(0, 0) == 1.0 and study.mcnemar(3, 3) == 1.0


def _fake_run(run: Path, seed: int, heads: dict[str, list[int]], labels: list[int]) -> None:
    run.mkdir(parents=True)
    classes = ["Land", "MoveUpward", "MoveDownward"]
    acc = {k: float(np.mean(np.asarray(v) == labels)) for k, v in heads.items()}
    task = "hallucination" if "2d_only" in heads else "restcn"
    (run / "results.json").write_text(json.dumps({"task": task, "accuracies": acc, "steps": 7}))
    (run / "run.json").write_text(json.dumps({"classes": classes, "train_config": {"seed": seed}}))
    ids = np.asarray([f"s{i}" for i in range(len(labels))])
    np.savez(
        run / "predictions.npz", ids=ids, labels=np.asarray(labels), **{k: np.asarray(v) for k, v in heads.items()}
    )


def test_summarize_over_seeds(tmp_path):
    labels = [0, 0, 1, 2, 1, 2]
    for seed, hal_pred in ((0, [0, 0, 1, 2, 1, 1]), (1, [0, 0, 1, 2, 2, 1])):
        w = tmp_path / f"s{seed}"
        _fake_run(w / "hal-staged", seed, {"2d_only": hal_pred, "net2d": labels, "hal": labels}, labels)
        control = {"2d_only": [0, 1, 1, 1, 2, 1], "net2d": labels, "hal": labels}
        _fake_run(w / "hal-staged-2dteacher", seed, control, labels)
        _fake_run(w / "restcn-2d", seed, {"restcn": labels}, labels)
    out = study.summarize([str(tmp_path / "s0"), str(tmp_path / "s1")])
    assert out["seeds"] == [0, 1]
    row = next(line for line in out["markdown"].splitlines() if line.startswith("| hal-staged |"))
    # 5/6 and 4/6 right (sd of the unrounded values); palm pair = labels 1 and 2 (4 samples): 3/4 and 2/4
    assert row == "| hal-staged | 7+7 | 0.833 | 0.667 | 0.750 +- 0.118 | 0.625 | 1.000 |"
    tests = [x for x in out["lines"] if x["benchmark"] == "hal_control_mcnemar"]
    # the control is right on samples 0 and 2 only; hal on 0-4 (seed 0) and 0-3 (seed 1)
    assert [(t["seed"], t["a"], t["only_a"], t["only_b"]) for t in tests] == [
        (0, "hal-staged", 3, 0),
        (1, "hal-staged", 2, 0),
    ]
    assert "pooled 5 vs 0 (p 0.062" in out["markdown"]
    with pytest.raises(UserError, match="seed 0 twice"):
        study.summarize([str(tmp_path / "s0"), str(tmp_path / "s0")])
