"""Joint layouts (NTU-25, OpenPose BODY_25 / COCO-18, hand-21), bones and per-frame features.

numpy only: used by data_prep (offline, JAX-free), by the synthetic generator and by
the online recogniser's host-side feature code.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from jaxgest.errors import UserError


@dataclasses.dataclass(frozen=True)
class Layout:
    """A named joint set with a kinematic tree (parent of each joint; the root is its own parent) and the centre
    of its graph for graph convolutions (``center``; None: the root). Its name is the one vocabulary of layouts:
    ``--layout``, a manifest's layout hint, ``DataConfig.layout`` and a graph model's ``--graph`` all take it."""

    name: str
    joints: tuple[str, ...]
    parents: tuple[int, ...]
    center: int | None = None

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def root(self) -> int:
        """The joint that is its own parent."""
        return next(j for j, p in enumerate(self.parents) if j == p)

    @property
    def graph_center(self) -> int:
        """The joint the graph's inward edges point to (ST-GCN's spatial partition)."""
        return self.root if self.center is None else self.center

    @property
    def bones(self) -> tuple[tuple[int, int], ...]:
        """(child, parent) pairs, the root excluded."""
        return tuple((j, p) for j, p in enumerate(self.parents) if j != p)

    @property
    def ref(self) -> BodyRef | None:
        """Its reference joints for the per-sample normalisation (``BODY_REFS``), if it has them."""
        return BODY_REFS.get(self.name)

    def index(self, joint: str) -> int:
        return self.joints.index(joint)


NTU25 = Layout(
    name="NTU25",
    joints=(
        "SpineBase",
        "SpineMid",
        "Neck",
        "Head",
        "ShoulderLeft",
        "ElbowLeft",
        "WristLeft",
        "HandLeft",
        "ShoulderRight",
        "ElbowRight",
        "WristRight",
        "HandRight",
        "HipLeft",
        "KneeLeft",
        "AnkleLeft",
        "FootLeft",
        "HipRight",
        "KneeRight",
        "AnkleRight",
        "FootRight",
        "SpineShoulder",
        "HandTipLeft",
        "ThumbLeft",
        "HandTipRight",
        "ThumbRight",
    ),
    parents=(0, 0, 20, 2, 20, 4, 5, 6, 20, 8, 9, 10, 0, 12, 13, 14, 0, 16, 17, 18, 1, 7, 7, 11, 11),
    center=20,  # SpineShoulder: PYSKL's nturgb+d graph
)

BODY25 = Layout(
    name="BODY_25",
    joints=(
        "Nose",
        "Neck",
        "RShoulder",
        "RElbow",
        "RWrist",
        "LShoulder",
        "LElbow",
        "LWrist",
        "MidHip",
        "RHip",
        "RKnee",
        "RAnkle",
        "LHip",
        "LKnee",
        "LAnkle",
        "REye",
        "LEye",
        "REar",
        "LEar",
        "LBigToe",
        "LSmallToe",
        "LHeel",
        "RBigToe",
        "RSmallToe",
        "RHeel",
    ),
    parents=(1, 1, 1, 2, 3, 1, 5, 6, 1, 8, 9, 10, 8, 12, 13, 0, 0, 15, 16, 14, 19, 14, 11, 22, 11),
)

COCO18 = Layout(
    name="COCO",
    joints=(
        "Nose",
        "Neck",
        "RShoulder",
        "RElbow",
        "RWrist",
        "LShoulder",
        "LElbow",
        "LWrist",
        "RHip",
        "RKnee",
        "RAnkle",
        "LHip",
        "LKnee",
        "LAnkle",
        "REye",
        "LEye",
        "REar",
        "LEar",
    ),
    parents=(1, 1, 1, 2, 3, 1, 5, 6, 1, 8, 9, 1, 11, 12, 0, 0, 14, 15),
)

HAND21 = Layout(
    name="HAND21",
    joints=("Wrist",)
    + tuple(f"{finger}{k}" for finger in ("Thumb", "Index", "Middle", "Ring", "Pinky") for k in range(1, 5)),
    parents=(0,) + tuple(0 if k == 0 else 4 * f + k for f in range(5) for k in range(4)),
)

# Kinect v1 (20 joints) in the joint order of MSR Action3D's skeleton files.
MSR20 = Layout(
    name="MSR20",
    joints=(
        "RShoulder",
        "LShoulder",
        "Neck",
        "Spine",
        "RHip",
        "LHip",
        "HipCenter",
        "RElbow",
        "LElbow",
        "RWrist",
        "LWrist",
        "RHand",
        "LHand",
        "RKnee",
        "LKnee",
        "RAnkle",
        "LAnkle",
        "RFoot",
        "LFoot",
        "Head",
    ),
    parents=(2, 2, 3, 6, 6, 6, 6, 0, 1, 7, 8, 9, 10, 4, 5, 13, 14, 15, 16, 2),
    center=2,  # Neck (ShoulderCenter)
)

# The online recogniser's 50 points (assemble_openpose): BODY_25 / COCO keypoints 0-7, left hand, right hand.
OPENPOSE50 = Layout(
    name="OPENPOSE50",
    joints=BODY25.joints[:8] + tuple(f"{side}Hand{j}" for side in "LR" for j in HAND21.joints),
    parents=BODY25.parents[:8]
    + tuple(
        (7 if side == "L" else 4) if p == j else p + off
        for side, off in (("L", 8), ("R", 29))
        for j, p in enumerate(HAND21.parents)
    ),
)

LAYOUTS = {layout.name: layout for layout in (NTU25, BODY25, COCO18, HAND21, MSR20, OPENPOSE50)}
# the graph names of run.json files written before layouts had one vocabulary (ST-GCN++'s ``graph``):
# read, never written
FORMER_NAMES = {
    "ntu25": "NTU25",
    "kinect20": "MSR20",
    "body25": "BODY_25",
    "coco18": "COCO",
    "openpose50": "OPENPOSE50",
}


class LayoutError(UserError):
    """A layout name that jaxgest does not know."""


def by_name(name: str) -> Layout:
    """The layout called ``name`` (a name of ``LAYOUTS``; a former graph name of an older run.json is read too)."""
    layout = LAYOUTS.get(FORMER_NAMES.get(name, name))
    if layout is None:
        raise LayoutError(f"unknown layout {name!r}; known: {', '.join(LAYOUTS)}")
    return layout


def graph_name(value: str) -> str:
    """A graph model's ``--graph``: ``auto``, or a layout's name (a former graph name is read as its layout)."""
    if value == "auto":
        return value
    try:
        return by_name(value).name
    except LayoutError as e:
        import argparse

        raise argparse.ArgumentTypeError(str(e)) from None


def point_shape(stream: str, frame_shape) -> tuple[int, int, int] | None:
    """(M, J, D) of a stream's frames as the pipeline feeds them (F = M*J*D), from its per-frame shape in the
    manifest; None for a stream that is not points. ``openpose`` feeds the 100-value vector: (1, 50, 2)."""
    if stream == "openpose":
        return (1, NUM_ONLINE_KEYPOINTS, 2)
    shape = tuple(int(v) for v in frame_shape)
    if len(shape) == 2 and shape[-1] in (2, 3):
        return (1, *shape)
    if len(shape) == 3 and shape[-1] in (2, 3):
        return shape
    return None


def infer_layout(stream: str, num_joints: int) -> Layout | None:
    """The layout a stream of ``num_joints`` joints holds as jaxgest's converters write it, when nothing names it:
    ``openpose`` the 50 online points; a ``body`` stream (OpenPose arrays) BODY_25 or COCO-18; other streams
    25 joints NTU-25 (Kinect v2, the synthetic set), 20 Kinect v1 (MSR Action3D), 18 COCO, 21 a hand."""
    if stream == "openpose":
        return OPENPOSE50
    if stream == "body":
        return {25: BODY25, 18: COCO18}.get(num_joints)
    return {25: NTU25, 20: MSR20, 18: COCO18, 50: OPENPOSE50, 21: HAND21}.get(num_joints)


# Keypoints 0-7 (nose, neck, shoulders, elbows, wrists) are the same in BODY_25 and COCO-18:
# the thesis's online features use them plus both 21-point hands.
UPPER_BODY = tuple(range(8))
NUM_UPPER_BODY = len(UPPER_BODY)
NUM_ONLINE_KEYPOINTS = NUM_UPPER_BODY + 2 * HAND21.num_joints  # 50 keypoints -> 100 (x, y) values


def flatten_frames(x_T: np.ndarray) -> np.ndarray:
    """(T, ...) -> (T, F): a stream of any per-frame shape as a feature vector per frame."""
    return x_T.reshape(x_T.shape[0], -1)


# --------------------------------------------------------------------------- online OpenPose features
#
# The thesis's online recogniser reads, per frame, OpenPose keypoints 0-7 (nose, neck,
# shoulders, elbows, wrists; identical in BODY_25 and COCO-18) plus both 21-point hands:
# the (T, 50, 3) ``openpose`` stream (x, y, confidence in pixels; undetected = (0, 0, 0)).
# ``openpose_features`` turns it into 100 normalised (x, y) values per frame, see
# docs/OPENPOSE.md. Everything here is per frame, so one frame (T=1) gives the same
# values inside a long sequence and in the streaming recogniser.

NECK = 1
R_SHOULDER = 2
L_SHOULDER = 5
NUM_ONLINE_FEATURES = 2 * NUM_ONLINE_KEYPOINTS  # 100 (x, y); 150 with the 50 confidences


def assemble_openpose(body_TJ3: np.ndarray, left_hand_T21_3: np.ndarray, right_hand_T21_3: np.ndarray) -> np.ndarray:
    """(T, 50, 3) ``openpose`` stream: body keypoints 0-7, then the left hand, then the right hand."""
    body_TJ3, left_T21_3, right_T21_3 = (
        np.asarray(a, np.float32) for a in (body_TJ3, left_hand_T21_3, right_hand_T21_3)
    )
    if body_TJ3.ndim != 3 or body_TJ3.shape[1] < NUM_UPPER_BODY or body_TJ3.shape[2] != 3:
        raise UserError(f"body must be (T, J>=8, 3), got {body_TJ3.shape}")
    for name, hand in (("left_hand", left_T21_3), ("right_hand", right_T21_3)):
        if hand.shape != (body_TJ3.shape[0], HAND21.num_joints, 3):
            raise UserError(f"{name} must be (T={body_TJ3.shape[0]}, 21, 3), got {hand.shape}")
    return np.concatenate([body_TJ3[:, :NUM_UPPER_BODY], left_T21_3, right_T21_3], axis=1)


def openpose_reference(
    kp_T50_3: np.ndarray, *, min_confidence: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-frame centre (T, 2), scale (T,) and validity (T,) of the normalisation (see openpose_features)."""
    xy_T50_2 = kp_T50_3[..., :2]
    det_T50 = kp_T50_3[..., 2] > min_confidence
    neck, rs, ls = det_T50[:, NECK], det_T50[:, R_SHOULDER], det_T50[:, L_SHOULDER]
    p_neck, p_rs, p_ls = xy_T50_2[:, NECK], xy_T50_2[:, R_SHOULDER], xy_T50_2[:, L_SHOULDER]
    both = rs & ls
    # the neck is the centre; without it the shoulder midpoint (the neck's position in BODY_25)
    centre_T2 = np.where(neck[:, None], p_neck, np.where(both[:, None], 0.5 * (p_rs + p_ls), 0.0))
    has_centre = neck | both
    # shoulder width; with one shoulder missing, twice the neck-shoulder distance
    width = np.select(
        [both, neck & rs, neck & ls],
        [
            np.linalg.norm(p_rs - p_ls, axis=-1),
            2 * np.linalg.norm(p_neck - p_rs, axis=-1),
            2 * np.linalg.norm(p_neck - p_ls, axis=-1),
        ],
        0.0,
    )
    valid_T = has_centre & (width > 1e-6)
    scale_T = np.where(valid_T, width, 1.0)
    return centre_T2.astype(np.float32), scale_T.astype(np.float32), valid_T


