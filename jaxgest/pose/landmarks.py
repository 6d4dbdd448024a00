"""MediaPipe landmarks -> the project's OpenPose layouts (BODY_25 / COCO-18 body, 2 x 21 hands), numpy only.

MediaPipe pose has 33 landmarks with normalised image coordinates (x, y in [0, 1] of the width and
height) and a ``visibility`` in [0, 1]; its hands have 21 landmarks in OpenPose's hand order (wrist,
then thumb, index, middle, ring, little finger, 4 points each) and no confidence of their own. The
OpenPose layouts are in pixels with a confidence per point and (0, 0, 0) for an undetected point.

The map, point by point (``BODY25_FROM_POSE33``): OpenPose's neck is the mid-shoulder point and its
MidHip the mid-hip point (each with the lower confidence of the two); eyes, ears, nose, shoulders,
elbows, wrists, hips, knees, ankles and heels are MediaPipe's own; BigToe is MediaPipe's foot index;
SmallToe has no MediaPipe counterpart and stays undetected. "Left" is the subject's left in both.
A point whose visibility is below ``min_visibility`` (MediaPipe's own drawing threshold, 0.5) is
undetected, as OpenPose leaves a point it cannot see: training data never saw a guessed limb.
"""

from __future__ import annotations

import numpy as np

from jaxgest.skeleton import layouts as skeleton

NUM_POSE = 33
NUM_HAND = skeleton.HAND21.num_joints
MIN_VISIBILITY = 0.5
HAND_CONFIDENCE = 1.0  # MediaPipe reports a hand as found or not; a found hand's points are all detected

POSE33 = (
    "nose",
    "left_eye_inner",
    "left_eye",
    "left_eye_outer",
    "right_eye_inner",
    "right_eye",
    "right_eye_outer",
    "left_ear",
    "right_ear",
    "mouth_left",
    "mouth_right",
    "left_shoulder",
    "right_shoulder",
    "left_elbow",
    "right_elbow",
    "left_wrist",
    "right_wrist",
    "left_pinky",
    "right_pinky",
    "left_index",
    "right_index",
    "left_thumb",
    "right_thumb",
    "left_hip",
    "right_hip",
    "left_knee",
    "right_knee",
    "left_ankle",
    "right_ankle",
    "left_heel",
    "right_heel",
    "left_foot_index",
    "right_foot_index",
)
_P = {name: i for i, name in enumerate(POSE33)}

# each OpenPose point: the MediaPipe landmarks it is the mean of (empty: no counterpart, always undetected)
BODY25_FROM_POSE33: tuple[tuple[int, ...], ...] = tuple(
    tuple(_P[n] for n in names)
    for names in (
        ("nose",),
        ("left_shoulder", "right_shoulder"),
        ("right_shoulder",),
        ("right_elbow",),
        ("right_wrist",),
        ("left_shoulder",),
        ("left_elbow",),
        ("left_wrist",),
        ("left_hip", "right_hip"),
        ("right_hip",),
        ("right_knee",),
        ("right_ankle",),
        ("left_hip",),
        ("left_knee",),
        ("left_ankle",),
        ("right_eye",),
        ("left_eye",),
        ("right_ear",),
        ("left_ear",),
        ("left_foot_index",),
        (),
        ("left_heel",),
        ("right_foot_index",),
        (),
        ("right_heel",),
    )
)
# COCO-18 is BODY_25 without MidHip (8) and the feet (19-24)
COCO18_FROM_BODY25 = (0, 1, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13, 14, 15, 16, 17, 18)
BODY_LAYOUTS = {"BODY_25": skeleton.BODY25.num_joints, "COCO": len(COCO18_FROM_BODY25)}


def _as_points(landmarks: np.ndarray | None, count: int, what: str) -> np.ndarray | None:
    if landmarks is None:
        return None
    a = np.asarray(landmarks, np.float64)
    if a.ndim != 2 or a.shape[0] != count or a.shape[1] < 2:
        raise ValueError(f"{what} landmarks must be ({count}, 2+) (x, y[, z, visibility]), got {a.shape}")
    return a


def body_from_pose33(
    pose_33C: np.ndarray | None,
    width: int,
    height: int,
    *,
    layout: str = "BODY_25",
    min_visibility: float = MIN_VISIBILITY,
) -> np.ndarray:
    """(33, 4) normalised (x, y, z, visibility) pose landmarks -> (25, 3) BODY_25 (or (18, 3) COCO) pixels + confidence.

    ``None`` (no person) gives all zeros. A (33, 2) or (33, 3) array without visibility counts every
    landmark as seen (confidence 1).
    """
    if layout not in BODY_LAYOUTS:
        raise ValueError(f"layout must be one of {sorted(BODY_LAYOUTS)}, got {layout!r}")
    out = np.zeros((skeleton.BODY25.num_joints, 3), np.float32)
    pose = _as_points(pose_33C, NUM_POSE, "pose")
    if pose is not None:
        vis = pose[:, 3] if pose.shape[1] >= 4 else np.ones(NUM_POSE)
        xy = pose[:, :2] * np.array([width, height], np.float64)
        for j, src in enumerate(BODY25_FROM_POSE33):
            if not src:
                continue
            conf = float(min(vis[list(src)]))
            if conf >= min_visibility and np.isfinite(xy[list(src)]).all():
                out[j] = (*xy[list(src)].mean(0), conf)
    return out if layout == "BODY_25" else out[list(COCO18_FROM_BODY25)]


def hand_from_mediapipe(hand_21C: np.ndarray | None, width: int, height: int) -> np.ndarray:
    """(21, 2+) normalised hand landmarks -> (21, 3) pixels + confidence (OpenPose's hand order is MediaPipe's);
    ``None`` (hand not found) gives all zeros."""
    out = np.zeros((NUM_HAND, 3), np.float32)
    hand = _as_points(hand_21C, NUM_HAND, "hand")
    if hand is not None and np.isfinite(hand[:, :2]).all():
        out[:, :2] = hand[:, :2] * np.array([width, height], np.float64)
        out[:, 2] = HAND_CONFIDENCE
    return out


def openpose_from_holistic(
    pose_33C: np.ndarray | None,
    left_21C: np.ndarray | None,
    right_21C: np.ndarray | None,
    width: int,
    height: int,
    *,
    layout: str = "BODY_25",
    min_visibility: float = MIN_VISIBILITY,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One frame's holistic landmarks -> (body (J, 3), left hand (21, 3), right hand (21, 3)) in OpenPose's layouts."""
    return (
        body_from_pose33(pose_33C, width, height, layout=layout, min_visibility=min_visibility),
        hand_from_mediapipe(left_21C, width, height),
        hand_from_mediapipe(right_21C, width, height),
    )


def mirror_x(points_JC: np.ndarray, width: int) -> np.ndarray:
    """Detected points' x -> width - x, names unchanged (undetected points stay (0, 0, 0)): keypoints of a camera
    image in the mirrored geometry of a model trained with the right side on the image's right (the synthetic set)."""
    out = np.array(points_JC, np.float32, copy=True)
    seen = out[..., 2] > 0
    out[..., 0] = np.where(seen, width - out[..., 0], 0.0)
    return out
