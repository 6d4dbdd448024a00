"""Videos of a person made here, without a camera: the synthetic set's performances drawn as a filled human figure.

    render.synthetic_video("demo.mp4", [3, 17, 40], seed=0, num_samples=3000)   # clips back to back, 1280x720

MediaPipe finds this figure (body and both hands) like a person, so a video of held-out synthetic
clips drives the whole loop (video -> pose estimator -> recogniser -> commands -> drone) with no
third-party footage. The figure is drawn as a camera sees a person facing it (their right side on
the image's left); the synthetic set's own 2D streams place the right side on the right (Kinect's
convention), so a model trained on them reads this video's keypoints with ``mirror`` (docs/CAMERA.md).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from jaxgest.data import synthetic
from jaxgest.pose.extra import require
from jaxgest.skeleton import layouts as skeleton

SKIN, SHIRT, PANTS, HAIR, SHOE = (140, 170, 220), (160, 60, 30), (60, 50, 40), (30, 30, 40), (20, 20, 20)
BACKGROUND = (200, 205, 210)
_J = {name: i for i, name in enumerate(skeleton.NTU25.joints)}


def _pt(p) -> tuple[int, int]:
    return int(round(float(p[0]))), int(round(float(p[1])))


def _limb(cv2, img, a, b, width, colour) -> None:
    cv2.line(img, _pt(a), _pt(b), colour, max(1, int(width)), cv2.LINE_AA)
    cv2.circle(img, _pt(b), max(1, int(width / 2)), colour, -1, cv2.LINE_AA)


def draw_person(
    img: np.ndarray, ntu_J2: np.ndarray, hands_2x21x2: np.ndarray, depth_J: np.ndarray | None = None
) -> np.ndarray:
    """Draw a person on ``img`` (BGR, in place) from NTU-25 joints and two 21-point hands in pixels (left, right)."""
    cv2 = require("cv2", "video", "drawing a person")
    j = lambda name: ntu_J2[_J[name]]  # noqa: E731
    s = max(3.0, float(np.linalg.norm(j("SpineShoulder") - j("SpineBase"))) / 5.0)  # ~10 cm in pixels
    for side in ("Left", "Right"):
        _limb(cv2, img, j(f"Hip{side}"), j(f"Knee{side}"), 1.4 * s, PANTS)
        _limb(cv2, img, j(f"Knee{side}"), j(f"Ankle{side}"), 1.1 * s, PANTS)
        cv2.ellipse(img, _pt(j(f"Foot{side}")), (int(0.9 * s), int(0.4 * s)), 0, 0, 360, SHOE, -1, cv2.LINE_AA)
    arms = {
        side: (j(f"Shoulder{side}"), j(f"Elbow{side}"), j(f"Wrist{side}"), hands_2x21x2[k])
        for k, side in enumerate(("Left", "Right"))
    }
    far_first = sorted(arms, key=lambda side: -float(depth_J[_J[f"Shoulder{side}"]]) if depth_J is not None else 0.0)

    def arm(side: str) -> None:
        sh, el, wr, hand = arms[side]
        _limb(cv2, img, sh, el, 1.1 * s, SHIRT)
        _limb(cv2, img, el, wr, 0.8 * s, SKIN)
        cv2.fillConvexPoly(img, cv2.convexHull(hand[[0, 1, 5, 9, 13, 17]].astype(np.int32)), SKIN, cv2.LINE_AA)
        for a, b in skeleton.HAND21.bones:
            _limb(cv2, img, hand[b], hand[a], 0.22 * s, SKIN)

    arm(far_first[0])  # the arm behind the trunk first
    sl, sr, hl, hr = j("ShoulderLeft"), j("ShoulderRight"), j("HipLeft"), j("HipRight")
    out = lambda p, c: p + 0.25 * (p - c)  # noqa: E731
    centre = (sl + sr + hl + hr) / 4
    cv2.fillConvexPoly(
        img,
        cv2.convexHull(np.array([out(sl, centre), out(sr, centre), out(hr, centre), out(hl, centre)], np.int32)),
        SHIRT,
        cv2.LINE_AA,
    )
    arm(far_first[1])
    neck, head = j("Neck"), j("Head")
    _limb(cv2, img, j("SpineShoulder"), neck, 0.9 * s, SKIN)
    up = (head - neck) / (np.linalg.norm(head - neck) + 1e-6)
    face = head + 0.2 * s * up
    cv2.ellipse(img, _pt(face), (int(1.1 * s), int(1.4 * s)), 0, 0, 360, SKIN, -1, cv2.LINE_AA)
    cv2.ellipse(
        img,
        _pt(face - 0.5 * s * np.array([0.0, 1.0])),
        (int(1.15 * s), int(1.0 * s)),
        0,
        180,
        360,
        HAIR,
        -1,
        cv2.LINE_AA,
    )
    for e in (-1, 1):
        cv2.circle(img, _pt(face + [e * 0.45 * s, 0.0]), max(2, int(0.15 * s)), (40, 30, 20), -1, cv2.LINE_AA)
    cv2.ellipse(img, _pt(face + [0, 0.8 * s]), (int(0.4 * s), int(0.12 * s)), 0, 0, 360, (60, 60, 160), -1)
    return img


def synthetic_frames(index: int, *, seed: int, num_samples: int, size: tuple[int, int] = (1280, 720)) -> np.ndarray:
    """The (T, H, W, 3) BGR frames of synthetic sample ``index``, drawn as a camera (unmirrored) sees it."""
    require("cv2", "video", "drawing a person")
    _, clean = synthetic.generate(index, seed=seed, num_samples=num_samples)
    w, h = size
    scale = np.array([w / synthetic.IMAGE_SIZE[0], h / synthetic.IMAGE_SIZE[1]])
    ntu = synthetic.project(clean.ntu_cam) * scale
    hands = synthetic.project(clean.hands_cam) * scale
    ntu[..., 0], hands[..., 0] = w - ntu[..., 0], w - hands[..., 0]  # a camera's view: the right side on the left
    frames = np.empty((len(ntu), h, w, 3), np.uint8)
    for t in range(len(ntu)):
        frames[t] = BACKGROUND
        draw_person(frames[t], ntu[t], hands[t], clean.ntu_cam[t, :, 2])
    return frames


def write_video(path: str | Path, frames: Sequence[np.ndarray] | np.ndarray, fps: float = synthetic.FPS) -> Path:
    """BGR frames -> a video file (MJPG in .avi, mp4v otherwise)."""
    cv2 = require("cv2", "video", "writing a video")
    path = Path(path)
    frames = list(frames)
    if not frames:
        raise ValueError("no frames to write")
    h, w = frames[0].shape[:2]
    fourcc = cv2.VideoWriter_fourcc(*("MJPG" if path.suffix.lower() == ".avi" else "mp4v"))
    writer = cv2.VideoWriter(str(path), fourcc, float(fps), (w, h))
    if not writer.isOpened():
        raise OSError(f"{path}: OpenCV cannot write this video format")
    try:
        for f in frames:
            writer.write(f)
    finally:
        writer.release()
    return path


def synthetic_video(
    path: str | Path, indices: Sequence[int], *, seed: int, num_samples: int, size: tuple[int, int] = (1280, 720)
) -> list[tuple[int, int, int]]:
    """Synthetic samples ``indices`` drawn back to back into one video; returns (label, first frame,
    last frame) each."""
    clips, spans, t = [], [], 0
    for i in indices:
        frames = synthetic_frames(i, seed=seed, num_samples=num_samples, size=size)
        clips.append(frames)
        spans.append((synthetic.sample_plan(i)[1], t, t + len(frames) - 1))
        t += len(frames)
    write_video(path, np.concatenate(clips))
    return spans