def openpose_features(kp_T50_3: np.ndarray, *, confidence: bool = False, min_confidence: float = 0.0) -> np.ndarray:
    """(T, 50, 3) keypoints in pixels -> (T, 100) normalised (x, y) per frame, (T, 150) with the confidences.

    Per frame: centre on the neck (shoulder midpoint if the neck is undetected), divide by
    the shoulder width (twice the neck-shoulder distance if one shoulder is undetected).
    A keypoint with confidence <= ``min_confidence`` is undetected: its (x, y) are exactly 0
    and its confidence output is 0. A frame without a reference (no neck and not both
    shoulders, or zero width) is all zeros, confidences included. Values are interleaved
    (x0, y0, x1, y1, ...); the confidences follow in keypoint order. A single frame
    (50, 3) gives (100,) / (150,).
    """
    kp = np.asarray(kp_T50_3, dtype=np.float32)
    if kp.ndim == 2:
        return openpose_features(kp[None], confidence=confidence, min_confidence=min_confidence)[0]
    if kp.ndim != 3 or kp.shape[1:] != (NUM_ONLINE_KEYPOINTS, 3):
        raise UserError(f"openpose keypoints must be (T, {NUM_ONLINE_KEYPOINTS}, 3), got {kp.shape}")
    centre_T2, scale_T, valid_T = openpose_reference(kp, min_confidence=min_confidence)
    keep_T50 = (kp[..., 2] > min_confidence) & valid_T[:, None]
    xy_T50_2 = (kp[..., :2] - centre_T2[:, None, :]) / scale_T[:, None, None]
    xy_T50_2 = np.where(keep_T50[..., None], xy_T50_2, np.float32(0))
    feats_TF = xy_T50_2.reshape(kp.shape[0], NUM_ONLINE_FEATURES)
    if confidence:
        conf_T50 = np.where(keep_T50, kp[..., 2], np.float32(0))
        feats_TF = np.concatenate([feats_TF, conf_T50], axis=1)
    return feats_TF.astype(np.float32, copy=False)


