"""The live loop: keypoint frames -> recogniser -> command filter -> (optional) drone pilot, JAX-free.

    frames = live.video_frames("clip.mp4", holistic.Estimator())     # or any iterator of LiveFrame
    summary = live.run(rec, frames, commands.CommandFilter(rec.classes), pilot=pilot)

``rec`` is any ``jaxgest.serving.recogniser.Recogniser`` (``serving.load_recogniser``: the LSTM in JAX or
onnxruntime, or a ``WindowRecogniser``): one protocol, ``init_state`` / ``features`` / ``step`` / ``classes``.
One JSON line per frame goes to ``emit``: {"frame", "label", "probability", "command", "people", "gap", "step_ms"} plus
"pose_ms" for video; the pilot's records ({"drone": ...}) interleave; the summary comes last.
The pilot lands at the end of the stream, on Ctrl-C, on the land key ("l"; "q" ends the run) and on
any exception, which then propagates.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any

import numpy as np

from jaxgest.errors import UserError
from jaxgest.serving import recogniser as protocol
from jaxgest.serving.command_filter import CommandFilter, latency_summary
from jaxgest.skeleton import layouts as skeleton


@dataclasses.dataclass
class LiveFrame:
    """One frame of a live source: its (50, 3) ``openpose`` keypoints (None: unreadable, with ``error``)."""

    number: int
    keypoints: np.ndarray | None
    people: int
    read_ms: float = 0.0  # reading (and pose estimation) of this frame
    pose_ms: float | None = None  # the pose estimator's share of read_ms (video sources)
    error: str | None = None
    image: np.ndarray | None = None  # the video frame, for the overlay
    pose: Any = None  # the estimator's Keypoints, for the overlay and the body / hand counts


class WindowRecogniser(protocol.Recogniser):
    """A window model (Res-TCN, ST-GCN++: a ``recogniser.Classifier``, JAX or onnxruntime) as a live recogniser: its
    probabilities over the last ``window`` raw frames, recomputed every ``stride`` frames (held in between).

    The LSTM's protocol (``recogniser.Recogniser``), whose input is the raw frame itself (``num_features`` None: the
    window's features are computed over the window); a window is one recording, normalised as the model's
    training samples were (a partial window while the stream is younger)."""

    num_features = None

    def __init__(self, classifier: Any, window: int, stride: int = 5):
        if window < 1 or stride < 1:
            raise UserError(f"--window and --stride must be >= 1, got {window}, {stride}")
        self.classifier, self.window, self.stride = classifier, window, stride
        self.classes, self.stream = classifier.classes, classifier.stream

    def init_state(self) -> dict[str, Any]:
        return {
            "frames": collections.deque(maxlen=self.window),
            "count": 0,
            "probs": np.full(len(self.classes), 1.0 / len(self.classes), np.float32),
        }

    def frame_features(self, frame: np.ndarray) -> np.ndarray:
        """The raw frame, checked against the model's stream shape by a one-frame recording (one clear error)."""
        frame = np.asarray(frame, np.float32)
        self.classifier.features(frame[None])
        return frame

    def step(self, state: dict[str, Any], frame: np.ndarray) -> tuple[dict[str, Any], np.ndarray]:
        state["frames"].append(frame)
        state["count"] += 1
        if state["count"] == 1 or state["count"] % self.stride == 0:
            state["probs"] = np.asarray(self.classifier.probabilities([np.stack(state["frames"])])[0], np.float32)
        return state, state["probs"]

    def warm_up(self) -> None:
        if self.stream == "openpose":  # compile / load the graph before the first real frame
            self.classifier.probabilities([np.zeros((self.window, skeleton.NUM_ONLINE_KEYPOINTS, 3), np.float32)])


def no_person() -> np.ndarray:
    return np.zeros((skeleton.NUM_ONLINE_KEYPOINTS, 3), np.float32)


def video_frames(
    spec: str | int,
    estimator: Any,
    *,
    max_frames: int | None = None,
    keep_image: bool = False,
    source: Iterable[Any] | None = None,
) -> Iterator[LiveFrame]:
    """LiveFrames of a video file, folder, camera index or URL (``jaxgest.pose.sources``) through a pose estimator."""
    from jaxgest.pose import sources

    it = iter(source if source is not None else sources.open_source(spec, max_frames=max_frames))
    k = 0
    while True:
        t0 = time.perf_counter()
        vf = next(it, None)
        if vf is None:
            return
        kp = estimator.estimate(vf.image)
        yield LiveFrame(
            k,
            kp.openpose(),
            int(kp.has_body),
            1e3 * (time.perf_counter() - t0),
            kp.pose_ms,
            image=vf.image if keep_image else None,
            pose=kp,
        )
        k += 1


