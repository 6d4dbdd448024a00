"""One live recogniser protocol and one whole-recording classifier, whatever runs the model (JAX-free).

    rec = serving.load_recogniser("runs/lstm")            # or "deploy/lstm.onnx": one protocol, either backend
    state = rec.init_state()
    for keypoints_50_3 in frames:                         # one OpenPose frame (50, 3), or any stream's frame
        state, probs_K = rec.step(state, rec.features(keypoints_50_3))
    clf = serving.load_classifier("runs/restcn")          # or "deploy/restcn.onnx"
    probs_NK = clf.probabilities([x3d_TMJD, ...])         # raw recordings of the model's stream

A ``Recogniser`` is ``classes``, ``stream``, ``num_features``, ``init_state()``, ``features(frame)`` (checked),
``step(state, x) -> (state, probs_K)``, ``warm_up()`` and ``run(features_TF) -> (T, K)``. Its implementations:
``jaxgest.serving.streaming.JaxRecogniser`` (the trained LSTM, one jitted step),
``jaxgest.serving.onnx_runtime.OnnxRecogniser`` (its exported step in onnxruntime) and
``jaxgest.serving.live.WindowRecogniser`` (a window model over the last frames); the loaders are
``jaxgest.serving.load_recogniser`` / ``load_classifier``.

``sequence_features`` / ``frame_features`` are the one place raw recordings become the model's features (the
sidecar's ``spatial`` and ``modality``, see ``onnx_runtime``, else ``data.default_features``) and ``prepare`` the
one place they become a padded ``(x_BTF, mask_BT)`` batch, for both backends alike.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from jaxgest.data import pipeline as data_lib
from jaxgest.errors import UserError
from jaxgest.skeleton import layouts as skeleton

# what a streaming model must be trained with when its stream is spatially normalised
STREAMING_FLAGS = "--center frame --no_body_rotate --no_body_scale (or --center none, or --recipe thesis)"


class Recogniser:
    """A live recogniser: ``step(state, features(frame)) -> (state, probs_K)`` from ``init_state()``.

    An implementation gives ``classes``, ``stream``, ``num_features`` (F of ``features``; None where a frame is
    its own input), ``init_state``, ``step`` and ``frame_features`` (one raw frame -> its input, unchecked); the
    check of every frame, the warm-up and the run over a recording are this class's."""

    classes: tuple[str, ...]
    stream: str
    num_features: int | None
    has = "the model has"  # how the frame check names the source of F ("the run has" for a run directory)

    def init_state(self) -> Any:
        """The state of a new stream."""
        raise NotImplementedError

    def step(self, state: Any, x: Any) -> tuple[Any, Any]:
        """(state, one frame's input) -> (new state, (K,) class probabilities)."""
        raise NotImplementedError

    def frame_features(self, frame: np.ndarray) -> np.ndarray:
        """One raw frame -> the input ``step`` reads, before the checks of ``features``."""
        raise NotImplementedError

    def features(self, frame: np.ndarray) -> np.ndarray:
        """One raw frame of the stream (e.g. (50, 3) OpenPose keypoints) -> its (F,) float32 input, checked."""
        x = self.frame_features(frame)
        if self.num_features is not None and x.shape != (self.num_features,):
            raise UserError(
                f"frame of shape {np.shape(frame)} gives {x.shape} features, {self.has} {self.num_features}"
            )
        if not np.isfinite(x).all():  # a NaN fed to the step would stay in the carried state for good
            raise UserError("frame gives NaN or inf features (values beyond float32?); it is left out")
        return x

    def warm_up(self) -> None:
        """Compile / load the step now, so the first real frame is not timed with it."""
        np.asarray(self.step(self.init_state(), np.zeros(self.num_features, np.float32))[1])

    def run(self, features_TF: np.ndarray) -> np.ndarray:
        """(T, F) inputs of one stream -> (T, K) probabilities, frame by frame through ``step``."""
        state, out = self.init_state(), []
        for x in np.asarray(features_TF, np.float32):
            state, probs = self.step(state, x)
            out.append(probs)
        if not out:
            return np.zeros((0, len(self.classes)), np.float32)
        return np.stack([np.asarray(p) for p in out])  # fetched after the loop: the steps dispatch back to back


@dataclasses.dataclass
class Classifier:
    """A whole-recording classifier: ``probabilities(raws) -> (N, K)`` around ``forward(x_BTF, mask_BT)``.

    ``meta`` is an export's sidecar (``onnx_runtime.model_meta``: classes, stream, F, window, normalisation);
    ``forward`` is its sequence graph in onnxruntime or the JAX model's predictor, returning (B, K), or
    (B, T, K) per frame for the LSTM (its last valid frame is the answer, as evaluation's ``last``)."""

    meta: dict[str, Any]
    forward: Callable[[np.ndarray, np.ndarray], np.ndarray]

    @property
    def classes(self) -> tuple[str, ...]:
        return tuple(self.meta["classes"])

    @property
    def stream(self) -> str:
        return self.meta["stream"]

    @property
    def num_features(self) -> int:
        return int(self.meta["num_features"])

    def features(self, raw_T: np.ndarray) -> np.ndarray:
        """(T, ...) raw recording -> (T, F) features, checked against the model's F."""
        x_TF = sequence_features(
            raw_T, self.stream, self.meta["align_3d"], self.meta.get("spatial"), self.meta.get("modality")
        )
        if x_TF.ndim != 2 or x_TF.shape[1] != self.num_features:
            raise UserError(
                f"a recording of shape {np.shape(raw_T)} gives features {x_TF.shape}; "
                f"the model reads {self.num_features} per frame of stream {self.stream!r}"
            )
        return x_TF

    def probabilities(self, raws: Sequence[np.ndarray]) -> np.ndarray:
        """Class probabilities (N, K) of raw recordings (the LSTM's at the last frame of the window)."""
        x, mask = prepare([self.features(r) for r in raws], self.meta["frames"], self.meta["crop"])
        probs = self.forward(x, mask)
        return last_valid(probs, mask) if probs.ndim == 3 else probs