def interpolate_missing(frames_T: np.ndarray, *values_T: np.ndarray, keypoints: bool = False) -> tuple[np.ndarray, ...]:
    """Put (T, ...) arrays sampled at increasing frame numbers onto the uniform grid first..last
    by linear interpolation.

    Returns ``(grid_T', *values_T')``; existing frames are copied exactly. With
    ``keypoints=True`` each array's last axis is (x, y, confidence) and an interpolated
    point whose neighbour on either side is undetected (confidence 0) stays (0, 0, 0),
    so no keypoint is dragged towards the image origin.
    """
    frames = np.asarray(frames_T)
    if frames.ndim != 1 or frames.size == 0 or not np.issubdtype(frames.dtype, np.integer):
        raise UserError(f"frames must be a non-empty 1-D integer array, got {frames.dtype} {frames.shape}")
    if np.any(np.diff(frames) <= 0):
        raise UserError("frames must be strictly increasing")
    for k, v in enumerate(values_T):
        if np.shape(v)[:1] != frames.shape:
            raise UserError(f"values[{k}] has shape {np.shape(v)}, expected first dim {frames.size}")
        if keypoints and np.shape(v)[-1] != 3:
            raise UserError(f"values[{k}] has shape {np.shape(v)}; keypoints=True needs a last axis (x, y, confidence)")
    grid = np.arange(frames[0], frames[-1] + 1, dtype=frames.dtype)
    if grid.size == frames.size:
        return (grid, *(np.array(v) for v in values_T))
    i = np.clip(np.searchsorted(frames, grid, side="right") - 1, 0, frames.size - 2)
    w = (grid - frames[i]) / (frames[i + 1] - frames[i])
    exact = np.isin(grid, frames)
    out = [grid]
    for v in values_T:
        v = np.asarray(v)
        dtype = v.dtype if np.issubdtype(v.dtype, np.floating) else np.float64
        wb = w.reshape(-1, *([1] * (v.ndim - 1))).astype(dtype)
        v0, v1 = v[i].astype(dtype), v[i + 1].astype(dtype)
        res = (1 - wb) * v0 + wb * v1  # exact at w = 0 and w = 1
        if keypoints:
            keep = exact.reshape(-1, *([1] * (v.ndim - 2))) | ((v0[..., 2] > 0) & (v1[..., 2] > 0))
            res = np.where(keep[..., None], res, 0).astype(dtype)
        out.append(res)
    return tuple(out)


