"""The synthetic marshalling generator: determinism, streams, sensor models, splits, cache."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest

from data_prep import synthetic as synthetic_cli
from jaxgest.data import synthetic
from jaxgest.skeleton import layouts as skeleton

N = 54  # 6 subjects x 9 classes: both xsub sides, all three views


@pytest.fixture(scope="module")
def samples():
    return [synthetic.make_sample(i, seed=0, num_samples=N) for i in range(N)]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("syn") / "ds"
    manifest = synthetic.write_dataset(out, num_samples=N, seed=0, progress=False)
    return out, manifest


# --------------------------------------------------------------------------- determinism


def test_same_seed_same_sample_other_seed_differs():
    a = synthetic.make_sample(7, seed=3, num_samples=20)
    b = synthetic.make_sample(7, seed=3, num_samples=20)
    c = synthetic.make_sample(7, seed=4, num_samples=20)
    assert a.id == b.id and a.label == b.label and a.meta == b.meta
    for k in a.streams:
        np.testing.assert_array_equal(a.streams[k], b.streams[k])
    assert a.id == c.id  # the plan (subject, view, class) depends on the index only
    assert a.length != c.length or not np.array_equal(a.streams["x3d"], c.streams["x3d"])


def test_sample_does_not_depend_on_dataset_size():
    a = synthetic.make_sample(11, seed=0, num_samples=12)
    b = synthetic.make_sample(11, seed=0, num_samples=1800)
    for k in a.streams:
        np.testing.assert_array_equal(a.streams[k], b.streams[k])


def test_bad_arguments_are_clear_errors():
    with pytest.raises(synthetic.SyntheticError, match="index 5 outside"):
        synthetic.make_sample(5, seed=0, num_samples=5)
    with pytest.raises(synthetic.SyntheticError, match="seed"):
        synthetic.make_sample(0, seed=-1, num_samples=5)
    with pytest.raises(ValueError):
        synthetic.write_dataset("/nonexistent-dir-for-test", num_samples=0)


# --------------------------------------------------------------------------- streams


def test_shapes_dtypes_lengths_finite(samples):
    for s in samples:
        T = s.length
        assert synthetic.MIN_FRAMES <= T <= synthetic.MAX_FRAMES
        assert s.streams["x3d"].shape == (T, 1, 25, 3) and s.streams["x3d"].dtype == np.float32
        assert s.streams["x2d"].shape == (T, 1, 25, 2) and s.streams["x2d"].dtype == np.float32
        assert s.streams["tracking"].shape == (T, 1, 25) and s.streams["tracking"].dtype == np.int8
        assert s.streams["openpose"].shape == (T, 50, 3) and s.streams["openpose"].dtype == np.float32
        for v in s.streams.values():
            assert np.isfinite(v).all()
        assert set(np.unique(s.streams["tracking"])) <= {0, 1, 2}
    lengths = [s.length for s in samples]
    assert len(set(lengths)) > 10  # variable duration


def test_x2d_is_the_colour_projection_of_x3d(samples):
    for s in samples:
        x3d, x2d = s.streams["x3d"][:, 0], s.streams["x2d"][:, 0]
        seen = s.streams["tracking"][:, 0] > 0
        np.testing.assert_allclose(x2d[seen], synthetic.project(x3d[seen].astype(np.float64)), atol=0.02)
        assert (x3d[~seen] == 0).all() and (x2d[~seen] == 0).all()  # a lost body is all zeros
        assert (x3d[seen][..., 2] > 1.0).all()  # the performer stands 2.4-4 m away, arms reach < 1 m


def test_openpose_undetected_points_are_exactly_zero(samples):
    for s in samples:
        kp = s.streams["openpose"]
        conf = kp[..., 2]
        missing = conf == 0
        assert (kp[missing] == 0).all()
        assert ((conf[~missing] > 0) & (conf[~missing] <= 1)).all()
        x, y = kp[~missing][:, 0], kp[~missing][:, 1]
        assert ((x >= 0) & (x < synthetic.IMAGE_SIZE[0]) & (y >= 0) & (y < synthetic.IMAGE_SIZE[1])).all()
    # the detector misses something now and then: whole hands and single joints
    kp = np.concatenate([s.streams["openpose"] for s in samples])
    assert 0.0 < (kp[:, 8:29, 2] == 0).all(1).mean() < 0.5
    assert 0.0 < (kp[:, :8, 2] == 0).mean() < 0.2


def test_openpose_body_matches_the_ntu_joints(samples):
    """BODY_25 keypoints 1-7 are the NTU neck (spine-shoulder), shoulders, elbows, wrists, up to jitter."""
    ntu = [
        synthetic._J[n]
        for n in (
            "SpineShoulder",
            "ShoulderRight",
            "ElbowRight",
            "WristRight",
            "ShoulderLeft",
            "ElbowLeft",
            "WristLeft",
        )
    ]
    errors = []
    for s in samples:
        kp = s.streams["openpose"][:, 1:8]
        x2d = s.streams["x2d"][:, 0, ntu]
        ok = (kp[..., 2] > 0) & (s.streams["tracking"][:, 0, ntu] == 2)
        errors.append(np.linalg.norm(kp[..., :2] - x2d, axis=-1)[ok])
    err = np.concatenate(errors)
    assert np.median(err) < 12.0  # pixels: two noisy measurements of the same joints
    assert np.percentile(err, 99) < 80.0


def test_openpose_hands_are_left_then_right(samples):
    for s in samples[:18]:
        kp = s.streams["openpose"]
        both = (kp[:, 7, 2] > 0) & (kp[:, 8, 2] > 0) & (kp[:, 4, 2] > 0) & (kp[:, 29, 2] > 0)
        # hand-21 point 0 is the wrist: the left hand's follows BODY_25 LWrist (7), the right's RWrist (4)
        own = lambda hand, wrist: np.median(np.linalg.norm(kp[both, hand, :2] - kp[both, wrist, :2], axis=-1))
        assert own(8, 7) < 30 and own(29, 4) < 30
        assert own(8, 7) < 0.5 * own(8, 4) and own(29, 4) < 0.5 * own(29, 7)


def test_camera_yaw_changes_the_2d_view():
    """The same performance seen from the three yaws: 3D rotates rigidly, the 2D image changes shape."""
    _, clean = synthetic.generate(0, seed=0, num_samples=1)
    body = clean.ntu_body
    widths = []
    for yaw in synthetic.VIEW_YAWS_DEG:
        cam = synthetic.Camera(yaw_deg=yaw, distance=3.0, lateral=0.0, height=1.2, tilt_deg=0.0)
        xy = synthetic.project(synthetic.to_camera(body, cam))
        sh = synthetic._J["ShoulderLeft"], synthetic._J["ShoulderRight"]
        widths.append(np.abs(xy[:, sh[0], 0] - xy[:, sh[1], 0]).mean())
        x3 = synthetic.to_camera(body, cam)
        np.testing.assert_allclose(
            np.linalg.norm(x3[:, 4] - x3[:, 8], axis=-1), np.linalg.norm(body[:, 4] - body[:, 8], axis=-1), rtol=1e-9
        )
    assert widths[1] > 1.3 * widths[0] and widths[1] > 1.3 * widths[2]  # shoulders foreshortened at +-45


# --------------------------------------------------------------------------- the signals


def _clean(label: int, subject: int = 0):
    index = subject * len(synthetic.CLASSES) + label
    sample, clean = synthetic.generate(index, seed=0, num_samples=index + 1)
    assert sample.label == label
    return clean


def _active(clean, joint: str, middle: bool = False) -> np.ndarray:
    """Frames where the wrist is raised well above its rest height (the gesture is performed).

    ``middle``: only the middle half of them, away from the ramps in and out of the rest pose.
    """
    y = clean.ntu_body[:, synthetic._J[joint], 1]
    act = y > y[0] + 0.25
    if middle:
        idx = np.nonzero(act)[0]
        act = np.zeros_like(act)
        act[idx[len(idx) // 4 : len(idx) - len(idx) // 4]] = True
    return act


def test_palms_show_in_thumb_and_hand_tip():
    """Arms sideways: palm up puts the thumb behind the hand, palm down in front; a fist pulls the tip in."""
    J = synthetic._J
    for label, sign in ((synthetic.CLASSES.index("MoveUpward"), -1.0), (synthetic.CLASSES.index("MoveDownward"), 1.0)):
        c = _clean(label)
        act = _active(c, "WristRight")
        dz = c.ntu_body[act, J["ThumbRight"], 2] - c.ntu_body[act, J["HandRight"], 2]
        assert np.sign(np.median(dz)) == sign and abs(np.median(dz)) > 0.02
    hold, down = _clean(synthetic.CLASSES.index("HoldOver")), _clean(synthetic.CLASSES.index("MoveDownward"))
    tip = lambda c: np.linalg.norm(c.ntu_body[:, J["HandTipRight"]] - c.ntu_body[:, J["HandRight"]], axis=-1)[
        _active(c, "WristRight")
    ]
    assert np.median(tip(hold)) < 0.5 * np.median(tip(down))
    # the 21 hand points carry the same: the middle fingertip curls back towards the wrist in a fist
    hand_length = synthetic.subject_params(0, 0).hand
    for c, ratio in ((hold, (0.0, 0.5)), (down, (0.85, 1.01))):
        span = np.linalg.norm(c.hands_body[:, 1, 12] - c.hands_body[:, 1, 0], axis=-1)[_active(c, "WristRight")]
        assert ratio[0] * hand_length < np.median(span) < ratio[1] * hand_length


def test_move_left_and_right_are_mirror_images():
    """MoveLeft: the left arm points left, the right arm sweeps across towards it (x is the performer's right)."""
    J = synthetic._J
    for subject in range(3):
        for name, still, moving, side in (
            ("MoveLeft", "WristLeft", "WristRight", -1.0),
            ("MoveRight", "WristRight", "WristLeft", 1.0),
        ):
            c = _clean(synthetic.CLASSES.index(name), subject)
            mid, act = _active(c, still, middle=True), _active(c, still)
            s, m = c.ntu_body[mid, J[still]], c.ntu_body[act, J[moving]]
            assert np.median(side * s[:, 0]) > 0.6  # pointing arm straight out to its own side
            assert c.ntu_body[mid, J[moving]].std(0).sum() > 2.5 * s.std(0).sum()  # the other arm sweeps ...
            assert (side * m[:, 0]).max() > -0.15  # ... across the body towards the pointing side
            assert (side * m[:, 0]).min() < -0.5  # ... from its own side


def test_upward_and_downward_differ_in_the_palms_not_the_movement():
    """v3: the same up-and-down movement; which stroke is the quick one is the take's habit,
    weakly tied to the signal."""
    J = synthetic._J
    skew, height = {}, {}
    for name in ("MoveUpward", "MoveDownward"):
        vals, ys = [], []
        for subject in range(40):
            c = _clean(synthetic.CLASSES.index(name), subject)
            out = c.ntu_body[:, J["WristRight"], 0] - c.ntu_body[:, J["ShoulderRight"], 0]
            act = out > 0.25  # the arm is out sideways: the signal, not the rest pose
            assert act.sum() > 20
            v = np.diff(c.ntu_body[:, J["WristRight"], 1])[act[1:]]
            vals.append((v.max() + v.min()) / (v.max() - v.min()))  # > 0: the quick stroke goes up
            ys.append(np.median(c.ntu_body[act, J["WristRight"], 1] - c.ntu_body[act, J["ShoulderRight"], 1]))
        skew[name], height[name] = np.array(vals), np.array(ys)
    for v in skew.values():  # both habits occur in both signals: the asymmetry is no class label
        assert (v > 0).mean() > 0.15 and (v < 0).mean() > 0.15
    assert skew["MoveUpward"].mean() > skew["MoveDownward"].mean()  # ... only a weak bias
    # the same average arm height: no static cue but the palms
    assert abs(height["MoveUpward"].mean() - height["MoveDownward"].mean()) < 0.03


# --------------------------------------------------------------------------- dataset, splits


def test_plan_and_metadata(samples):
    for i, s in enumerate(samples):
        subject, label, view, rep = synthetic.sample_plan(i)
        assert s.label == label == i % len(synthetic.CLASSES)
        assert s.meta["subject"] == subject and s.meta["view"] == view and s.meta["repetition"] == rep
        assert s.meta["yaw_deg"] == synthetic.VIEW_YAWS_DEG[view]
        assert s.meta["seed"] == 0 and s.id == synthetic.sample_id(i)
    plans = [synthetic.sample_plan(i) for i in range(1800)]
    views = np.bincount([p[2] for p in plans])
    assert (views == 600).all()  # balanced
    per_pair = {}
    for subject, label, view, _ in plans:
        per_pair.setdefault((subject, label), set()).add(view)
    assert len(per_pair) == 360 and all(v == {0, 1, 2} for v in per_pair.values())


def test_manifest_splits(dataset):
    out, manifest = dataset
    assert manifest["classes"] == list(synthetic.CLASSES)
    assert manifest["num_samples"] == N and manifest["rejected"] == []
    assert manifest["fingerprint"]["generator_version"] == synthetic.GENERATOR_VERSION
    assert set(manifest["streams"]) == {"x3d", "x2d", "tracking", "openpose"}
    meta = {}
    for rec in (json.loads(p.read_text()) for p in sorted(out.glob("shard-*.json"))):
        for j, sid in enumerate(rec["ids"]):
            meta[sid] = {k: v[j] for k, v in rec["meta"].items()} | {"label": rec["labels"][j]}
    sp = manifest["splits"]
    assert sorted(sp["all"]) == sorted(meta)
    for a, b, key in (("xsub_train", "xsub_test", "subject"), ("xview_train", "xview_test", "view")):
        assert sorted(sp[a] + sp[b]) == sorted(sp["all"])
        ka, kb = {meta[i][key] for i in sp[a]}, {meta[i][key] for i in sp[b]}
        assert ka and kb and not ka & kb
        for split in (a, b):
            assert {meta[i]["label"] for i in sp[split]} == set(range(len(synthetic.CLASSES)))
    assert {meta[i]["view"] for i in sp["xview_test"]} == set(synthetic.XVIEW_TEST_VIEWS)
    assert all(synthetic.is_xsub_test(meta[i]["subject"]) for i in sp["xsub_test"])


def test_dataset_reads_back_with_the_loader(dataset, samples):
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader

    out, _ = dataset
    ds = reader.open_dataset(out)
    streams, labels, idx = data.load_split(ds, "all", ["x3d", "openpose"])
    i = int(np.nonzero(ds.ids == samples[5].id)[0][0])
    k = int(np.nonzero(idx == i)[0][0])
    np.testing.assert_array_equal(streams["x3d"][k], samples[5].streams["x3d"].reshape(samples[5].length, -1))
    assert streams["openpose"][k].shape == (samples[5].length, skeleton.NUM_ONLINE_FEATURES)
    assert labels[k] == samples[5].label


def test_linear_baseline_and_cli(dataset, tmp_path, capsys):
    out, _ = dataset
    for feats in ("mean", "temporal"):
        acc = synthetic_cli.linear_baseline(out, "x3d", "xsub_train", "xsub_test", features=feats)
        assert 0.0 <= acc <= 1.0
    assert 0.0 <= synthetic_cli.linear_baseline(out, "x2d", "xview_train", "xview_test", method="lstsq") <= 1.0
    assert synthetic_cli.main(["--baseline", str(out), "--streams", "x2d", "--json"]) == 0
    rows = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert {(r["protocol"], r["features"], r["method"]) for r in rows} == {
        (p, f, m) for p in ("xsub", "xview") for f, m in synthetic_cli.BASELINE_MODELS
    }
    cli_out = tmp_path / "cli"
    assert synthetic_cli.main(["--out", str(cli_out), "--samples", "9", "--seed", "2", "--no_progress"]) == 0
    assert json.loads((cli_out / "manifest.json").read_text())["fingerprint"]["seed"] == 2
    # same directory, other arguments: refused, not mixed
    assert synthetic_cli.main(["--out", str(cli_out), "--samples", "9", "--seed", "3", "--no_progress"]) == 1


def test_workers_give_the_same_dataset(tmp_path):
    a = synthetic.write_dataset(tmp_path / "a", num_samples=12, seed=1, workers=1, progress=False)
    b = synthetic.write_dataset(tmp_path / "b", num_samples=12, seed=1, workers=2, progress=False)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]