# --------------------------------------------------------------------------- raw recordings -> the model's input


def check_streamable(spatial: dict[str, Any] | None, where: Any, modality: dict[str, Any] | None = None) -> None:
    """Refuse a per-sample spatial normalisation for a live stream: the sample's mean root position, its
    body rotation and its mean bone length are known only once the recording has ended. Centring each
    frame on its own root (``--center frame``) is per frame and streams exactly."""
    if modality and modality["name"] in ("motion", "bone_motion"):
        raise UserError(
            f"{where}: the run's input is {modality['name']} (the next frame minus this one), which a live "
            "stream knows only a frame late; train the streaming model on joints or bones (--modality)"
        )
    if spatial and (spatial["center"] == "sample" or spatial["rotate"] or spatial["scale"]):
        raise UserError(
            f"{where}: the run normalised each whole sample spatially "
            f"(center={spatial['center']}, rotate={spatial['rotate']}, "
            f"scale={spatial['scale']}), which a live stream cannot know frame by frame; "
            "classify whole recordings with "
            f"experiments.predict, or train the streaming model with {STREAMING_FLAGS}"
        )


def _check_points(raw: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``raw`` if it is a (T, M, J, D) recording of the model's point shape (or (T, J, D) for one body)."""
    if raw.shape[1:] not in (shape, shape[1:] if shape[0] == 1 else shape):
        raise UserError(
            f"a recording of shape {raw.shape} is not (T, {', '.join(map(str, shape))}) points (T, M, J, D), "
            "the model's stream"
        )
    return raw


def spatial_features(raw_T: np.ndarray, spatial: dict[str, Any]) -> np.ndarray:
    """(T, ...) raw points -> (T, F) float32, normalised as in training (``data.DataConfig.feature_fns``:
    reshaped to (T, M, J, D), ``skeleton.normalize_body`` over the whole recording, flattened)."""
    shape = tuple(spatial["point_shape"])
    raw = _check_points(np.asarray(raw_T, np.float32), shape)
    x_TMJD = raw.reshape(raw.shape[0], *shape)
    ref = skeleton.BodyRef.from_dict(spatial["ref"])
    return skeleton.flatten_frames(
        skeleton.normalize_body(x_TMJD, ref, center=spatial["center"], rotate=spatial["rotate"], scale=spatial["scale"])
    )


def sequence_features(
    raw_T: np.ndarray,
    stream: str,
    align_3d: bool = False,
    spatial: dict[str, Any] | None = None,
    modality: dict[str, Any] | None = None,
) -> np.ndarray:
    """One raw recording of ``stream`` (T, ...) -> (T, F) float32 features, as the run's training data saw it
    (``spatial``: the sidecar's per-sample normalisation, over the whole recording before the window is cut;
    ``modality``: then bones / motion, as ``data.modality_features``)."""
    raw = np.asarray(raw_T, np.float32)
    if modality:
        shape = tuple(modality["point_shape"])
        if stream != "openpose":  # (T, 50, 3) keypoints, whose features are the (1, 50, 2) points
            _check_points(raw, shape)
        return data_lib.modality_features(
            raw,
            base=lambda r: sequence_features(r, stream, align_3d, spatial),
            stream=stream,
            shape=shape,
            modality=modality["name"],
            parents=modality["parents"],
        )
    if spatial:
        return spatial_features(raw, spatial)
    if align_3d and skeleton.alignable((None, *raw.shape[1:])):
        return skeleton.view_aligned_features(raw)
    return data_lib.default_features(stream)(raw)


def frame_features(
    frame: np.ndarray, stream: str, spatial: dict[str, Any] | None = None, modality: dict[str, Any] | None = None
) -> np.ndarray:
    """One raw frame (e.g. (50, 3) OpenPose keypoints) -> its (F,) float32 features; ``spatial`` and ``modality``
    only as a live stream can apply them (per-frame centring, bones; ``check_streamable`` refuses the rest)."""
    frame_1 = np.asarray(frame, np.float32)[None]
    if modality:
        check_streamable(spatial, "the model", modality)
        return sequence_features(frame_1, stream, False, spatial, modality)[0]
    if spatial:
        check_streamable(spatial, "the model")
        return spatial_features(frame_1, spatial)[0]
    return data_lib.default_features(stream)(frame_1)[0]


def prepare(features: Sequence[np.ndarray], frames: int, crop: str = "start") -> tuple[np.ndarray, np.ndarray]:
    """(T_i, F) feature sequences -> zero-padded x (N, T, F) and mask (N, T), each cut to ``frames`` as evaluation
    cuts it (``data.frame_indices``: its first ``frames``, or with ``crop`` uniform the middles of ``frames``
    equal segments); T is the longest kept length.
    """
    kept = [np.asarray(f, np.float32)[data_lib.frame_indices(len(f), frames, crop)] for f in features]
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