# --------------------------------------------------------------------------- view alignment of 3D skeletons
#
# The usual NTU preprocessing (e.g. Shahroudy et al. 2016; the pre_normalization step of the
# 2s-AGCN / CTR-GCN line): express every body of a sample in one body-centred frame, so that
# the camera's position no longer matters. We take the frame from the first body over its
# valid frames (robust to Kinect noise in any one frame): origin at its mean SpineMid, y along
# SpineBase -> SpineShoulder ("up"), x along ShoulderRight -> ShoulderLeft made orthogonal to
# y, z = x cross y. One rotation per sample (not per frame), so the sample's own motion,
# turning included, is kept. Only possible in 3D: a 2D projection cannot be rotated back.


class AlignmentError(UserError):
    """A stream that is not (T, M, J, 3) over a layout with the joints the alignment needs."""


def alignable(shape: tuple[int | None, ...] | list[int | None], layout: Layout = NTU25) -> bool:
    """Whether a stream of this shape (a manifest's [None, M, J, 3]) holds ``layout``'s 3D joints,
    so it can be aligned."""
    return tuple(shape[-2:]) == (layout.num_joints, 3)


def view_frame(x_TMJ3: np.ndarray, layout: Layout = NTU25) -> tuple[np.ndarray, np.ndarray] | None:
    """(origin (3,), rotation (3, 3) with columns x, y, z) of the sample's body frame, or None if undefined."""
    up0, up1 = layout.index("SpineBase"), layout.index("SpineShoulder")
    right, left, centre = layout.index("ShoulderRight"), layout.index("ShoulderLeft"), layout.index("SpineMid")
    body_TJ3 = np.asarray(x_TMJ3[:, 0], np.float64)
    valid_T = np.all(np.any(body_TJ3[:, [up0, up1, right, left, centre]] != 0, axis=-1), axis=-1)
    if not valid_T.any():
        return None
    b = body_TJ3[valid_T]
    rot = body_axes(up=(b[:, up1] - b[:, up0]).mean(0), side=(b[:, left] - b[:, right]).mean(0))
    return None if rot is None else (b[:, centre].mean(0), rot)


