"""The JAX-free half of online recognition: the command filter, the live person tracker, latency summaries.

    filt = commands.CommandFilter(classes, commands.FilterConfig(threshold=0.8, frames=5))
    for probs_K in stream:                       # from jaxgest.serving.streaming (JAX)
                                                 # or jaxgest.serving.onnx_runtime (onnxruntime)
        command = filt.update(probs_K)           # a class name, or None

numpy only, so an exported recogniser (``jaxgest.serving.onnx_runtime``) runs on a machine without JAX;
``jaxgest.serving.streaming`` re-exports these names for the JAX path.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np

from jaxgest.errors import UserError

# --------------------------------------------------------------------------- command filter


@dataclasses.dataclass(frozen=True)
class FilterConfig:
    """When a stream of class probabilities becomes a command.

    A command is emitted when one class has probability >= ``threshold`` for ``frames``
    consecutive frames. It then stays latched (no new command of any class) until its
    probability falls below ``release`` (hysteresis, release <= threshold), and no command
    follows within ``refractory`` frames of the last one. Classes in ``ignore`` (e.g. an
    idle/rest class) never become commands.
    """

    threshold: float = 0.8
    frames: int = 5
    release: float = 0.5
    refractory: int = 15
    ignore: tuple[str, ...] = ()

    def __post_init__(self):
        if not 0.0 <= self.release <= self.threshold <= 1.0:
            raise UserError(f"need 0 <= release ({self.release}) <= threshold ({self.threshold}) <= 1")
        if self.frames < 1 or self.refractory < 0:
            raise UserError(f"need frames >= 1 and refractory >= 0, got {self.frames}, {self.refractory}")


class CommandFilter:
    """Turns per-frame probabilities into rare, stable commands (see FilterConfig); host side, O(K) per frame."""

    def __init__(self, classes: Sequence[str], config: FilterConfig = FilterConfig()):
        unknown = set(config.ignore) - set(classes)
        if unknown:
            raise UserError(f"ignore names unknown classes {sorted(unknown)}; classes: {list(classes)}")
        self.classes, self.config = tuple(classes), config
        self.reset()

    def reset(self) -> None:
        self.latched: int | None = None  # class of the last command while it still holds
        self.candidate: int | None = None
        self.run = 0  # consecutive frames the candidate has held >= threshold
        self.since_command: int | None = None  # frames since the last command

    def update(self, probs_K: np.ndarray) -> str | None:
        """The command this frame emits (a class name), or None."""
        cfg = self.config
        p = np.asarray(probs_K)
        if self.since_command is not None:
            self.since_command += 1
        if self.latched is not None and p[self.latched] < cfg.release:
            self.latched = None
        k = int(p.argmax())
        if p[k] >= cfg.threshold and self.classes[k] not in cfg.ignore:
            self.run = self.run + 1 if k == self.candidate else 1
            self.candidate = k
        else:
            self.run, self.candidate = 0, None
        ready = self.run >= cfg.frames and self.latched is None
        if ready and (self.since_command is None or self.since_command > cfg.refractory):
            self.latched, self.since_command, self.run = k, 0, 0
            return self.classes[k]
        return None


def filter_stream(
    probs_TK: np.ndarray, classes: Sequence[str], config: FilterConfig = FilterConfig()
) -> list[str | None]:
    """The command (or None) of every frame of a probability stream."""
    f = CommandFilter(classes, config)
    return [f.update(p) for p in np.asarray(probs_TK)]


# --------------------------------------------------------------------------- person selection


class PersonTracker:
    """Causal main-person choice for live OpenPose frames (the offline rule needs the whole sequence).

    A lone detected person is the main person; among several, the one nearest to the last
    choice (mean of the detected body keypoints), or, with no earlier choice, the one with the
    largest upper-body (keypoints 0-7) confidence.
    """

    def __init__(self):
        self.pos_2: np.ndarray | None = None

    def select(self, body_PK3: np.ndarray) -> int | None:
        """Index of the main person among this frame's (P, J, 3) bodies, or None."""
        body_PK3 = np.asarray(body_PK3, np.float32)
        if body_PK3.shape[0] == 0:
            return None
        det_PK = body_PK3[..., 2] > 0
        seen_P = det_PK.any(1)
        if not seen_P.any():
            return None
        pos_P2 = (body_PK3[..., :2] * det_PK[..., None]).sum(1) / np.maximum(det_PK.sum(1), 1)[:, None]
        if seen_P.sum() == 1:
            p = int(seen_P.argmax())
        elif self.pos_2 is None:
            p = int(np.where(seen_P, body_PK3[:, :8, 2].sum(1), -1.0).argmax())
        else:
            p = int(np.where(seen_P, np.linalg.norm(pos_P2 - self.pos_2, axis=-1), np.inf).argmin())
        self.pos_2 = pos_P2[p]
        return p


def latency_summary(seconds: Sequence[float]) -> dict[str, float]:
    """p50 / p99 / max / mean of per-frame times, in milliseconds."""
    ms = 1e3 * np.asarray(seconds, np.float64)
    if ms.size == 0:
        return {"n": 0}
    return {
        "n": int(ms.size),
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
    }
