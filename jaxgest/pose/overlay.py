"""The on-screen overlay of the live loop: skeleton, class, probability and command over the video frame (OpenCV).

view = overlay.Overlay()               # a window where a display exists (``overlay.has_display()``)
keys = view.show(frame, line)          # draws, shows, returns the keys pressed ("l" land, "q" quit)
"""

from __future__ import annotations

import os
import sys

import numpy as np

from jaxgest.pose.extra import require
from jaxgest.skeleton import layouts as skeleton

_HAND_BONES = skeleton.HAND21.bones


def has_display() -> bool:
    """A window can open: X11 / Wayland on Linux; assumed on macOS and Windows."""
    return sys.platform in ("darwin", "win32") or bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def draw(image: np.ndarray, pose, text: str, command: str | None = None) -> np.ndarray:
    """A copy of the BGR ``image`` with the keypoints (``holistic.Keypoints``), ``text`` and ``command`` drawn."""
    cv2 = require("cv2", "video", "the overlay")
    out = image.copy()
    if pose is not None:
        for points, bones, colour in (
            (pose.body, skeleton.BODY25.bones if len(pose.body) == 25 else skeleton.COCO18.bones, (0, 220, 255)),
            (pose.left_hand, _HAND_BONES, (255, 160, 0)),
            (pose.right_hand, _HAND_BONES, (80, 255, 80)),
        ):
            for a, b in bones:
                if points[a, 2] > 0 and points[b, 2] > 0:
                    cv2.line(out, tuple(int(v) for v in points[a, :2]), tuple(int(v) for v in points[b, :2]), colour, 2)
            for x, y, c in points:
                if c > 0:
                    cv2.circle(out, (int(x), int(y)), 3, colour, -1)
    cv2.putText(out, text, (16, 36), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255), 2, cv2.LINE_AA)
    if command:
        cv2.putText(out, f"command: {command}", (16, 76), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (0, 0, 255), 2, cv2.LINE_AA)
    return out


class Overlay:
    """A window showing each frame; ``show`` returns the keys pressed since the last frame."""

    def __init__(self, title: str = "jaxgest"):
        self._cv2 = require("cv2", "video", "the overlay")
        self.title, self._last_command = title, None

    def show(self, frame, line: dict) -> str:
        if frame.image is None:
            return ""
        if line.get("command", "none") != "none":
            self._last_command = line["command"]
        text = f"{line.get('label', '')} {line.get('probability', 0):.2f}"
        self._cv2.imshow(self.title, draw(frame.image, frame.pose, text, self._last_command))
        key = self._cv2.waitKey(1) & 0xFF
        return chr(key) if key != 0xFF else ""

    def close(self) -> None:
        self._cv2.destroyAllWindows()
