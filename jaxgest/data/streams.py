"""Continuous streams: isolated clips joined by rest and transition frames, every frame labelled (numpy only).

A person gives one signal after another. An LSTM trained on isolated clips never saw a change-over:
its state still says the last gesture when the next begins. Training on streams fixes that:

    x_T50_3, labels_T, segments = streams.join(clips, clip_labels, idle=K, rng=rng)
    -> frames of clip 1, a transition (clip 1's last pose -> clip 2's first), clip 2, ...; labels per frame:
       the clip's class where it moves (``active_span``), ``idle`` (a new class, learned) elsewhere

``frame_label_stream`` stores the labels as a one-hot (T, K + 1) stream ``frame_label`` beside
``openpose`` (a per-frame stream of the shard format: a standardised one-hot keeps its argmax), which the
LSTM's loss reads instead of the sequence label (``jaxgest.models.lstm.task``). ``command_metrics``
scores a command stream against the segments: precision, recall and latency (frames from a gesture's
first active frame to its command). ``python -m data_prep.streams`` writes such a dataset (docs/ONLINE.md).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from jaxgest.skeleton import layouts as skeleton

FRAME_LABELS = "frame_label"  # the per-frame one-hot label stream
IDLE = "Idle"  # the class of rest and transition frames
_ARMS = (2, 3, 4, 5, 6, 7)  # shoulders, elbows, wrists of the online keypoints


@dataclasses.dataclass(frozen=True)
class Segment:
    """One gesture of a stream: its class and its active frames [start, end] (inclusive)."""

    label: int
    start: int
    end: int


def active_span(kp_T50_3: np.ndarray, *, threshold: float = 0.25) -> tuple[int, int]:
    """[first, last] frame where the arms are away from the clip's opening (and closing) rest pose.

    Distance: mean over the arm keypoints detected in both frames, in shoulder widths of the frame.
    A clip whose arms never leave the rest pose is active throughout.
    """
    kp = np.asarray(kp_T50_3, np.float32)
    _, scale_T, valid_T = skeleton.openpose_reference(kp)
    scale_T = np.where(valid_T & (scale_T > 0), scale_T, np.nan)

    def away(ref: np.ndarray) -> np.ndarray:
        both = (kp[:, _ARMS, 2] > 0) & (ref[None, _ARMS, 2] > 0)
        d = np.linalg.norm(kp[:, _ARMS, :2] - ref[None, _ARMS, :2], axis=-1)
        with np.errstate(invalid="ignore"):
            mean = np.where(both.any(1), (d * both).sum(1) / np.maximum(both.sum(1), 1), 0.0) / scale_T
        return np.nan_to_num(mean) > threshold

    start, end = np.nonzero(away(kp[0]))[0], np.nonzero(away(kp[-1]))[0]
    if not len(start) or not len(end) or start[0] > end[-1]:
        return 0, len(kp) - 1
    return int(start[0]), int(end[-1])


def transition(a_50_3: np.ndarray, b_50_3: np.ndarray, frames: int) -> np.ndarray:
    """(frames, 50, 3): a pose moving linearly from ``a`` to ``b`` (points undetected in either stay undetected)."""
    w = ((np.arange(frames) + 1) / (frames + 1))[:, None, None]
    both = (a_50_3[:, 2] > 0) & (b_50_3[:, 2] > 0)
    out = (1 - w) * a_50_3[None] + w * b_50_3[None]
    out[:, ~both] = 0.0
    out[:, both, 2] = np.minimum(a_50_3[both, 2], b_50_3[both, 2])
    return out.astype(np.float32)


def join(
    clips: Sequence[np.ndarray],
    labels: Sequence[int],
    *,
    idle: int,
    rng: np.random.Generator,
    rest: tuple[int, int] = (10, 40),
) -> tuple[np.ndarray, np.ndarray, list[Segment]]:
    """Clips (T_i, 50, 3) -> one stream (T, 50, 3), its per-frame labels (T,) and its gesture segments.

    Before the first clip the person stands in its opening pose, between clips they move from one
    clip's last pose to the next one's first, for ``rest`` (min, max) frames each, labelled ``idle``.
    """
    parts, labs, segments, t = [], [], [], 0

    def add(x: np.ndarray, y: np.ndarray) -> None:
        nonlocal t
        parts.append(x)
        labs.append(y)
        t += len(x)

    for i, (clip, label) in enumerate(zip(clips, labels, strict=True)):
        clip = np.asarray(clip, np.float32)
        r = int(rng.integers(rest[0], rest[1] + 1))
        gap = np.repeat(clip[:1], r, 0) if i == 0 else transition(parts[-1][-1], clip[0], r)
        add(gap, np.full(r, idle, np.int32))
        lo, hi = active_span(clip)
        y = np.full(len(clip), idle, np.int32)
        y[lo : hi + 1] = label
        segments.append(Segment(int(label), t + lo, t + hi))
        add(clip, y)
    return np.concatenate(parts), np.concatenate(labs), segments


def frame_label_stream(labels_T: np.ndarray, num_classes: int) -> np.ndarray:
    """(T,) labels -> (T, K) one-hot float32, the ``frame_label`` stream."""
    return np.eye(num_classes, dtype=np.float32)[np.asarray(labels_T, np.int64)]


def segments_of(labels_T: np.ndarray, idle: int) -> list[Segment]:
    """The runs of non-idle labels of a per-frame label stream."""
    y = np.asarray(labels_T)
    out, t = [], 0
    while t < len(y):
        if y[t] == idle:
            t += 1
            continue
        e = t
        while e + 1 < len(y) and y[e + 1] == y[t]:
            e += 1
        out.append(Segment(int(y[t]), t, e))
        t = e + 1
    return out


def command_metrics(commands: Sequence[tuple[int, int]], segments: Sequence[Segment], *, grace: int = 30) -> dict:
    """Commands (frame, class) against the gesture segments of the same stream.

    A command is a hit when it is the first of its class during a segment of that class (from its
    start to ``grace`` frames after its end: a command may come as the gesture ends); every other
    command (a wrong class, a repeat, one in a rest) is a false command. Latency: frames from the
    segment's start to its hit. Returns counts, precision, recall and latency p50 / p90 / mean.
    """
    hit_of: dict[int, int] = {}
    false = 0
    for frame, cls in sorted(commands):
        k = next(
            (
                k
                for k, s in enumerate(segments)
                if s.start <= frame <= s.end + grace and s.label == cls and k not in hit_of
            ),
            None,
        )
        if k is None:
            false += 1
        else:
            hit_of[k] = frame
    hits = len(hit_of)
    lat = np.asarray([hit_of[k] - segments[k].start for k in sorted(hit_of)], np.float64)
    return {
        "commands": len(commands),
        "hits": hits,
        "false": false,
        "segments": len(segments),
        "precision": hits / len(commands) if commands else 0.0,
        "recall": hits / len(segments) if segments else 0.0,
        "latency_frames": {
            "p50": float(np.percentile(lat, 50)),
            "p90": float(np.percentile(lat, 90)),
            "mean": float(lat.mean()),
        }
        if len(lat)
        else {},
    }