def body_axes(up: np.ndarray, side: np.ndarray) -> np.ndarray | None:
    """(3, 3) rotation with columns x (side, made orthogonal to up), y (up), z = x cross y; None if degenerate."""
    if np.linalg.norm(up) < 1e-8:
        return None
    y = up / np.linalg.norm(up)
    side = side - (side @ y) * y
    if np.linalg.norm(side) < 1e-8:
        return None
    x = side / np.linalg.norm(side)
    return np.stack([x, y, np.cross(x, y)], axis=1)


def align_view(x_TMJ3: np.ndarray, layout: Layout = NTU25) -> np.ndarray:
    """3D joints of every body in the sample's body-centred frame (see above); float32, same shape.

    Missing joints ((0, 0, 0): absent bodies, frames, or untracked points) stay exactly zero; the
    frame comes from the first body's frames that have all five joints it needs; a sample where
    it is undefined (no such frame, or degenerate shoulders/spine) is returned unchanged.
    """
    x = np.asarray(x_TMJ3)
    if x.ndim != 4 or x.shape[-1] != 3 or x.shape[2] != layout.num_joints:
        raise AlignmentError(
            f"view alignment needs (T, M, {layout.num_joints}, 3) {layout.name} joints, got shape {x.shape}"
        )
    frame = view_frame(x, layout)
    if frame is None:
        return x.astype(np.float32)
    origin, rot = frame
    present_TMJ1 = np.any(x != 0, axis=-1, keepdims=True)
    out = (x.astype(np.float64) - origin) @ rot
    return np.where(present_TMJ1, out, 0.0).astype(np.float32)


