"""Multi-stream runs: the record of a run that fused several modalities' members, and the fusion itself.

A multi-stream run directory (experiments.train --modality A,B,...) holds one ordinary run per modality
in ``WORKDIR/<modality>/`` and ``WORKDIR/multistream.json`` ({"version": 1, "members": [{"modality", "weight"}]});
its prediction is the weighted sum of the members' class probabilities (PYSKL's multi-stream ensemble).
JAX-free: the exported runtime fuses the same way.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest.errors import UserError
from jaxgest.evaluation import metrics

MODALITIES = ("joint", "bone", "motion", "bone_motion")
PYSKL_WEIGHTS = {"joint": 2.0, "bone": 2.0, "motion": 1.0, "bone_motion": 1.0}  # PYSKL's 4-stream ensemble
RECORD = "multistream.json"
VERSION = 1


class MultiStreamError(UserError):
    """A multi-stream run directory or flag that does not fit."""


def is_multistream(workdir: str | Path) -> bool:
    """Whether ``workdir`` is a multi-stream run (it holds multistream.json)."""
    return (Path(workdir) / RECORD).is_file()


def read_record(workdir: str | Path, *, members_trained: bool = True) -> dict[str, Any]:
    """multistream.json, checked: version, known modalities, one weight each, and (``members_trained``) a run of
    every member; a command resuming the training reads it with ``members_trained=False``."""
    path = Path(workdir) / RECORD
    try:
        rec = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise MultiStreamError(f"{path}: unreadable ({e})") from e
    if not isinstance(rec, dict) or rec.get("version") != VERSION or not isinstance(rec.get("members"), list):
        raise MultiStreamError(f"{path}: not a jaxgest multi-stream record (version {VERSION} with members)")
    members = rec["members"]
    if not members or not all(
        isinstance(m, dict) and m.get("modality") in MODALITIES and isinstance(m.get("weight"), (int, float))
        for m in members
    ):
        raise MultiStreamError(f"{path}: each member needs a known modality and a numeric weight")
    for m in members if members_trained else ():
        if not (Path(workdir) / m["modality"] / "run.json").is_file():
            raise MultiStreamError(f"{path}: member {m['modality']!r} has no run in {Path(workdir) / m['modality']}")
    return rec


def summary(labels: np.ndarray, fused: np.ndarray, members: dict[str, np.ndarray]) -> dict[str, Any]:
    """Top-1 / top-5 / mean per-class of the fusion and of each member, on the same samples."""
    fused_m = metrics.classification_metrics(fused, labels)
    return {
        "accuracy": fused_m["top1"],
        "top5": fused_m["top5"],
        "mean_class": fused_m["mean_class"],
        "samples": int(len(labels)),
        "members": {m: metrics.classification_metrics(s, labels) for m, s in members.items()},
    }


# --------------------------------------------------------------------------- one model from several members

FUSED_FORMAT = "jaxgest-fusion"  # the sidecar of an exported multi-stream model: its members' files and weights


class FusedClassifier:
    """Several whole-recording classifiers of the same classes as one: ``probabilities(raws)`` is the weighted
    sum of the members' (a ``jaxgest.serving.recogniser.Classifier`` each, JAX or onnxruntime; PYSKL's fusion)."""

    def __init__(self, members: list[Any], weights: list[float], names: list[str]):
        if len({tuple(m.classes) for m in members}) != 1:
            raise MultiStreamError(f"the members {names} do not share one class list")
        self.members, self.weights, self.names = members, [float(w) for w in weights], names
        self.meta = {**members[0].meta, "fusion": {"members": names, "weights": self.weights}}

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.members[0].classes)

    @property
    def stream(self) -> str:
        return self.members[0].stream

    def probabilities(self, raws: list[np.ndarray]) -> np.ndarray:
        """(N, K) fused scores, normalised to sum to 1 per recording (a weighted mean of probabilities)."""
        total = sum(self.weights)
        return (
            sum(w * np.asarray(m.probabilities(raws), np.float64) for w, m in zip(self.weights, self.members)) / total
        )


def fused_members(rec: dict[str, Any], path: Path) -> list[dict[str, Any]]:
    """The members of a fused sidecar ``rec`` read from ``path`` (``onnx_runtime.read_sidecar`` reads it), checked:
    [{"model": the member's file beside it, "weight", "modality"}]."""
    members = rec.get("members")
    if rec.get("version") != VERSION or not isinstance(members, list) or not members:
        raise MultiStreamError(f"{path}: a {FUSED_FORMAT} sidecar of version {VERSION} lists its members")
    out = []
    for m in members:
        if (
            not isinstance(m, dict)
            or not isinstance(m.get("model"), str)
            or "/" in m["model"]
            or "\\" in m["model"]
            or not isinstance(m.get("weight"), (int, float))
            or not np.isfinite(m["weight"])
            or m["weight"] < 0
        ):
            raise MultiStreamError(
                f"{path}: each member needs a model file name beside it and a finite weight >= 0; got {m!r}"
            )
        out.append(
            {
                "model": Path(path).with_name(m["model"]),
                "weight": float(m["weight"]),
                "modality": str(m.get("modality", m["model"])),
            }
        )
    if not any(m["weight"] for m in out):
        raise MultiStreamError(f"{path}: every member's weight is 0")
    return out


def write_fused_sidecar(path: Path, files: list[Path], weights: list[float], names: list[str]) -> Path:
    """The fused sidecar beside its members' exported files."""
    rec = {
        "format": FUSED_FORMAT,
        "version": VERSION,
        "members": [{"modality": n, "model": f.name, "weight": w} for f, w, n in zip(files, weights, names)],
    }
    path.write_text(json.dumps(rec, indent=1) + "\n")
    return path
