"""Recipe elements: per-sample spatial normalisation, the carved validation split, schedules, named recipes."""

import argparse
import json

import numpy as np
import pytest

from experiments import configs
from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.models import res_tcn
from jaxgest.skeleton import layouts as skeleton
from jaxgest.training import loop as train
from jaxgest.training import steps


def _body(t=10, m=1, layout=skeleton.MSR20, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=0.3, size=(layout.num_joints, 3))
    return (base + rng.normal(scale=0.02, size=(t, m, layout.num_joints, 3))).astype(np.float64)


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("name", ["MSR20", "NTU25"])
def test_normalisation_is_invariant_to_translation_rotation_and_scale(name):
    layout, ref = skeleton.LAYOUTS[name], skeleton.BODY_REFS[name]
    x = _body(layout=layout)
    moved = 1.7 * (x @ _rotation(1)) + np.array([0.5, -2.0, 3.0])
    full = dict(center="sample", rotate=True, scale=True)
    np.testing.assert_allclose(
        skeleton.normalize_body(moved, ref, **full), skeleton.normalize_body(x, ref, **full), atol=1e-4
    )
    shifted = x + np.array([1.0, 2.0, 3.0])
    for center in ("sample", "frame"):
        np.testing.assert_allclose(
            skeleton.normalize_body(shifted, ref, center=center),
            skeleton.normalize_body(x, ref, center=center),
            atol=1e-5,
        )
    root = skeleton.normalize_body(x, ref, center="frame")[:, 0, ref.root]
    np.testing.assert_allclose(root, 0.0, atol=1e-6)
    a, b = ref.scale
    scaled = skeleton.normalize_body(x, ref, center="sample", scale=True)[:, 0]
    assert np.linalg.norm((scaled[:, b] - scaled[:, a]).mean(0)) == pytest.approx(1.0, rel=1e-5)


def test_2d_normalisation_is_invariant_to_in_plane_rotation_and_keeps_undetected_points_zero():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(6, 1, 25, 2))
    x[2, 0, 7] = 0.0  # an undetected point
    c, s = np.cos(0.7), np.sin(0.7)
    moved = x @ np.array([[c, -s], [s, c]]).T + np.array([3.0, 4.0])
    moved[2, 0, 7] = 0.0
    ref = skeleton.BODY_REFS["BODY_25"]
    out = skeleton.normalize_body(moved, ref, center="sample", rotate=True, scale=True)
    np.testing.assert_allclose(
        out, skeleton.normalize_body(x, ref, center="sample", rotate=True, scale=True), atol=1e-5
    )
    assert np.all(out[2, 0, 7] == 0)


def test_an_absent_body_stays_zero_and_a_joint_at_the_origin_still_counts_in_3d():
    x = _body(m=2)
    x[:, 1] = 0.0
    x[0, 0, 6] = 0.0  # MSR converters centre on the first frame's hip: a real point at the origin
    out = skeleton.normalize_body(x, skeleton.BODY_REFS["MSR20"], center="sample")
    assert np.all(out[:, 1] == 0) and np.any(out[0, 0, 6] != 0)


def test_unknown_layout_centres_on_the_mean_body_position(tiny_dataset):
    cfg = data.DataConfig(str(tiny_dataset), ("x3d",), "train", "test", center="frame", standardize=False)
    prepared = data.prepare_data(cfg)
    frames = prepared.train["x3d"].values.reshape(-1, 4, 3)
    np.testing.assert_allclose(frames.mean(1), 0.0, atol=1e-5)


def test_validation_is_carved_by_subject_disjoint_from_train_and_test_and_recorded(tiny_dataset, tmp_path):
    ds = reader.open_dataset(tiny_dataset)
    cfg = data.DataConfig(str(tiny_dataset), ("x3d",), "train", "test", val_fraction=0.34, val_seed=1)
    train_idx = ds.split_indices("train")
    val_idx, info = data.carve_validation(ds, train_idx, cfg)
    assert info["by"] == "subject" and len(info["subjects"]) == 1
    assert set(ds.meta["subject"][val_idx]) == set(info["subjects"])
    assert not set(val_idx) & set(ds.split_indices("test"))
    assert set(val_idx) < set(train_idx)
    again, _ = data.carve_validation(ds, train_idx, cfg)
    np.testing.assert_array_equal(val_idx, again)  # seeded
    by_class, info = data.carve_validation(ds, train_idx, data.DataConfig(**{**cfg.__dict__, "val_by": "class"}))
    assert info["by"] == "class" and set(ds.labels[by_class]) == set(ds.labels[train_idx])
    prepared = data.prepare_data(cfg)
    assert len(prepared.train_labels) + len(prepared.val_labels) == len(train_idx)
    tc = steps.TrainConfig(steps=2, batch_size=4, frames=16, eval_every=2)
    task = res_tcn.task(res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1),)), "x3d")
    results = train.train_and_evaluate(task, cfg, tc, tmp_path / "w", progress=False)
    record = json.loads((tmp_path / "w" / "run.json").read_text())
    assert (
        record["validation"]
        == results["validation"]
        == {
            **info,
            "by": "subject",
            "subjects": [int(s) for s in ds.meta["subject"][val_idx][:1]],
            "split": "carved from train",
            "samples": len(val_idx),
        }
        | {"fraction": 0.34, "seed": 1}
    )
    events = [json.loads(l) for l in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines()]
    assert {e["split"] for e in events if e["event"] == "eval"} == {"carved from train"}
    assert results["best_val"]["step"] == 2 and results["val_accuracy"] is not None