def view_aligned_features(x_TMJ3: np.ndarray) -> np.ndarray:
    """(T, M, 25, 3) NTU-25 joints -> (T, F) features in the body-centred frame."""
    return flatten_frames(align_view(x_TMJ3))


# --------------------------------------------------------------------------- per-sample spatial normalisation
#
# Every layout's sample is put into a common position (PYSKL's PreNormalize3D, generalised): centred
# on a root joint (its mean over the sample, or per frame), optionally rotated into a body frame
# (3D: "up" bone -> y, "side" bone -> x made orthogonal; 2D: the side bone -> x, in-plane) and scaled
# by the mean length of a reference bone. All references come from the first body. Absent points
# stay exactly zero: in 2D each (0, 0) point is undetected (OpenPose); in 3D a body's frame is absent
# when all its joints are zero (Kinect), so a joint that sits exactly at the origin still counts.


class NormalizationError(UserError):
    """A spatial normalisation that does not fit the stream (unknown layout, joint out of range,
    3D-only option on 2D)."""


@dataclasses.dataclass(frozen=True)
class BodyRef:
    """Joint indices of a layout's references: the root (None: the mean of the body's points), and (from, to)
    bones for up, side and scale."""

    root: int | None
    up: tuple[int, int] | None = None
    side: tuple[int, int] | None = None
    scale: tuple[int, int] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON values (bones as [from, to] lists), for a run record or an export's sidecar."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(self).items()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> BodyRef:
        """The inverse of ``to_dict``; a joint index must be an integer, a bone two of them."""

        def joint(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool) and v >= 0

        if not isinstance(d, dict) or set(d) - {"root", "up", "side", "scale"}:
            raise NormalizationError(f"a body reference holds root, up, side, scale; got {d!r}")
        out = {}
        for k, v in d.items():
            if v is not None and not (
                joint(v) if k == "root" else isinstance(v, (list, tuple)) and len(v) == 2 and all(joint(j) for j in v)
            ):
                raise NormalizationError(
                    f"body reference {k!r}: expected {'a joint index' if k == 'root' else '[from, to] joint indices'}"
                    f" or null, got {v!r}"
                )
            out[k] = tuple(v) if isinstance(v, (list, tuple)) else v
        return BodyRef(**{"root": None, **out})


BODY_REFS = {
    "NTU25": BodyRef(root=1, up=(0, 20), side=(8, 4), scale=(0, 20)),  # SpineMid; spine; right -> left shoulder
    "MSR20": BodyRef(root=6, up=(6, 2), side=(0, 1), scale=(6, 2)),  # HipCenter; hip -> neck; shoulders
    "BODY_25": BodyRef(root=1, up=(8, 1), side=(2, 5), scale=(2, 5)),  # Neck; MidHip -> Neck; shoulder width
    "COCO": BodyRef(root=1, side=(2, 5), scale=(2, 5)),
    "OPENPOSE50": BodyRef(root=1, side=(2, 5), scale=(2, 5)),
    "HAND21": BodyRef(root=0, scale=(0, 9)),  # wrist; wrist -> middle finger base
}


def present(x_TMJD: np.ndarray) -> np.ndarray:
    """(T, M, J) whether each point is there (see the section comment: per point in 2D, per body frame in 3D)."""
    point = np.any(x_TMJD != 0, axis=-1)
    if x_TMJD.shape[-1] == 3:
        return np.broadcast_to(point.any(-1, keepdims=True), point.shape)
    return point


def _mean_bone(b_TJD: np.ndarray, ok_TJ: np.ndarray, bone: tuple[int, int]) -> np.ndarray | None:
    """Mean (to - from) vector over the frames where both ends are there; None if never."""
    a, c = bone
    both = ok_TJ[:, a] & ok_TJ[:, c]
    return (b_TJD[both, c] - b_TJD[both, a]).mean(0) if both.any() else None