def print_json(line: dict[str, Any]) -> None:
    print(json.dumps(line), flush=True)


def run(
    rec: protocol.Recogniser,
    frames: Iterable[LiveFrame],
    filt: CommandFilter,
    *,
    pilot: Any = None,
    quiet: bool = False,
    fps: float | None = None,
    emit: Callable[[dict[str, Any]], None] = print_json,
    keys: Callable[[LiveFrame, dict[str, Any]], str] | None = None,
) -> dict[str, Any]:
    """Run the recogniser over ``frames``; ``keys(frame, line)`` (an overlay, a terminal) returns the keys pressed."""
    state = rec.init_state()
    step_s, frame_s, pose_ms, fired = [], [], [], []
    counts = {"frames": 0, "missing": 0, "late": 0, "no_person": 0, "unreadable": 0, "body": 0, "both_hands": 0}
    first = last = None
    t_start, stop = time.perf_counter(), "end of stream"
    try:
        for k, fr in enumerate(frames):
            if fps:
                time.sleep(max(0.0, t_start + k / fps - time.perf_counter()))
            t0 = time.perf_counter()
            late = last is not None and fr.number < last  # a frame written after a later one (--follow)
            gap = 0 if last is None or late else fr.number - last - 1
            counts["missing"] += gap - (late and fr.number > first)  # a late frame was counted missing
            counts["late"] += late
            if last is None:
                first = fr.number
            last = fr.number if last is None else max(last, fr.number)
            x_F, error = None, fr.error
            if fr.keypoints is not None:
                try:
                    x_F = rec.features(fr.keypoints)  # refuses non-finite features: the state stays finite
                except UserError as e:
                    error = str(e)
            if x_F is None:  # a broken frame is a missing frame, never a crash
                counts["unreadable"] += 1
                emit({"frame": fr.number, "error": error, "gap": gap, **({"late": True} if late else {})})
                continue
            counts["no_person"] += fr.people == 0
            if fr.pose is not None:
                counts["body"] += fr.pose.has_body
                counts["both_hands"] += all(fr.pose.has_hands)
            t1 = time.perf_counter()
            state, probs = rec.step(state, x_F)
            probs = np.asarray(probs)
            t2 = time.perf_counter()
            command = filt.update(probs)
            if pilot is not None:
                pilot.frame(fr.number, person_seen=fr.people > 0, command=command)
            step_s.append(t2 - t1)
            frame_s.append(time.perf_counter() - t0 + fr.read_ms / 1e3)
            if fr.pose_ms is not None:
                pose_ms.append(fr.pose_ms / 1e3)
            counts["frames"] += 1
            top = int(probs.argmax())
            if command:
                fired.append({"frame": fr.number, "command": command})
            line = {
                "frame": fr.number,
                "label": rec.classes[top],
                "probability": round(float(probs[top]), 5),
                "command": command or "none",
                "people": fr.people,
                "gap": gap,
                "step_ms": round(1e3 * (t2 - t1), 4),
            }
            if late:
                line["late"] = True
            if fr.pose_ms is not None:
                line["pose_ms"] = round(fr.pose_ms, 2)
            if not quiet or command:
                emit(line)
            pressed = keys(fr, line) if keys is not None else ""
            if "l" in pressed and pilot is not None:
                pilot.land("land key", fr.number)
            if "q" in pressed:
                stop = "quit key"
                break
    except KeyboardInterrupt:
        stop = "Ctrl-C"
    except BaseException as e:
        if pilot is not None:
            pilot.land(f"error: {type(e).__name__}: {e}")
        raise
    if pilot is not None:
        pilot.land(stop)
    summary = {
        **counts,
        "stopped": stop,
        "commands": fired,
        "step": latency_summary(step_s),
        "per_frame": latency_summary(frame_s),
    }
    if pose_ms:
        summary["pose"] = latency_summary(pose_ms)
    if pilot is not None:
        summary["drone"] = {
            "sent": sum(r["sent"] for r in pilot.records),
            "refused": sum(not r["sent"] for r in pilot.records),
        }
    emit({"summary": summary})
    return summary
