"""Evaluation splits of a dataset's sample ids, for any converter (numpy only, JAX-free).

A split map is ``{split name: [sample ids]}``, what a shard manifest's ``splits`` holds.
Dataset-specific protocols (NTU's cross-subject / cross-view, the synthetic set's) stay with
their converter; the rules here know nothing of a dataset.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from jaxgest.errors import UserError


class SplitError(UserError):
    """A split rule that cannot be applied (e.g. a test fraction outside [0, 1))."""


def holdout_split(ids: Sequence[str], labels: Sequence[int], fraction: float, seed: int) -> dict[str, list[str]]:
    """Deterministic stratified train/test split: per class, round(fraction * n) sorted-then-shuffled ids to test."""
    if not 0 <= fraction < 1:
        raise SplitError(f"test fraction must be in [0, 1), got {fraction}")
    rng = np.random.default_rng(seed)
    test: set[str] = set()
    for label in sorted(set(int(v) for v in labels)):
        members = sorted(i for i, v in zip(ids, labels) if int(v) == label)
        n_test = int(round(fraction * len(members)))
        test.update(members[j] for j in rng.permutation(len(members))[:n_test])
    return {"train": [i for i in ids if i not in test], "test": [i for i in ids if i in test]}


def splits_by_name(ids: Sequence[str], names: Sequence[str]) -> dict[str, list[str]]:
    """The split map of one split name per sample: ids in their given order, splits in first-seen order."""
    splits: dict[str, list[str]] = {}
    for i, name in zip(ids, names, strict=True):
        splits.setdefault(name, []).append(i)
    return splits


def split_warnings(
    splits: Mapping[str, Sequence[str]], label_of: Mapping[str, int], classes: Sequence[str]
) -> list[str]:
    """What looks wrong in a split map: per ``<p>train`` / ``<p>test`` pair, an empty test split, a class with
    samples but none in training, a sample in both."""
    out = []
    present = set(label_of.values())
    for train in (s for s in splits if s.endswith("train")):
        test = train[: -len("train")] + "test"
        if test not in splits:
            continue
        if not splits[test]:
            out.append(f"split {test!r} is empty")
        missing = sorted(present - {label_of[i] for i in splits[train] if i in label_of})
        if missing:
            names = [classes[k] if 0 <= k < len(classes) else str(k) for k in missing[:5]]
            out.append(f"split {train!r} has no sample of {len(missing)} class(es) that the dataset has, e.g. {names}")
        both = sorted(set(splits[train]) & set(splits[test]))
        if both:
            out.append(f"splits {train!r} and {test!r} share {len(both)} samples, e.g. {both[:3]}")
    return out
