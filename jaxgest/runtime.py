"""Exported recognisers (``jaxgest.export``) run with numpy and onnxruntime only: no JAX is imported.

    model = runtime.load_classifier("deploy/restcn.onnx")       # reads deploy/restcn.json beside it
    probs_NK = model.probabilities([raw_TMJD, ...])             # raw recordings of the run's stream
    rec = runtime.load_recogniser("deploy/lstm.onnx")           # the LSTM's streaming step (lstm.step.onnx)
    state = rec.init_state()
    state, probs_K = rec.step(state, rec.features(keypoints_50_3))

The sidecar JSON names the stream, its per-frame feature function (``data.default_features``,
e.g. the 100-value OpenPose vector), the evaluation window (``frames``) and the graph files; the
input normaliser is inside the graphs. ``prepare`` is the one place raw recordings become a
padded ``(x_BTF, mask_BT)`` batch, for this runtime and for the JAX predictor alike.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest import data as data_lib
from jaxgest import skeleton
from jaxgest.errors import UserError

SIDECAR_FORMAT = "jaxgest-onnx"
SIDECAR_VERSION = 1


class ModelFileError(UserError):
    """An exported model (or its sidecar JSON) that cannot be loaded; names the file."""


def sidecar_path(model: str | Path) -> Path:
    """FILE.json for FILE.onnx and FILE.step.onnx."""
    model = Path(model)
    return model.with_name(model.name.removesuffix(".onnx").removesuffix(".step") + ".json")


def read_sidecar(model: str | Path) -> dict[str, Any]:
    """The checked sidecar of an exported model file."""
    path = sidecar_path(model)
    if not Path(model).is_file():
        raise ModelFileError(f"{model}: no such model file")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ModelFileError(f"{path}: the sidecar JSON of {model} is missing or unreadable ({e}); ship it beside the .onnx") from e
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT or meta.get("version") != SIDECAR_VERSION:
        raise ModelFileError(f"{path}: not a {SIDECAR_FORMAT} v{SIDECAR_VERSION} sidecar (re-export with experiments.export)")
    return meta


def check_features_supported(record: dict[str, Any], where: str | Path) -> None:
    """Refuse a run whose inputs had a per-sample spatial normalisation (``--center``, ``--body_rotate``,
    ``--body_scale``; the default recipe's) that inference outside training does not apply yet: its
    predictions would be silently wrong. The ``openpose`` stream is never normalised so (its features are)."""
    dc = record.get("data_config", {})
    spatial = dc.get("center", "none") != "none" or dc.get("rotate", False) or dc.get("scale", False)
    if spatial and dc.get("streams", ["openpose"])[0] != "openpose":
        raise UserError(
            f"{where}: the run normalised each sample spatially (center={dc.get('center')}, rotate={dc.get('rotate')}, "
            f"scale={dc.get('scale')}), which predict, export and the live recogniser do not apply yet; train the model "
            "for deployment with --center none (or --recipe thesis)")


def model_meta(record: dict[str, Any], graphs: dict[str, str], workdir: str | Path) -> dict[str, Any]:
    """The sidecar of a run's export (``graphs``: kind -> file name): everything applied around the graphs."""
    check_features_supported(record, Path(workdir) / "run.json")
    stream = record["data_config"]["streams"][0]  # the 2D-only hallucination predictor reads the first (2D) stream
    meta = {"format": SIDECAR_FORMAT, "version": SIDECAR_VERSION, "task": record["task"], "classes": list(record["classes"]),
            "stream": stream, "num_features": len(record["normalizers"][stream]["mean"]),
            "features": "openpose_features" if stream == "openpose" else "flatten",
            "align_3d": bool(record["data_config"].get("align_3d", False)),
            "normalizer": "inside the graphs: (x - mean) / std", "frames": int(record["train_config"]["frames"]),
            "graphs": dict(graphs), "exported_from": str(Path(workdir).absolute())}
    if "step" in graphs:
        meta["state_shape"] = [record["model_config"]["layers"], 2, 1, record["model_config"]["hidden"]]
    return meta


def session(source: str | Path | bytes, threads: int | None = None):
    """An onnxruntime CPU session of a model file (or its bytes); ``threads`` caps its thread pools."""
    path = "<bytes>" if isinstance(source, bytes) else source
    try:
        import onnxruntime as ort
    except ImportError as e:
        raise ModelFileError(f"{path}: running an exported model needs onnxruntime (pip install -e '.[export]')") from e
    opts = ort.SessionOptions()
    if threads:
        opts.intra_op_num_threads = opts.inter_op_num_threads = threads
    try:
        return ort.InferenceSession(source if isinstance(source, bytes) else str(source), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for a bad file
        raise ModelFileError(f"{path}: onnxruntime cannot load it: {e}") from e


def sequence_features(raw_T: np.ndarray, stream: str, align_3d: bool = False) -> np.ndarray:
    """One raw recording of ``stream`` (T, ...) -> (T, F) float32 features, as the run's training data saw it."""
    raw = np.asarray(raw_T, np.float32)
    if align_3d and skeleton.alignable((None, *raw.shape[1:])):
        return skeleton.view_aligned_features(raw)
    return data_lib.default_features(stream)(raw)


def prepare(features: Sequence[np.ndarray], frames: int) -> tuple[np.ndarray, np.ndarray]:
    """(T_i, F) feature sequences -> zero-padded x (N, T, F) and mask (N, T), each cropped to its first ``frames``.

    The crop is evaluation's (``data.eval_batches``: from the start); T is the longest kept length.
    """
    kept = [np.asarray(f, np.float32)[:frames] for f in features]
    t = max([1, *(len(f) for f in kept)])
    x = np.zeros((len(kept), t, kept[0].shape[1] if kept else 0), np.float32)
    mask = np.zeros((len(kept), t), np.float32)
    for i, f in enumerate(kept):
        x[i, : len(f)], mask[i, : len(f)] = f, 1.0
    return x, mask


def last_valid(probs_BTK: np.ndarray, mask_BT: np.ndarray) -> np.ndarray:
    """(B, K) at each sequence's last valid frame (``lstm.last_frame_logits``'s choice)."""
    last_B = np.maximum(np.round(mask_BT.sum(1)).astype(np.int64) - 1, 0)
    return probs_BTK[np.arange(len(last_B)), last_B]


class _Described:
    """What the sidecar says about a model: its classes, its stream and F."""

    meta: dict[str, Any]

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.meta["classes"])

    @property
    def stream(self) -> str:
        return self.meta["stream"]

    @property
    def num_features(self) -> int:
        return int(self.meta["num_features"])


@dataclasses.dataclass
class Classifier(_Described):
    """A whole-recording classifier: ``probabilities(raws) -> (N, K)`` around ``forward(x_BTF, mask_BT)``.

    ``forward`` is an exported sequence graph in onnxruntime (``load_classifier``) or the JAX model
    (``jaxgest.inference.load_classifier``); it returns (B, K), or (B, T, K) per frame for the LSTM.
    """

    meta: dict[str, Any]
    forward: Callable[[np.ndarray, np.ndarray], np.ndarray]

    def features(self, raw_T: np.ndarray) -> np.ndarray:
        """(T, ...) raw recording -> (T, F) features, checked against the model's F."""
        x_TF = sequence_features(raw_T, self.stream, self.meta["align_3d"])
        if x_TF.ndim != 2 or x_TF.shape[1] != self.num_features:
            raise UserError(f"a recording of shape {np.shape(raw_T)} gives features {x_TF.shape}; "
                            f"the model reads {self.num_features} per frame of stream {self.stream!r}")
        return x_TF

    def probabilities(self, raws: Sequence[np.ndarray]) -> np.ndarray:
        """Class probabilities (N, K) of raw recordings (the LSTM's at the last frame of the window)."""
        x, mask = prepare([self.features(r) for r in raws], self.meta["frames"])
        probs = self.forward(x, mask)
        return last_valid(probs, mask) if probs.ndim == 3 else probs


def load_classifier(model: str | Path, threads: int | None = None) -> Classifier:
    """The sequence graph of an export (FILE.onnx, or FILE.step.onnx's sibling) and its sidecar."""
    meta = read_sidecar(model)
    sess = session(Path(model).with_name(meta["graphs"]["sequence"]), threads)
    return Classifier(meta, lambda x_BTF, mask_BT: sess.run(["probs"], {"x": x_BTF, "mask": mask_BT})[0])


@dataclasses.dataclass
class Recogniser(_Described):
    """The exported LSTM step as ``step(state, x_F) -> (state, probs_K)``: ``jaxgest.online.Recogniser``'s interface."""

    meta: dict[str, Any]
    session: Any

    def init_state(self) -> np.ndarray:
        """The all-zero carry of a new stream, (layers, 2, 1, hidden) float32."""
        return np.zeros(self.meta["state_shape"], np.float32)

    def features(self, frame: np.ndarray) -> np.ndarray:
        """One raw frame (e.g. (50, 3) OpenPose keypoints) -> its (F,) float32 features."""
        x_F = data_lib.default_features(self.stream)(np.asarray(frame, np.float32)[None])[0]
        if x_F.shape != (self.num_features,):
            raise UserError(f"frame of shape {np.shape(frame)} gives {x_F.shape} features, the model has {self.num_features}")
        return x_F

    def step(self, state: np.ndarray, x_F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        probs, state = self.session.run(["probs", "state_out"], {"x": np.asarray(x_F, np.float32)[None], "state": state})
        return state, probs[0]

    def warm_up(self) -> None:
        self.step(self.init_state(), np.zeros(self.num_features, np.float32))

    def run(self, features_TF: np.ndarray) -> np.ndarray:
        """(T, F) features -> (T, K) probabilities, frame by frame through ``step``."""
        state, out = self.init_state(), []
        for x_F in np.asarray(features_TF, np.float32):
            state, probs = self.step(state, x_F)
            out.append(probs)
        return np.stack(out) if out else np.zeros((0, len(self.classes)), np.float32)


def load_recogniser(model: str | Path) -> Recogniser:
    """The streaming step of an exported LSTM (FILE.onnx or FILE.step.onnx), one onnxruntime thread."""
    meta = read_sidecar(model)
    if "step" not in meta["graphs"]:
        raise ModelFileError(f"{model}: a {meta['task']!r} export has no streaming step; the online recogniser needs an LSTM")
    return Recogniser(meta, session(Path(model).with_name(meta["graphs"]["step"]), threads=1))
