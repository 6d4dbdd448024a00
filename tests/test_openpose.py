"""OpenPose readers against the real fixture and constructed files, the online features, the class-folder converter."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from data_prep import openpose
from data_prep.openpose import OpenPoseError, read_frame, read_sequence
from jaxgest.skeleton import layouts as skeleton

FIXTURE = Path(__file__).parent / "data" / "openpose" / "psl_good"
MISSING = [10, 59, 78, 86, 89, 93, 94, 95, 96, 104, 106, 114, 122, 123]


def _name(n: int) -> str:
    return f"{n:012d}_keypoints.json"


def _person(
    body: np.ndarray, left: np.ndarray | None = None, right: np.ndarray | None = None, old: bool = False
) -> dict:
    sfx = "" if old else "_2d"
    return {
        "person_id": [-1],
        f"pose_keypoints{sfx}": np.asarray(body, float).ravel().tolist(),
        f"hand_left_keypoints{sfx}": [] if left is None else np.asarray(left, float).ravel().tolist(),
        f"hand_right_keypoints{sfx}": [] if right is None else np.asarray(right, float).ravel().tolist(),
    }


def _write(path: Path, people: list[dict]) -> Path:
    path.write_text(json.dumps({"version": 1.3, "people": people}))
    return path


def _body(x: float, y: float, conf: float = 0.9, k: int = 25, width: float = 40.0) -> np.ndarray:
    """A BODY_25/COCO body around neck (x, y): shoulders at +-width/2, the rest scattered below."""
    b = np.zeros((k, 3))
    b[:, 0] = x + np.linspace(-width / 2, width / 2, k)
    b[:, 1] = y + np.linspace(-10, 80, k)
    b[:, 2] = conf
    b[1, :2] = (x, y)
    b[2, :2] = (x - width / 2, y)
    b[5, :2] = (x + width / 2, y)
    return b


# --------------------------------------------------------------------------- real fixture


def test_read_frame_fixture():
    fr = read_frame(FIXTURE / _name(1))
    assert fr.layout == "BODY_25" and fr.num_people == 1
    assert fr.body.shape == (1, 25, 3) and fr.left_hand.shape == fr.right_hand.shape == (1, 21, 3)
    np.testing.assert_allclose(fr.body[0, 0], [711.072, 172.976, 0.865881], rtol=1e-6)
    np.testing.assert_allclose(fr.body[0, 11], [0, 0, 0])  # an undetected keypoint stays exactly 0
    np.testing.assert_allclose(fr.right_hand[0, 0], [645.08, 489.878, 0.56507], rtol=1e-6)
    np.testing.assert_allclose(fr.left_hand[0, 0], [1009.89, 575.042, 0.0302895], rtol=1e-6)


def test_read_sequence_fixture():
    seq = read_sequence(FIXTURE)
    assert seq.layout == "BODY_25"
    assert seq.frames.size == 115 and seq.frames[0] == 1 and seq.frames[-1] == 129
    assert sorted(set(range(1, 130)) - set(seq.frames.tolist())) == MISSING
    assert seq.missing_frames == 14 and np.all(np.diff(seq.frames) > 0)
    assert seq.body.shape == (115, 25, 3) and seq.left_hand.shape == (115, 21, 3)
    assert seq.num_people.tolist() == [1] * 115
    # the left hand is mostly undetected (confidence ~0.02), the right hand is well detected
    assert seq.left_hand[..., 2].mean() < 0.05 < 0.5 < seq.right_hand[..., 2].mean()
    last = read_frame(FIXTURE / _name(129))
    np.testing.assert_array_equal(seq.body[-1], last.body[0])
    kp = seq.openpose()
    assert kp.shape == (115, 50, 3) and kp.dtype == np.float32
    np.testing.assert_array_equal(kp[:, :8], seq.body[:, :8])
    np.testing.assert_array_equal(kp[:, 8:29], seq.left_hand)
    np.testing.assert_array_equal(kp[:, 29:], seq.right_hand)


def test_interpolated_fixture():
    seq = read_sequence(FIXTURE)
    full = seq.interpolated()
    assert full.frames.tolist() == list(range(1, 130))
    at = np.searchsorted(full.frames, seq.frames)
    np.testing.assert_array_equal(full.body[at], seq.body)  # existing frames exactly
    np.testing.assert_array_equal(full.right_hand[at], seq.right_hand)
    i9, i11 = seq.frames.tolist().index(9), seq.frames.tolist().index(11)
    a, b = seq.body[i9], seq.body[i11]
    both = (a[:, 2] > 0) & (b[:, 2] > 0)
    np.testing.assert_allclose(full.body[9][both], 0.5 * (a + b)[both], rtol=1e-5)
    assert np.all(full.body[9][~both] == 0)
    assert full.num_people[9] == 0 and full.num_people[8] == 1


# --------------------------------------------------------------------------- constructed files


def test_old_keys_and_coco_and_empty_hands(tmp_path):
    body = _body(100, 50, k=18)
    hand = np.tile([[200.0, 300.0, 0.7]], (21, 1))
    old = read_frame(_write(tmp_path / _name(0), [_person(body, hand, None, old=True)]))
    assert old.layout == "COCO" and old.body.shape == (1, 18, 3)
    np.testing.assert_allclose(old.body[0], body, rtol=1e-6)
    np.testing.assert_allclose(old.left_hand[0], hand, rtol=1e-6)
    assert np.all(old.right_hand == 0)  # empty hand -> zeros with confidence 0
    new = read_frame(_write(tmp_path / _name(1), [_person(body, hand, None)]))
    np.testing.assert_array_equal(new.body, old.body)
    # hands not run at all (keys absent)
    p = _person(body)
    del p["hand_left_keypoints_2d"], p["hand_right_keypoints_2d"]
    bare = read_frame(_write(tmp_path / _name(2), [p]))
    assert np.all(bare.left_hand == 0) and np.all(bare.right_hand == 0)
    nobody = read_frame(_write(tmp_path / _name(3), []))
    assert nobody.layout is None and nobody.body.shape == (0, 0, 3)


def test_frames_with_nobody_are_zero(tmp_path):
    _write(tmp_path / ("vid_" + _name(0)), [_person(_body(100, 50))])
    _write(tmp_path / ("vid_" + _name(1)), [])
    _write(tmp_path / ("vid_" + _name(5)), [_person(_body(102, 50))])
    seq = read_sequence(tmp_path)
    assert seq.frames.tolist() == [0, 1, 5] and seq.missing_frames == 3
    assert np.all(seq.body[1] == 0) and np.all(seq.body[0, :, 2] > 0)
    assert seq.num_people.tolist() == [1, 0, 1]


def test_multi_person_selection(tmp_path):
    # the signer A stands at x=300, moves slowly; the bystander B at x=600 is sharper in
    # frame 0 but weaker overall; the JSON order swaps; A is missing in frame 3
    rng = np.random.default_rng(0)
    for t in range(8):
        a = _body(300 + 2 * t, 200, conf=0.8, width=60)
        b = _body(600, 210 + rng.normal(), conf=0.95 if t == 0 else 0.3, width=60)
        people = [_person(b), _person(a)] if t % 2 else [_person(a), _person(b)]
        if t == 3:
            people = [_person(b)]
        _write(tmp_path / _name(t), people)
    seq = read_sequence(tmp_path)
    assert seq.num_people.tolist() == [2, 2, 2, 1, 2, 2, 2, 2]
    for t in range(8):
        if t == 3:
            assert np.all(seq.body[t] == 0)  # the main person is absent: zeros, not the bystander
        else:
            assert seq.body[t, 1, 0] == pytest.approx(300 + 2 * t)
    # the rule on its own
    bodies = [read_frame(tmp_path / _name(t)).body for t in range(8)]
    assert openpose.select_main_person(bodies) == [0, 1, 0, None, 0, 1, 0, 1]


def test_two_people_main_is_the_steadier_track(tmp_path):
    # a person who enters late with high confidence does not take over a long, steady track
    for t in range(10):
        people = [_person(_body(100, 100, conf=0.6))]
        if t >= 8:
            people.append(_person(_body(400, 100, conf=1.0)))
        _write(tmp_path / _name(t), people)
    seq = read_sequence(tmp_path)
    assert np.all(seq.body[:, 1, 0] == 100)


@pytest.mark.parametrize(
    "content, message",
    [
        ("{not json", "malformed JSON"),
        ('{"version": 1.3}', "no 'people' list"),
        ("[1, 2]", "no 'people' list"),
        ('{"people": [{"pose_keypoints_2d": [1, 2, 3, 4]}]}', "expected 75 (BODY_25) or 54 (COCO-18)"),
        ('{"people": [{"pose_keypoints_2d": ' + json.dumps([1.0] * 72) + "}]}", "expected 75"),
        ('{"people": [{"face_keypoints_2d": []}]}', "no pose_keypoints_2d"),
        (
            '{"people": [{"pose_keypoints_2d": ' + json.dumps([1.0] * 75) + ', "hand_left_keypoints_2d": [1, 2, 3]}]}',
            "expected 63",
        ),
        ('{"people": [{"pose_keypoints_2d": ' + json.dumps([1.0] * 74 + [None]) + "}]}", "NaN, inf or null"),
        ('{"people": [{"pose_keypoints_2d": "abc"}]}', "is not a list"),
        (
            '{"people": [{"pose_keypoints_2d": ' + json.dumps([1.0] * 75) + "}, "
            '{"pose_keypoints_2d": ' + json.dumps([1.0] * 54) + "}]}",
            "person 1 is COCO",
        ),
        ('{"people": [3]}', "is not an object"),
    ],
)
def test_read_frame_errors(tmp_path, content, message):
    path = tmp_path / _name(7)
    path.write_text(content)
    with pytest.raises(OpenPoseError) as e:
        read_frame(path)
    assert str(path) in str(e.value) and message in str(e.value)
    with pytest.raises(OpenPoseError) as e:  # the sequence reader names the same file
        read_sequence(tmp_path)
    assert str(path) in str(e.value)


def test_read_sequence_errors(tmp_path):
    with pytest.raises(OpenPoseError, match="no \\*_keypoints.json files"):
        read_sequence(tmp_path)
    (tmp_path / "notes.txt").write_text("x")
    with pytest.raises(OpenPoseError, match=str(tmp_path)):
        read_sequence(tmp_path)
    with pytest.raises(OpenPoseError, match="not a directory"):
        read_sequence(tmp_path / "absent")
    _write(tmp_path / _name(0), [_person(_body(1, 1))])
    _write(tmp_path / _name(1), [_person(_body(1, 1, k=18))])
    with pytest.raises(OpenPoseError, match="mixed layouts") as e:
        read_sequence(tmp_path)
    assert _name(1) in str(e.value)
    (tmp_path / _name(1)).unlink()
    _write(tmp_path / ("b_" + _name(0)), [_person(_body(1, 1))])
    with pytest.raises(OpenPoseError, match="two videos"):
        read_sequence(tmp_path)
    (tmp_path / ("b_" + _name(0))).unlink()
    _write(tmp_path / "x_123_keypoints.json", [])
    with pytest.raises(OpenPoseError, match="12-digit") as e:
        read_sequence(tmp_path)
    assert "x_123_keypoints.json" in str(e.value)
    (tmp_path / "x_123_keypoints.json").unlink()
    (tmp_path / _name(0)).unlink()
    _write(tmp_path / _name(4), [])
    with pytest.raises(OpenPoseError, match="nobody detected"):
        read_sequence(tmp_path)


# --------------------------------------------------------------------------- features


def _keypoints(t: int = 4, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    kp = np.zeros((t, 50, 3), np.float32)
    kp[..., :2] = rng.uniform(100, 500, (t, 50, 2))
    kp[..., 2] = rng.uniform(0.1, 1.0, (t, 50))
    kp[:, 20] = 0  # undetected keypoint
    return kp


def test_features_normalisation():
    kp = _keypoints()
    f = skeleton.openpose_features(kp)
    assert f.shape == (4, 100) and f.dtype == np.float32
    xy = f.reshape(4, 50, 2)
    np.testing.assert_allclose(xy[:, skeleton.NECK], 0, atol=1e-6)  # centred on the neck
    width = np.linalg.norm(xy[:, skeleton.R_SHOULDER] - xy[:, skeleton.L_SHOULDER], axis=-1)
    np.testing.assert_allclose(width, 1, rtol=1e-5)  # scaled by the shoulder width
    assert np.all(xy[:, 20] == 0)
    expected = (kp[0, 7, :2] - kp[0, 1, :2]) / np.linalg.norm(kp[0, 2, :2] - kp[0, 5, :2])
    np.testing.assert_allclose(xy[0, 7], expected, rtol=1e-5)
    # invariant to where the person stands and how far from the camera (detected points only)
    moved = kp.copy()
    moved[..., :2] = kp[..., :2] * 2.5 + np.array([-40.0, 75.0], np.float32)
    moved[:, 20] = 0
    np.testing.assert_allclose(skeleton.openpose_features(moved), f, atol=1e-5)
    fc = skeleton.openpose_features(kp, confidence=True)
    assert fc.shape == (4, 150)
    np.testing.assert_array_equal(fc[:, :100], f)
    np.testing.assert_allclose(fc[:, 100:], kp[..., 2])
    assert np.all(fc[:, 120] == 0)


def test_features_one_frame_matches_sequence():
    kp = _keypoints(6, seed=1)
    f = skeleton.openpose_features(kp, confidence=True)
    for t in range(6):
        np.testing.assert_array_equal(skeleton.openpose_features(kp[t], confidence=True), f[t])
        np.testing.assert_array_equal(skeleton.openpose_features(kp[t : t + 1], confidence=True)[0], f[t])


def test_features_fallbacks_and_missing_reference():
    kp = _keypoints(4, seed=2)
    # frame 0: no neck -> centre on the shoulder midpoint
    kp[0, skeleton.NECK] = 0
    # frame 1: no left shoulder -> scale twice the neck-right-shoulder distance
    kp[1, skeleton.L_SHOULDER] = 0
    # frame 2: no neck and no right shoulder -> no reference: all zeros, confidences too
    kp[2, [skeleton.NECK, skeleton.R_SHOULDER]] = 0
    fc = skeleton.openpose_features(kp, confidence=True)
    xy = fc[:, :100].reshape(4, 50, 2)
    mid = 0.5 * (kp[0, 2, :2] + kp[0, 5, :2])
    np.testing.assert_allclose(xy[0, 0], (kp[0, 0, :2] - mid) / np.linalg.norm(kp[0, 2, :2] - kp[0, 5, :2]), rtol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(xy[1, skeleton.R_SHOULDER]), 0.5, rtol=1e-5)
    assert np.all(fc[2] == 0)
    assert np.count_nonzero(fc[3]) == 150 - 2 - 3  # frame 3: only the neck (0, 0) and keypoint 20 are zero
    # a low-confidence threshold marks the fixture's hand noise undetected
    kp[3, 8:29, 2] = 0.02
    f = skeleton.openpose_features(kp, confidence=True, min_confidence=0.05)
    assert np.all(f[3, 16:58] == 0) and np.all(f[3, 108:129] == 0)


def test_features_on_fixture():
    kp = read_sequence(FIXTURE).openpose()
    f = skeleton.openpose_features(kp, confidence=True)
    assert f.shape == (115, 150) and np.all(np.isfinite(f))
    undetected = kp[..., 2] == 0
    assert np.all(f[:, :100].reshape(115, 50, 2)[undetected] == 0)
    assert np.all(f[:, 100:][undetected] == 0)
    with pytest.raises(ValueError, match="must be"):
        skeleton.openpose_features(np.zeros((3, 49, 3)))


def test_assemble_openpose_shapes():
    with pytest.raises(ValueError, match="left_hand"):
        skeleton.assemble_openpose(np.zeros((2, 25, 3)), np.zeros((2, 20, 3)), np.zeros((2, 21, 3)))
    kp = skeleton.assemble_openpose(np.ones((2, 18, 3)), np.zeros((2, 21, 3)), np.zeros((2, 21, 3)))
    assert kp.shape == (2, 50, 3) and kp[:, :8].sum() == 48


def test_interpolate_missing():
    frames = np.array([2, 3, 6])
    v = np.array([[0.0, 10.0], [1.0, 20.0], [4.0, 50.0]])
    grid, out = skeleton.interpolate_missing(frames, v)
    assert grid.tolist() == [2, 3, 4, 5, 6]
    np.testing.assert_allclose(out, [[0, 10], [1, 20], [2, 30], [3, 40], [4, 50]])
    kp = np.zeros((3, 2, 3))
    kp[:, 0] = [[0, 0, 1], [3, 3, 1], [6, 6, 1]]
    kp[:, 1] = [[5, 5, 1], [5, 5, 1], [0, 0, 0]]  # undetected at the right end of the gap
    grid, out = skeleton.interpolate_missing(frames, kp, keypoints=True)
    np.testing.assert_allclose(out[2:4, 0], [[4, 4, 1], [5, 5, 1]])
    assert np.all(out[2:4, 1] == 0) and np.all(out[:2, 1] == kp[:2, 1])
    g1, o1 = skeleton.interpolate_missing(np.array([7]), kp[:1])
    assert g1.tolist() == [7] and np.array_equal(o1, kp[:1])
    with pytest.raises(ValueError, match="strictly increasing"):
        skeleton.interpolate_missing(np.array([1, 1, 2]), v)
    with pytest.raises(ValueError, match="first dim"):
        skeleton.interpolate_missing(frames, v[:2])


# --------------------------------------------------------------------------- class-folder converter


def _make_tree(root: Path) -> None:
    """ROOT/<class>/<recording>/: recordings cut from the fixture; one broken recording."""
    files = sorted(FIXTURE.glob("*_keypoints.json"))
    for c, cls in enumerate(("good", "wave")):
        for r in range(4):
            d = root / cls / f"rec{r}"
            d.mkdir(parents=True)
            for f in files[c * 10 + r * 3 : c * 10 + r * 3 + 6]:
                shutil.copy(f, d / f.name)
    (root / "wave" / "rec3" / files[26].name).write_text("{broken")


def _shard_stream(out: Path, stream: str) -> dict[str, np.ndarray]:
    manifest = json.loads((out / "manifest.json").read_text())
    result = {}
    for sh in manifest["shards"]:
        with np.load(out / sh["file"]) as z:
            off = z["offsets"]
            for j, sid in enumerate(z["ids"]):
                result[str(sid)] = z[f"stream/{stream}"][off[j] : off[j + 1]]
    return result


def test_convert_folders(tmp_path):
    root, out = tmp_path / "src", tmp_path / "out"
    _make_tree(root)
    m = openpose.convert_folders(root, out, test_fraction=0.25, seed=3, body_layout="BODY_25", progress=False)
    assert m["classes"] == ["good", "wave"]
    assert m["num_samples"] == 7 and [r["id"] for r in m["rejected"]] == ["wave/rec3"]
    assert "malformed JSON" in m["rejected"][0]["reason"]
    assert sorted(m["splits"]["train"] + m["splits"]["test"]) == sorted(
        [f"good/rec{r}" for r in range(4)] + [f"wave/rec{r}" for r in range(3)]
    )
    assert sum(i.startswith("good/") for i in m["splits"]["test"]) == 1
    assert m["streams"] == {
        "openpose": {"shape": [None, 50, 3], "dtype": "float32"},
        "body": {"shape": [None, 25, 3], "dtype": "float32"},
    }
    stored = _shard_stream(out, "openpose")
    np.testing.assert_array_equal(stored["good/rec1"], read_sequence(root / "good" / "rec1").openpose())
    side = json.loads((out / "shard-00000.json").read_text())
    j = side["ids"].index("good/rec1")
    assert side["meta"]["frames_first"][j] == 4 and side["meta"]["num_files"][j] == 6
    assert side["meta"]["layout"][j] == "BODY_25"
    # deterministic: the same seed gives the same split, another run into a new dir agrees
    m2 = openpose.convert_folders(
        root, tmp_path / "out2", test_fraction=0.25, seed=3, body_layout="BODY_25", progress=False
    )
    assert m2["splits"] == m["splits"]
    # resume: re-running into the same directory skips the finished shard
    before = (out / "shard-00000.npz").stat().st_mtime_ns
    openpose.convert_folders(root, out, test_fraction=0.25, seed=3, body_layout="BODY_25", progress=False)
    assert (out / "shard-00000.npz").stat().st_mtime_ns == before


def test_convert_folders_split_file_interpolate_and_reader(tmp_path):
    root, out = tmp_path / "src", tmp_path / "out"
    _make_tree(root)
    shutil.rmtree(root / "wave" / "rec3")
    lines = [
        f"{c}/rec{r} {'test' if r == 0 else 'train'}"
        for c in ("good", "wave")
        for r in range(4)
        if (c, r) != ("wave", 3)
    ]
    (tmp_path / "splits.txt").write_text("# id split\n" + "\n".join(lines) + "\n")
    openpose.main(
        [
            "--src",
            str(root),
            "--out",
            str(out),
            "--split_file",
            str(tmp_path / "splits.txt"),
            "--interpolate",
            "--no_progress",
        ]
    )
    m = json.loads((out / "manifest.json").read_text())
    assert m["splits"]["test"] == ["good/rec0", "wave/rec0"] and len(m["splits"]["train"]) == 5
    stored = _shard_stream(out, "openpose")
    # rec2 of 'good' holds fixture frames 7, 8, 9, 11, 12, 13: put on the uniform grid 7..13
    assert stored["good/rec2"].shape == (7, 50, 3) and stored["good/rec3"].shape == (6, 50, 3)
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader

    ds = reader.open_dataset(out)
    streams, labels, _ = data.load_split(ds, "test", ["openpose"])
    assert streams["openpose"].values.shape[1] == 100 and labels.tolist() == [0, 1]
    np.testing.assert_allclose(streams["openpose"][0], skeleton.openpose_features(stored["good/rec0"]))
    (tmp_path / "bad.txt").write_text("good/rec0 test\n")
    with pytest.raises(OpenPoseError, match="no split for"):
        openpose.convert_folders(root, tmp_path / "o3", split_file=tmp_path / "bad.txt", progress=False)
    (tmp_path / "bad.txt").write_text("good/nope test\n")
    with pytest.raises(OpenPoseError, match="bad.txt:1: unknown recording"):
        openpose.convert_folders(root, tmp_path / "o4", split_file=tmp_path / "bad.txt", progress=False)


@pytest.mark.parametrize(
    "doc, reason",
    [
        ({"version": 1.3}, "no 'people' list"),
        ({"people": [{"pose_keypoints_2d": [1.0, 2.0, 0.9] * 24 + [1.0]}]}, "pose_keypoints_2d has 73 values"),
        (
            {"people": [{"pose_keypoints_2d": [1.0, 2.0, 0.9] * 25, "hand_left_keypoints_2d": [0.5] * 60}]},
            "hand_left_keypoints_2d has 60 values",
        ),
    ],
    ids=["no_people", "truncated_pose", "truncated_hand"],
)
def test_malformed_frame_is_a_rejected_sample_naming_the_file(tmp_path, doc, reason):
    root = tmp_path / "src"
    _make_tree(root)
    broken = sorted((root / "good" / "rec1").glob("*_keypoints.json"))[2]
    broken.write_text(json.dumps(doc))
    m = openpose.convert_folders(root, tmp_path / "out", progress=False)
    rejected = {r["id"]: r["reason"] for r in m["rejected"]}
    assert set(rejected) == {"good/rec1", "wave/rec3"} and m["num_samples"] == 6
    assert rejected["good/rec1"].startswith(f"OpenPoseError: {broken}: ") and reason in rejected["good/rec1"]


def test_one_recording_per_class_warns_that_the_test_split_is_empty(tmp_path, capsys):
    files = sorted(FIXTURE.glob("*_keypoints.json"))
    for c, cls in enumerate(("good", "wave")):
        d = tmp_path / "src" / cls / "rec0"
        d.mkdir(parents=True)
        for f in files[c * 6 : c * 6 + 4]:
            shutil.copy(f, d / f.name)
    assert openpose.main(["--src", str(tmp_path / "src"), "--out", str(tmp_path / "out"), "--no_progress"]) == 0
    warnings_ = [l for l in capsys.readouterr().err.splitlines() if l.startswith("warning: ")]
    assert any("split 'test' is empty" in l for l in warnings_)
    assert any(
        "--test_fraction 0.2 holds out no sample of 2 of the 2 classes" in l
        and "'good' (1), 'wave' (1)" in l
        and "--split_file" in l
        for l in warnings_
    ), warnings_
    assert json.loads((tmp_path / "out" / "manifest.json").read_text())["splits"]["test"] == []