def test_schedules_at_given_steps():
    lr = lambda step, **kw: float(steps.learning_rate_at(steps.TrainConfig(steps=100, **kw), 0.1, step))
    assert steps.make_schedule(steps.TrainConfig()) is None  # the thesis: constant, the plateau alone moves it
    assert lr(0, schedule="cosine", warmup_steps=10) == 0.0
    assert lr(5, schedule="cosine", warmup_steps=10) == pytest.approx(0.05)
    assert lr(10, schedule="cosine", warmup_steps=10) == pytest.approx(0.1)
    assert lr(55, schedule="cosine", warmup_steps=10) == pytest.approx(0.05, rel=1e-5)
    assert lr(100, schedule="cosine", warmup_steps=10, final_lr_fraction=0.01) == pytest.approx(0.001, rel=1e-4)
    assert [lr(s, schedule="step", decay_steps=(30, 60)) for s in (29, 30, 59, 60)] == pytest.approx(
        [0.1, 0.01, 0.01, 0.001]
    )
    assert lr(3, schedule="constant", warmup_steps=4) == pytest.approx(0.075)
    with pytest.raises(ValueError, match="unknown schedule"):
        steps.make_schedule(steps.TrainConfig(schedule="linear"))


def test_plateau_patience_in_epochs_becomes_evaluations():
    cfg = steps.TrainConfig(batch_size=10, eval_every=5, plateau_patience_epochs=3)
    assert train._plateau_config(cfg, num_train=100).plateau_patience == 6  # 3 epochs = 30 steps = 6 evaluations
    assert train._plateau_config(steps.TrainConfig(), 100).plateau_patience == 10


def _build(*argv):
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return configs.build(p.parse_args(list(argv)))


def test_recipe_thesis_reproduces_the_old_configs(tiny_dataset):
    exp = _build("--recipe", "thesis", "--data", str(tiny_dataset))
    # what the CLI built before recipes (its defaults then: 800 steps, batch 64, T 300 for real data)
    assert exp.train == steps.TrainConfig(steps=800, batch_size=64, frames=300, seed=0, eval_every=200, log_every=50)
    assert exp.data == data.DataConfig(str(tiny_dataset), ("x3d",), "train", "test")
    assert exp.task.config == res_tcn.ResTCNConfig(num_classes=3)


def test_the_lstm_has_its_own_default_recipe(tiny_dataset):
    exp = _build("--data", str(tiny_dataset), "--model", "lstm", "--stream", "x3d", "--host_devices", "1")
    assert exp.train.schedule == "cosine" and exp.task.config.dropout == 0.5 and exp.train.optimizer == "adam"
    assert exp.train.augment.ops == ("rotate", "scale", "shear", "crop_resize") and exp.train.crop == "start"
    exp = _build(
        "--data", str(tiny_dataset), "--model", "lstm", "--stream", "x3d", "--host_devices", "1", "--dropout", "0"
    )
    assert exp.task.config.dropout == 0.0


def test_default_recipe_and_a_given_flag_wins(tiny_dataset):
    exp = _build("--data", str(tiny_dataset))
    assert exp.data.center == "sample" and exp.data.scale and not exp.data.standardize
    assert exp.data.val_fraction == 0.2 and exp.data.val_split is None
    assert exp.train.augment.ops == ("rotate", "scale", "shear", "crop_resize") and exp.train.schedule == "cosine"
    assert exp.task.config.label_smoothing == 0.1
    # the budget rule: 16 clips left after carving 1 of the 3 subjects: batch 16, max(110 epochs x 1 step, floor 1500)
    assert (exp.train.steps, exp.train.batch_size, exp.train.warmup_steps) == (1500, 16, 75)
    assert exp.train.refit and exp.train.early_stop_patience == 600  # 24 training clips < 1000; 3 evaluations of 200
    exp = _build(
        "--data",
        str(tiny_dataset),
        "--val_split",
        "test",
        "--augment",
        "none",
        "--steps",
        "7",
        "--standardize",
        "--label_smoothing",
        "0",
    )
    assert (
        exp.data.val_split == "test" and exp.train.augment.ops == () and exp.train.steps == 7 and exp.data.standardize
    )
    assert exp.task.config.label_smoothing == 0.0
    with pytest.raises(configs.FlagError, match="unknown"):
        _build("--data", str(tiny_dataset), "--augment", "spin")