# --------------------------------------------------------------------------- cache


def _count_builds(monkeypatch) -> list[Path]:
    calls: list[Path] = []
    real = synthetic.write_dataset

    def counting(out_dir, **kw):
        calls.append(Path(out_dir))
        return real(out_dir, **kw)

    monkeypatch.setattr(synthetic, "write_dataset", counting)
    return calls


def test_cache_is_built_once_and_reused(tmp_path, monkeypatch):
    calls = _count_builds(monkeypatch)
    p1 = synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False)
    p2 = synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False)
    assert p1 == p2 and len(calls) == 1
    assert p1.name == f"synthetic-v{synthetic.GENERATOR_VERSION}-seed0-n9"
    assert calls[0] != p1 and calls[0].parent == tmp_path  # built in a sibling, then renamed
    assert (p1 / "manifest.json").exists()
    assert not list(tmp_path.glob(".*.tmp-*"))
    p3 = synthetic.ensure_dataset(num_samples=9, seed=1, cache_dir=tmp_path, progress=False)
    assert p3 != p1 and len(calls) == 2
    monkeypatch.setenv("JAXGEST_CACHE", str(tmp_path))
    assert synthetic.ensure_dataset(num_samples=9, seed=0, progress=False) == p1 and len(calls) == 2


def test_interrupted_build_leaves_nothing_under_the_final_name(tmp_path, monkeypatch):
    real = synthetic.write_dataset

    def interrupted(out_dir, **kw):
        (Path(out_dir) / "shard-00000.npz").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(synthetic, "write_dataset", interrupted)
    with pytest.raises(KeyboardInterrupt):
        synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False)
    final = tmp_path / f"synthetic-v{synthetic.GENERATOR_VERSION}-seed0-n9"
    assert not final.exists() and not list(tmp_path.glob(".*.tmp-*"))
    # a build killed outright leaves its temp dir: the next build removes it
    stale = tmp_path / f".{final.name}.tmp-killed"
    stale.mkdir()
    (stale / "shard-00000.npz").write_bytes(b"half")
    monkeypatch.setattr(synthetic, "write_dataset", real)
    assert synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False) == final
    assert not stale.exists() and (final / "manifest.json").exists()


