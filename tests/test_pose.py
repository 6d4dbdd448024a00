"""The pose front end: MediaPipe landmarks -> OpenPose layouts (pure, on landmarks MediaPipe recorded), the
estimator and the video converter on videos the tests write themselves, and the one line of a missing extra.

tests/data/mediapipe_holistic_frame.npz: MediaPipe holistic 0.10.21's pose (33, 4) and hands (21, 4) on one
frame of jaxgest.pose.render's figure (synthetic sample 3, seed 0, frame 36, 1280x720), made here."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from jaxgest.pose import extra, landmarks
from jaxgest.skeleton import layouts as skeleton

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="module")
def recorded():
    z = np.load(DATA / "mediapipe_holistic_frame.npz")
    return {k: z[k] for k in z.files}


def test_body25_map_on_recorded_landmarks(recorded):
    pose, (w, h) = recorded["pose"], recorded["size"]
    body = landmarks.body_from_pose33(pose, w, h)
    assert body.shape == (25, 3) and body.dtype == np.float32
    px = pose[:, :2] * [w, h]
    names = dict(zip(skeleton.BODY25.joints, body))
    np.testing.assert_allclose(names["Neck"][:2], (px[11] + px[12]) / 2, atol=1e-3)  # mid-shoulders
    assert names["Neck"][2] == pytest.approx(min(pose[11, 3], pose[12, 3]))
    np.testing.assert_allclose(names["MidHip"][:2], (px[23] + px[24]) / 2, atol=1e-3)
    for op, mp in (
        ("Nose", 0),
        ("RShoulder", 12),
        ("LShoulder", 11),
        ("RElbow", 14),
        ("LWrist", 15),
        ("RWrist", 16),
        ("RHip", 24),
        ("LKnee", 25),
        ("RAnkle", 28),
        ("LEye", 2),
        ("REar", 8),
        ("LHeel", 29),
        ("RBigToe", 32),
    ):
        np.testing.assert_allclose(names[op], [*px[mp], pose[mp, 3]], atol=1e-3, err_msg=op)
    assert not names["LSmallToe"].any() and not names["RSmallToe"].any()  # no MediaPipe counterpart: undetected
    # the camera sees the performer's right side on the image's left
    assert names["RShoulder"][0] < names["LShoulder"][0]


def test_low_visibility_is_undetected_and_coco_is_body25_without_midhip_and_feet(recorded):
    pose, (w, h) = recorded["pose"].copy(), recorded["size"]
    pose[15, 3] = 0.2  # left wrist: MediaPipe's guess for a hidden point
    pose[12, 3] = 0.4  # right shoulder: the neck (mid-shoulders) goes with it
    body = landmarks.body_from_pose33(pose, w, h)
    assert not body[7].any() and not body[2].any() and not body[1].any() and body[5, 2] > 0
    coco = landmarks.body_from_pose33(pose, w, h, layout="COCO")
    assert coco.shape == (18, 3)
    np.testing.assert_array_equal(coco[:8], body[:8])  # keypoints 0-7 are the same in both layouts
    np.testing.assert_array_equal(coco[8:], body[[9, 10, 11, 12, 13, 14, 15, 16, 17, 18]])
    assert not landmarks.body_from_pose33(None, w, h).any()
    with pytest.raises(ValueError, match=r"\(33, 2\+\)"):
        landmarks.body_from_pose33(pose[:25], w, h)


def test_hands_keep_mediapipes_order_which_is_openposes(recorded):
    (w, h), pose = recorded["size"], recorded["pose"]
    body, left, right = landmarks.openpose_from_holistic(pose, recorded["left_hand"], recorded["right_hand"], w, h)
    np.testing.assert_allclose(left[:, :2], recorded["left_hand"][:, :2] * [w, h], atol=1e-3)
    assert (left[:, 2] == 1).all() and (right[:, 2] == 1).all()
    # each hand's wrist point lies at the body's wrist of the same side (both say the performer's left / right)
    assert np.linalg.norm(left[0, :2] - body[7, :2]) < 20 and np.linalg.norm(right[0, :2] - body[4, :2]) < 20
    kp = skeleton.assemble_openpose(body[None], left[None], right[None])[0]
    assert kp.shape == (50, 3)
    feats = skeleton.openpose_features(kp)  # the 50-point LSTM input takes it unchanged
    assert feats.shape == (100,) and np.isfinite(feats).all() and np.abs(feats).max() < 10
    assert not landmarks.hand_from_mediapipe(None, w, h).any()


def test_mirror_flips_x_of_detected_points_only():
    pts = np.array([[100.0, 50.0, 0.9], [0.0, 0.0, 0.0]], np.float32)
    np.testing.assert_array_equal(
        landmarks.mirror_x(pts, 1280), np.array([[1180.0, 50.0, 0.9], [0.0, 0.0, 0.0]], np.float32)
    )


def test_a_missing_extra_is_one_line_naming_the_pip_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "mediapipe", None)  # import mediapipe -> ImportError
    with pytest.raises(
        extra.MissingExtraError, match=r"^the pose estimator needs the mediapipe package .*pip install -e '\.\[video\]'"
    ):
        extra.require("mediapipe", "video", "the pose estimator")
    monkeypatch.setitem(sys.modules, "djitellopySim", None)
    from jaxgest.serving import drone

    with pytest.raises(extra.MissingExtraError, match=r"--sink sim needs .*pip install -e '\.\[test\]'"):
        drone.open_sink("sim")


def test_online_video_without_the_extra_exits_with_the_install_line(monkeypatch, tmp_path):
    from experiments import online as online_cli

    monkeypatch.setitem(sys.modules, "mediapipe", None)
    monkeypatch.setattr(online_cli, "load", lambda args: _ScriptedRec([[0.5, 0.5]]))
    video = tmp_path / "v.avi"
    video.write_bytes(b"x")
    with pytest.raises(SystemExit, match=r"error: .*pip install -e '\.\[video\]'"):
        online_cli.main(["--workdir", "unused", "--video", str(video)])


class _ScriptedRec:
    classes, stream = ("a", "b"), "openpose"

    def __init__(self, probs):
        self.probs = [np.asarray(p, np.float32) for p in probs]

    def init_state(self):
        return 0

    def features(self, kp):
        return skeleton.openpose_features(kp)

    def step(self, state, x):
        return state + 1, self.probs[min(state, len(self.probs) - 1)]

    def warm_up(self):
        pass


# --------------------------------------------------------------------------- with the video extra


def _blank_video(path: Path, frames: int = 8, size=(320, 240)) -> Path:
    from jaxgest.pose import render

    rng = np.random.default_rng(0)
    return render.write_video(
        path, [rng.integers(0, 60, (size[1], size[0], 3), dtype=np.uint8) for _ in range(frames)], fps=15
    )


def test_estimator_finds_nobody_in_a_video_without_a_person(tmp_path):
    pytest.importorskip("cv2")
    pytest.importorskip("mediapipe")
    from jaxgest.pose import holistic, sources

    video = _blank_video(tmp_path / "empty.avi")
    with holistic.Estimator() as est:
        kps = [est.estimate(f.image) for f in sources.open_source(str(video))]
    assert len(kps) == 8
    assert not any(k.has_body or any(k.has_hands) for k in kps)
    assert all(not k.openpose().any() for k in kps)  # every point undetected: (0, 0, 0)
    with pytest.raises(sources.VideoError, match="no such video file"):
        next(sources.open_source(str(tmp_path / "missing.mp4")))


def test_estimator_finds_the_drawn_person_and_maps_it_onto_the_synthetic_stream():
    pytest.importorskip("cv2")
    pytest.importorskip("mediapipe")
    from jaxgest.data import synthetic
    from jaxgest.pose import holistic, render

    frames = render.synthetic_frames(3, seed=0, num_samples=3000)[30:40]
    op = synthetic.make_sample(3, seed=0, num_samples=3000).streams["openpose"][30:40]
    with holistic.Estimator(mirror=True) as est:
        kps = [est.estimate(f) for f in frames]
    assert all(k.has_body for k in kps)
    err = [np.linalg.norm(k.body[:8, :2] - o[:8, :2] * 2 / 3, axis=1)[(o[:8, 2] > 0)].mean() for k, o in zip(kps, op)]
    assert np.median(err) < 15  # pixels at 1280x720: the figure's joints are where the synthetic stream says


def test_video_converter_on_videos_the_test_writes(tmp_path):
    pytest.importorskip("cv2")
    pytest.importorskip("mediapipe")
    from data_prep import videos
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader

    src = tmp_path / "src"
    for c in ("clap", "wave"):
        (src / c).mkdir(parents=True)
        for i in range(2):
            _blank_video(src / c / f"v{i}.avi", frames=5 + i)
    (src / "wave" / "broken.mp4").write_bytes(b"not a video")
    out, js = tmp_path / "out", tmp_path / "json"
    assert (
        videos.main(
            ["--src", str(src), "--out", str(out), "--write_json", str(js), "--test_fraction", "0.5", "--no_progress"]
        )
        == 0
    )
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["classes"] == ["clap", "wave"] and manifest["num_samples"] == 4
    assert [r["id"] for r in manifest["rejected"]] == ["wave/broken"]
    assert "cannot open" in manifest["rejected"][0]["reason"]
    ds = reader.open_dataset(out)
    raw, labels, _ = data.load_split(ds, None, ("openpose",))
    assert sorted(len(r) for r in raw["openpose"]) == [5, 5, 6, 6]
    assert all(not np.asarray(r).any() for r in raw["openpose"])  # nobody in the videos: every frame undetected
    files = sorted((js / "clap" / "v1").iterdir())
    assert len(files) == 6 and files[0].name == "v1_000000000000_keypoints.json"
    assert json.loads(files[0].read_text()) == {"version": 1.3, "people": []}
    from data_prep import openpose

    assert [n for n, _ in openpose.frame_files(js / "clap" / "v1")] == list(range(6))  # the JSON reads back
    assert openpose.read_frame(files[0]).num_people == 0
    # resumable: a second run keeps the finished shard
    before = (out / "shard-00000.npz").stat().st_mtime_ns
    assert (
        videos.main(
            ["--src", str(src), "--out", str(out), "--write_json", str(js), "--test_fraction", "0.5", "--no_progress"]
        )
        == 0
    )
    assert (out / "shard-00000.npz").stat().st_mtime_ns == before


def test_video_converter_refuses_an_output_inside_its_source(tmp_path, capsys):
    from data_prep import videos

    (tmp_path / "src" / "wave").mkdir(parents=True)
    (tmp_path / "src" / "wave" / "a.mp4").write_bytes(b"x")
    assert videos.main(["--src", str(tmp_path / "src"), "--out", str(tmp_path / "src" / "out")]) == 1
    assert "must lie outside the source" in capsys.readouterr().err


def test_record_gestures_saves_clips_per_class_and_adds_takes(tmp_path):
    pytest.importorskip("cv2")
    from experiments import record_gestures

    src = _blank_video(tmp_path / "long.avi", frames=50, size=(160, 120))  # 15 fps
    out = tmp_path / "videos"
    saved = record_gestures.main(
        [
            "--video",
            str(src),
            "--classes",
            "wave,stop",
            "--takes",
            "2",
            "--seconds",
            "0.6",
            "--countdown",
            "0",
            "--out",
            str(out),
        ]
    )
    assert [p.relative_to(out).as_posix() for p in saved] == [
        "wave/wave_0.avi",
        "wave/wave_1.avi",
        "stop/stop_0.avi",
        "stop/stop_1.avi",
    ]
    from jaxgest.pose import sources

    assert [len(list(sources.read_video(str(p)))) for p in saved] == [9, 9, 9, 9]
    saved = record_gestures.main(
        [
            "--video",
            str(src),
            "--classes",
            "wave",
            "--takes",
            "1",
            "--countdown",
            "0",
            "--seconds",
            "0.6",
            "--out",
            str(out),
        ]
    )
    assert saved == [out / "wave" / "wave_2.avi"]  # re-running adds takes
    with pytest.raises(SystemExit, match="class names"):
        record_gestures.main(["--video", str(src), "--classes", "../up", "--out", str(out)])


def test_overlay_draws_skeleton_class_and_command(recorded):
    pytest.importorskip("cv2")
    from jaxgest.pose import holistic, overlay

    (w, h) = recorded["size"]
    body, left, right = landmarks.openpose_from_holistic(
        recorded["pose"], recorded["left_hand"], recorded["right_hand"], w, h
    )
    image = np.zeros((h, w, 3), np.uint8)
    out = overlay.draw(image, holistic.Keypoints(body, left, right), "MoveLeft 0.93", "MoveLeft")
    assert out.shape == image.shape and not image.any()  # a copy: the frame itself is untouched
    x, y = body[4, :2].astype(int)  # the right wrist is drawn
    assert out[y - 3 : y + 4, x - 3 : x + 4].any() and out[:90, :400].any()  # and the text


def test_video_converter_without_the_extra_is_one_line(tmp_path, monkeypatch, capsys):
    from data_prep import videos

    monkeypatch.setitem(sys.modules, "cv2", None)
    (tmp_path / "src" / "wave").mkdir(parents=True)
    (tmp_path / "src" / "wave" / "a.mp4").write_bytes(b"x")
    assert videos.main(["--src", str(tmp_path / "src"), "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert (
        len(err) == 1
        and err[0].startswith("error: data_prep.videos needs the cv2 package")
        and "pip install -e '.[video]'" in err[0]
    )
    assert not (tmp_path / "out").exists()  # nothing written
