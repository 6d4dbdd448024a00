"""Joint layouts (NTU-25, OpenPose BODY_25 / COCO-18, hand-21), bones and per-frame features.

numpy only: used by data_prep (offline, JAX-free), by the synthetic generator and by
the online recogniser's host-side feature code.
"""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True)
class Layout:
    """A named joint set with a kinematic tree (parent of each joint; the root is its own parent)."""

    name: str
    joints: tuple[str, ...]
    parents: tuple[int, ...]

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def bones(self) -> tuple[tuple[int, int], ...]:
        """(child, parent) pairs, the root excluded."""
        return tuple((j, p) for j, p in enumerate(self.parents) if j != p)

    def index(self, joint: str) -> int:
        return self.joints.index(joint)


NTU25 = Layout(
    name="NTU25",
    joints=(
        "SpineBase", "SpineMid", "Neck", "Head",
        "ShoulderLeft", "ElbowLeft", "WristLeft", "HandLeft",
        "ShoulderRight", "ElbowRight", "WristRight", "HandRight",
        "HipLeft", "KneeLeft", "AnkleLeft", "FootLeft",
        "HipRight", "KneeRight", "AnkleRight", "FootRight",
        "SpineShoulder", "HandTipLeft", "ThumbLeft", "HandTipRight", "ThumbRight",
    ),
    parents=(0, 0, 20, 2, 20, 4, 5, 6, 20, 8, 9, 10, 0, 12, 13, 14, 0, 16, 17, 18, 1, 7, 7, 11, 11),
)

BODY25 = Layout(
    name="BODY_25",
    joints=(
        "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
        "MidHip", "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle",
        "REye", "LEye", "REar", "LEar",
        "LBigToe", "LSmallToe", "LHeel", "RBigToe", "RSmallToe", "RHeel",
    ),
    parents=(1, 1, 1, 2, 3, 1, 5, 6, 1, 8, 9, 10, 8, 12, 13, 0, 0, 15, 16, 14, 19, 14, 11, 22, 11),
)

COCO18 = Layout(
    name="COCO",
    joints=(
        "Nose", "Neck", "RShoulder", "RElbow", "RWrist", "LShoulder", "LElbow", "LWrist",
        "RHip", "RKnee", "RAnkle", "LHip", "LKnee", "LAnkle", "REye", "LEye", "REar", "LEar",
    ),
    parents=(1, 1, 1, 2, 3, 1, 5, 6, 1, 8, 9, 1, 11, 12, 0, 0, 14, 15),
)

HAND21 = Layout(
    name="HAND21",
    joints=("Wrist",) + tuple(
        f"{finger}{k}" for finger in ("Thumb", "Index", "Middle", "Ring", "Pinky") for k in range(1, 5)
    ),
    parents=(0,) + tuple(0 if k == 0 else 4 * f + k for f in range(5) for k in range(4)),
)

LAYOUTS = {layout.name: layout for layout in (NTU25, BODY25, COCO18, HAND21)}

# Keypoints 0-7 (nose, neck, shoulders, elbows, wrists) are the same in BODY_25 and COCO-18:
# the thesis's online features use them plus both 21-point hands.
UPPER_BODY = tuple(range(8))
NUM_UPPER_BODY = len(UPPER_BODY)
NUM_ONLINE_KEYPOINTS = NUM_UPPER_BODY + 2 * HAND21.num_joints  # 50 keypoints -> 100 (x, y) values


def flatten_frames(x_T: np.ndarray) -> np.ndarray:
    """(T, ...) -> (T, F): a stream of any per-frame shape as a feature vector per frame."""
    return x_T.reshape(x_T.shape[0], -1)