def test_concurrent_builds_produce_one_dataset(tmp_path, monkeypatch):
    calls = _count_builds(monkeypatch)
    results: list[Path] = []
    threads = [
        threading.Thread(
            target=lambda: results.append(
                synthetic.ensure_dataset(num_samples=9, seed=5, cache_dir=tmp_path, progress=False)
            )
        )
        for _ in range(2)
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert len(results) == 2 and results[0] == results[1]
    assert len(calls) == 1


def test_foreign_directory_under_the_cache_name_is_an_error(tmp_path):
    final = tmp_path / f"synthetic-v{synthetic.GENERATOR_VERSION}-seed0-n9"
    final.mkdir()
    (final / "junk").write_text("x")
    with pytest.raises(synthetic.SyntheticError, match="not a complete synthetic dataset"):
        synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False)


def test_a_cache_built_before_the_module_moved_is_still_the_dataset(tmp_path, monkeypatch):
    """Its fingerprint names the module's former home ("jaxgest.synthetic"); the generator version decides the data."""
    calls = _count_builds(monkeypatch)
    final = synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False)
    manifest = json.loads((final / "manifest.json").read_text())
    manifest["fingerprint"]["source"] = "jaxgest.synthetic"
    (final / "manifest.json").write_text(json.dumps(manifest))
    assert synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False) == final
    assert len(calls) == 1  # not rebuilt, not refused
    manifest["fingerprint"]["source"] = "somewhere.else"
    (final / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(synthetic.SyntheticError, match="not a complete synthetic dataset"):
        synthetic.ensure_dataset(num_samples=9, seed=0, cache_dir=tmp_path, progress=False)
