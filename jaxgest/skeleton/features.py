"""Skeleton modalities: joint, bone, joint motion, bone motion (numpy only, no JAX).

The four inputs of the multi-stream skeleton recognisers (2s-AGCN, PYSKL's 4s ensembles): a model
trained on each and their class scores fused (``jaxgest.evaluation.metrics.fuse``, ``experiments.evaluate
--fuse``) beats any one of them. Computed per sample on (T, M, J, D) points, after the spatial
normalisation, from a layout's kinematic tree:

- ``bone``: joint minus its parent (the root's bone is 0), PYSKL's ``JointToBone``;
- ``motion``: the next frame minus this one (the last frame's motion is 0), PYSKL's ``ToMotion``;
- ``bone_motion``: the motion of the bones.

An undetected point (all coordinates exactly 0, as every converter writes it; in 3D a body that is
not tracked, ``skeleton.present``) stays 0: a bone
with an undetected end and a motion with an undetected frame are 0, never a jump to the origin.
Which points were detected is read from the points as converted (``detected``), since after
centring a detected root may sit exactly at the origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from jaxgest.errors import UserError
from jaxgest.skeleton.layouts import present

MODALITIES = ("joint", "bone", "motion", "bone_motion")


class ModalityError(UserError):
    """A modality that the stream cannot give (unknown name, no kinematic tree for bones)."""


def check(modality: str) -> str:
    if modality not in MODALITIES:
        raise ModalityError(f"unknown modality {modality!r} (choose from {', '.join(MODALITIES)})")
    return modality


def needs_parents(modality: str) -> bool:
    return check(modality) in ("bone", "bone_motion")


def bones(x_TMJD: np.ndarray, parents: Sequence[int], seen_TMJ: np.ndarray | None = None) -> np.ndarray:
    """Joint minus parent joint; 0 for the root and wherever either end is undetected (``seen_TMJ`` False)."""
    parents = np.asarray(parents, np.int64)
    if x_TMJD.shape[-2] != len(parents):
        raise ModalityError(f"a kinematic tree of {len(parents)} joints for points of {x_TMJD.shape[-2]} joints")
    seen = present(x_TMJD) if seen_TMJ is None else seen_TMJ
    keep = seen & seen[..., parents] & (parents != np.arange(len(parents)))
    return np.where(keep[..., None], x_TMJD - x_TMJD[..., parents, :], np.float32(0)).astype(np.float32)


def motion(x_TMJD: np.ndarray, seen_TMJ: np.ndarray | None = None) -> np.ndarray:
    """x[t + 1] - x[t] per frame (the last frame 0); 0 where either frame has the point undetected."""
    out = np.zeros_like(x_TMJD, dtype=np.float32)
    if len(x_TMJD) > 1:
        seen = present(x_TMJD) if seen_TMJ is None else seen_TMJ
        keep = seen[1:] & seen[:-1]
        out[:-1] = np.where(keep[..., None], x_TMJD[1:] - x_TMJD[:-1], np.float32(0))
    return out


def features(
    x_TMJD: np.ndarray, modality: str, parents: Sequence[int] | None = None, seen_TMJ: np.ndarray | None = None
) -> np.ndarray:
    """(T, M, J, D) points as the modality's (T, M, J, D) values; ``seen_TMJ``: which points were
    detected (default: ``skeleton.present``, the converters' rule for ``x_TMJD``)."""
    check(modality)
    if needs_parents(modality) and parents is None:
        raise ModalityError(f"modality {modality!r} needs the skeleton's kinematic tree (a known layout, or parents)")
    x = np.asarray(x_TMJD, np.float32)
    seen = present(x) if seen_TMJ is None else np.asarray(seen_TMJ, bool)
    if modality in ("bone", "bone_motion"):
        x = bones(x, parents, seen)
    if modality in ("motion", "bone_motion"):
        x = motion(x, seen)
    return x