def _rotation(b_TJD: np.ndarray, ok_TJ: np.ndarray, ref: BodyRef) -> np.ndarray | None:
    """(D, D) rotation whose columns are the body frame's axes (3D: x side, y up, z = x cross y; 2D: x side)."""
    side = _mean_bone(b_TJD, ok_TJ, ref.side) if ref.side else None
    if b_TJD.shape[-1] == 2:
        if side is None or np.linalg.norm(side) < 1e-8:
            return None
        x = side / np.linalg.norm(side)
        return np.stack([x, np.array([-x[1], x[0]])], axis=1)
    up = _mean_bone(b_TJD, ok_TJ, ref.up) if ref.up else None
    return None if up is None or side is None else body_axes(up, side)


def normalize_body(
    x_TMJD: np.ndarray, ref: BodyRef, *, center: str = "sample", rotate: bool = False, scale: bool = False
) -> np.ndarray:
    """One sample's points centred on the root (``center``: 'sample' its mean, 'frame' per frame, 'none'),
    optionally rotated into the body frame and divided by the reference bone's mean length; float32."""
    x = np.asarray(x_TMJD, np.float64)
    if x.ndim != 4 or x.shape[-1] not in (2, 3):
        raise NormalizationError(f"spatial normalisation needs (T, M, J, 2 or 3) points, got shape {x.shape}")
    used = [j for j in [ref.root] if j is not None] + [
        j for bone in (ref.up, ref.side, ref.scale) if bone for j in bone
    ]
    if used and max(used) >= x.shape[2]:
        raise NormalizationError(f"reference joints {used} outside the stream's {x.shape[2]} joints")
    ok_TMJ = present(x)
    b_TJD, ok_TJ = x[:, 0], ok_TMJ[:, 0]
    # the mean body position: of the first body's points there, per frame
    n_T = ok_TJ.sum(1)
    mean_TD, mean_ok = (b_TJD * ok_TJ[..., None]).sum(1) / np.maximum(n_T, 1)[:, None], n_T > 0
    if ref.root is None:
        root_TD, root_ok = mean_TD, mean_ok
    else:  # the root where it was seen; the mean body position where not (an undetected neck, say)
        root_TD, root_ok = b_TJD[:, ref.root], ok_TJ[:, ref.root]
        if center == "frame" or not root_ok.any():
            root_TD = np.where(root_ok[:, None], root_TD, mean_TD)
            root_ok = root_ok | mean_ok
    if center == "sample" and root_ok.any():
        x = x - root_TD[root_ok].mean(0)
    elif center == "frame":
        x = x - np.where(root_ok[:, None], root_TD, 0.0)[:, None, None, :]
    elif center not in ("sample", "frame", "none"):
        raise NormalizationError(f"unknown centring {center!r} (sample, frame, none)")
    b_TJD = x[:, 0]
    if rotate:
        rot = _rotation(b_TJD, ok_TJ, ref)
        x = x @ rot if rot is not None else x
    if scale and ref.scale:
        bone = _mean_bone(b_TJD, ok_TJ, ref.scale)
        length = np.linalg.norm(bone) if bone is not None else 0.0
        x = x / length if length > 1e-8 else x
    return np.where(ok_TMJ[..., None], x, 0.0).astype(np.float32)


def mirror_map(layout: Layout) -> tuple[int, ...]:
    """The left-right joint swap of a layout (an involution): joint j's mirror image by its name."""
    import re

    def swap(name: str) -> str:
        other = {"Left": "Right", "Right": "Left", "L": "R", "R": "L"}
        if "Left" in name or "Right" in name:
            return re.sub(r"Left|Right", lambda m: other[m.group(0)], name)
        return re.sub(r"^[LR](?=[A-Z])", lambda m: other[m.group(0)], name)

    index = {n: i for i, n in enumerate(layout.joints)}
    return tuple(index.get(swap(n), i) for i, n in enumerate(layout.joints))
