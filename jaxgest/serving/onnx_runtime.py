"""Exported recognisers (``jaxgest.serving.export``) run with numpy and onnxruntime only: no JAX is imported.

    model = runtime.load_classifier("deploy/restcn.onnx")       # reads deploy/restcn.json beside it
    probs_NK = model.probabilities([raw_TMJD, ...])             # raw recordings of the run's stream
    rec = runtime.load_recogniser("deploy/lstm.onnx")           # the LSTM's streaming step (lstm.step.onnx)
    state = rec.init_state()
    state, probs_K = rec.step(state, rec.features(keypoints_50_3))

The sidecar JSON names the stream, its per-frame feature function (``data.default_features``,
e.g. the 100-value OpenPose vector), the run's per-sample spatial normalisation (``spatial``:
``DataConfig`` center / rotate / scale with the resolved reference joints and point shape, as
``skeleton.normalize_body`` applied it in training), its modality (``modality``: bones or motion,
``jaxgest.skeleton.features``, with the kinematic tree), the evaluation window (``frames``) and the
graph files; the input normaliser is inside the graphs. ``sequence_features`` / ``frame_features``
are the one place raw recordings become the model's features and ``prepare`` the one place they
become a padded ``(x_BTF, mask_BT)`` batch, for this runtime and for the JAX predictor alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest.data import pipeline as data_lib

from jaxgest.data import reader
from jaxgest.runs import serialize as record_lib
from jaxgest.skeleton import layouts as skeleton
from jaxgest.errors import UserError
from jaxgest.data.format import sha256_file
from jaxgest.training.config import EVAL_CROPS, TrainConfig, eval_crop, streaming_problem

SIDECAR_FORMAT = "jaxgest-onnx"
SIDECAR_VERSION = 5  # 2: "spatial"; 3: "modality"; 4: "crop" (before: joints as they are, from the start); 5: digests
READABLE_VERSIONS = (1, 2, 3, 4, 5)
# what a streaming model must be trained with when its stream is spatially normalised
STREAMING_FLAGS = "--center frame --no_body_rotate --no_body_scale (or --center none, or --recipe thesis)"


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
    if not isinstance(meta, dict) or meta.get("format") != SIDECAR_FORMAT or meta.get("version") not in READABLE_VERSIONS:
        raise ModelFileError(f"{path}: not a {SIDECAR_FORMAT} sidecar of version {' or '.join(map(str, READABLE_VERSIONS))} "
                             "(re-export with experiments.export of this jaxgest)")
    _check_sidecar_fields(meta, path)
    _check_digests(meta, path, Path(model))
    meta["spatial"] = check_spatial(meta.get("spatial"), path)
    meta["modality"] = check_modality(meta.get("modality"), path)
    meta["crop"] = meta.get("crop", "start")  # sidecars before version 4: the evaluation window from the start
    if meta["crop"] not in EVAL_CROPS:
        raise ModelFileError(f"{path}: crop {meta['crop']!r} is not {' or '.join(EVAL_CROPS)}")
    return meta


def sidecar_digest(meta: dict[str, Any]) -> str:
    """sha256 of a sidecar's canonical JSON without its own digest (written by the export, checked on load)."""
    body = {k: v for k, v in meta.items() if k != "sidecar_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def _check_sidecar_fields(meta: dict[str, Any], path: Path) -> None:
    """The fields every reader uses, with their types: one ModelFileError naming the field."""
    def need(ok: bool, key: str, what: str) -> None:
        if not ok:
            raise ModelFileError(f"{path}: {key!r} must be {what}, got {meta.get(key)!r}")

    count = lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 1  # noqa: E731
    classes = meta.get("classes")
    need(isinstance(classes, list) and len(classes) >= 2 and all(isinstance(c, str) and c for c in classes)
         and len(set(classes)) == len(classes), "classes", "a list of at least 2 distinct class names")
    need(isinstance(meta.get("stream"), str) and meta["stream"] != "", "stream", "a stream name")
    need(count(meta.get("num_features")), "num_features", "an integer >= 1")
    need(count(meta.get("frames")), "frames", "a frame count >= 1")
    graphs = meta.get("graphs")
    need(isinstance(graphs, dict) and isinstance(graphs.get("sequence"), str)
         and all(isinstance(g, str) and g and Path(g).name == g and g not in (".", "..") for g in graphs.values()),
         "graphs", "{kind: file name beside the sidecar} with a 'sequence' graph (no directories)")
    if "step" in graphs:
        need(isinstance(meta.get("state_shape"), list) and len(meta["state_shape"]) == 4
             and all(map(count, meta["state_shape"])) and meta["state_shape"][1:3] == [2, 1],
             "state_shape", "[layers, 2, 1, hidden] of integers >= 1")


def _check_digests(meta: dict[str, Any], path: Path, model: Path) -> None:
    """A sidecar (version 5 on) and its graphs must be the export's own: an edit or a swapped file is refused."""
    if "sidecar_sha256" not in meta and meta.get("version", 0) < 5:
        return  # exported before the digests
    if meta.get("sidecar_sha256") != sidecar_digest(meta):
        raise ModelFileError(f"{path}: the sidecar was edited since experiments.export (its sidecar_sha256 does not "
                             "match its content: classes, frames, normalisation ...); re-export the run")
    digests = meta.get("sha256")
    if not isinstance(digests, dict):
        raise ModelFileError(f"{path}: 'sha256' must be {{graph file: digest}}, got {digests!r}")
    for name in meta["graphs"].values():
        graph = model.with_name(name)
        if graph.is_file() and sha256_file(graph) != digests.get(name):
            raise ModelFileError(f"{graph}: sha256 differs from the one its sidecar {path.name} recorded (edited or "
                                 "replaced since experiments.export); re-export the run")


def check_spatial(spatial: Any, where: str | Path) -> dict[str, Any] | None:
    """A sidecar's ``spatial`` entry, checked (None: no spatial normalisation)."""
    if spatial is None:
        return None
    shape = spatial.get("point_shape") if isinstance(spatial, dict) else None
    ok = (isinstance(spatial, dict) and spatial.get("center") in data_lib.SPATIAL_CENTERS
          and isinstance(spatial.get("rotate"), bool) and isinstance(spatial.get("scale"), bool)
          and isinstance(shape, list) and len(shape) == 3 and all(type(v) is int and v > 0 for v in shape)
          and shape[-1] in (2, 3) and isinstance(spatial.get("ref"), dict))
    if not ok:
        raise ModelFileError(f"{where}: 'spatial' must be {{center, rotate, scale, point_shape [M, J, D], ref}}, got {spatial!r}")
    try:
        ref = skeleton.BodyRef.from_dict(spatial["ref"])
    except UserError as e:
        raise ModelFileError(f"{where}: 'spatial': {e}") from e
    used = [j for j in [ref.root] if j is not None] + [j for bone in (ref.up, ref.side, ref.scale) if bone for j in bone]
    if used and max(used) >= shape[1]:
        raise ModelFileError(f"{where}: 'spatial': reference joints {used} outside the {shape[1]} joints of point_shape {shape}")
    return spatial


def check_modality(spec: Any, where: str | Path) -> dict[str, Any] | None:
    """A sidecar's ``modality`` entry, checked (None: joints)."""
    from jaxgest.skeleton import features as modality_lib

    if spec is None:
        return None
    shape = spec.get("point_shape") if isinstance(spec, dict) else None
    parents = spec.get("parents") if isinstance(spec, dict) else None
    ok = (isinstance(spec, dict) and spec.get("name") in modality_lib.MODALITIES[1:]
          and isinstance(shape, list) and len(shape) == 3 and all(isinstance(v, int) and not isinstance(v, bool) and v > 0
                                                                   for v in shape)
          and (parents is None or (isinstance(parents, list) and len(parents) == shape[1]
                                   and all(isinstance(v, int) and 0 <= v < shape[1] for v in parents)))
          and (parents is not None or not modality_lib.needs_parents(spec["name"])))
    if not ok:
        raise ModelFileError(f"{where}: 'modality' must be {{name (bone, motion, bone_motion), point_shape [M, J, D], "
                             f"parents (one per joint, for bones)}}, got {spec!r}")
    return spec


def _manifest_dataset(record: dict[str, Any], workdir: str | Path, data: str | Path | None, why: str) -> reader.Dataset:
    """The run's dataset as its manifest alone (what the feature functions read: layouts, shapes), at ``data``
    or the recorded path; ``why`` says in the error what the manifest is needed for."""
    where = Path(workdir) / "run.json"
    dc = record_lib.from_dict(data_lib.DataConfig, record["data_config"], what=f"{where} data_config")
    path = Path(data if data is not None else dc.path)
    try:
        manifest = reader.read_manifest(path)
    except UserError as e:
        raise UserError(f"{where}: {why}, which its manifest names: {e}; pass --data DIR (the dataset, or a folder "
                        "holding a copy of its manifest.json)") from e
    if list(manifest["classes"]) != list(record.get("classes", manifest["classes"])):
        raise UserError(f"{path}: this dataset's classes differ from the run's ({where}); pass the run's dataset as --data")
    empty = np.zeros(0, np.int64)
    return reader.Dataset(path, manifest, np.zeros(0, str), empty, empty, {}, empty, empty)


def _spatial_summary(dc: data_lib.DataConfig) -> str:
    return f"center={dc.center}, rotate={dc.rotate}, scale={dc.scale}"


def input_specs(record: dict[str, Any], workdir: str | Path,
                data: str | Path | None = None) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
    """(spatial, modality) of the run's (first) stream, read off training's own feature function
    (``DataConfig.feature_fns``), so they are exactly what training applied:

    - spatial: ``{"center", "rotate", "scale", "point_shape": [M, J, D], "ref": skeleton.BodyRef.to_dict(),
      "layout"}``, or None when the stream has none (``openpose``, whose features are normalised per frame;
      a stream that is not points; a run without ``--center`` / ``--body_rotate`` / ``--body_scale``);
    - modality: ``{"name", "point_shape": [M, J, D], "parents"}`` (``DataConfig.modality`` with the kinematic
      tree training used), or None for joints.

    The reference joints and the tree are the stream's layout's (``--layout``, else the dataset manifest's
    hint, else by joint count) with the run's overrides, so the dataset's ``manifest.json`` is read (once):
    at ``data`` (a directory) or the run's recorded data path.
    """
    where = Path(workdir) / "run.json"
    dc = record_lib.from_dict(data_lib.DataConfig, record["data_config"], what=f"{where} data_config")
    stream = dc.streams[0]
    spatial_used = dc.spatial and stream != "openpose"
    if not spatial_used and dc.modality == "joint":
        return None, None
    why = [f"normalised each sample spatially ({_spatial_summary(dc)}) with the reference joints of its dataset's "
           "layout"] if spatial_used else []
    why += [f"input is {dc.modality} of its stream {stream!r} (the layout's kinematic tree)"] if dc.modality != "joint" else []
    ds = _manifest_dataset(record, workdir, data, f"the run {' and '.join(why)}")
    fn = dc.feature_fns(ds).get(stream)
    kw = getattr(fn, "keywords", None)
    modality = None
    if isinstance(kw, dict) and "modality" in kw:  # bones / motion of the (normalised) points: the normalisation inside
        modality = {"name": kw["modality"], "point_shape": [int(v) for v in kw["shape"]],
                    "parents": None if kw["parents"] is None else [int(p) for p in kw["parents"]]}
        fn = kw["base"]
        kw = getattr(fn, "keywords", None)
    if not spatial_used or fn is None:
        return None, modality  # fn None: a stream of no point shape, flattened as it is
    if not isinstance(kw, dict) or set(kw) != {"shape", "ref", "center", "rotate", "scale"}:
        raise UserError(f"{where}: the feature function of stream {stream!r} is not the spatial normalisation this runtime knows")
    layout = data_lib.stream_layout(ds, stream, dc.layout)
    spatial = {"center": kw["center"], "rotate": bool(kw["rotate"]), "scale": bool(kw["scale"]),
               "point_shape": [int(v) for v in kw["shape"]], "ref": kw["ref"].to_dict(),
               "layout": layout.name if layout is not None else None}
    return spatial, modality


def check_streamable(spatial: dict[str, Any] | None, where: str | Path, modality: dict[str, Any] | None = None) -> None:
    """Refuse a per-sample spatial normalisation for a live stream: the sample's mean root position, its
    body rotation and its mean bone length are known only once the recording has ended. Centring each
    frame on its own root (``--center frame``) is per frame and streams exactly."""
    if modality and modality["name"] in ("motion", "bone_motion"):
        raise UserError(f"{where}: the run's input is {modality['name']} (the next frame minus this one), which a live "
                        "stream knows only a frame late; train the streaming model on joints or bones (--modality)")
    if spatial and (spatial["center"] == "sample" or spatial["rotate"] or spatial["scale"]):
        raise UserError(
            f"{where}: the run normalised each whole sample spatially (center={spatial['center']}, rotate={spatial['rotate']}, "
            f"scale={spatial['scale']}), which a live stream cannot know frame by frame; classify whole recordings with "
            f"experiments.predict, or train the streaming model with {STREAMING_FLAGS}")


def model_meta(record: dict[str, Any], graphs: dict[str, str], workdir: str | Path,
               data: str | Path | None = None) -> dict[str, Any]:
    """The sidecar of a run's export (``graphs``: kind -> file name): everything applied around the graphs.
    ``data``: where the run's dataset (its manifest) is, when not at the recorded path (``input_specs``)."""
    stream = record["data_config"]["streams"][0]  # the 2D-only hallucination predictor reads the first (2D) stream
    spatial, modality = input_specs(record, workdir, data)
    meta = {"format": SIDECAR_FORMAT, "version": SIDECAR_VERSION, "task": record["task"], "classes": list(record["classes"]),
            "stream": stream, "num_features": len(record["normalizers"][stream]["mean"]),
            "features": "openpose_features" if stream == "openpose" else "flatten",
            "align_3d": bool(record["data_config"].get("align_3d", False)),
            "spatial": spatial, "modality": modality,
            "normalizer": "inside the graphs: (x - mean) / std", "frames": int(record["train_config"]["frames"]),
            # how a longer recording is cut to `frames` (data.frame_indices): start, or uniform (segment middles)
            "crop": eval_crop(record["train_config"].get("crop", TrainConfig.crop)),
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


def _check_points(raw: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    """``raw`` if it is a (T, M, J, D) recording of the model's point shape (or (T, J, D) for one body)."""
    if raw.shape[1:] not in (shape, shape[1:] if shape[0] == 1 else shape):
        raise UserError(f"a recording of shape {raw.shape} is not (T, {', '.join(map(str, shape))}) points (T, M, J, D), "
                        "the model's stream")
    return raw


def spatial_features(raw_T: np.ndarray, spatial: dict[str, Any]) -> np.ndarray:
    """(T, ...) raw points -> (T, F) float32, normalised as in training (``data.DataConfig.feature_fns``:
    reshaped to (T, M, J, D), ``skeleton.normalize_body`` over the whole recording, flattened)."""
    shape = tuple(spatial["point_shape"])
    raw = _check_points(np.asarray(raw_T, np.float32), shape)
    x_TMJD = raw.reshape(raw.shape[0], *shape)
    ref = skeleton.BodyRef.from_dict(spatial["ref"])
    return skeleton.flatten_frames(skeleton.normalize_body(x_TMJD, ref, center=spatial["center"], rotate=spatial["rotate"],
                                                           scale=spatial["scale"]))


def sequence_features(raw_T: np.ndarray, stream: str, align_3d: bool = False,
                      spatial: dict[str, Any] | None = None, modality: dict[str, Any] | None = None) -> np.ndarray:
    """One raw recording of ``stream`` (T, ...) -> (T, F) float32 features, as the run's training data saw it
    (``spatial``: the sidecar's per-sample normalisation, over the whole recording before the window is cut;
    ``modality``: then bones / motion, as ``data.modality_features``)."""
    raw = np.asarray(raw_T, np.float32)
    if modality:
        shape = tuple(modality["point_shape"])
        if stream != "openpose":  # (T, 50, 3) keypoints, whose features are the (1, 50, 2) points
            _check_points(raw, shape)
        return data_lib.modality_features(raw, base=lambda r: sequence_features(r, stream, align_3d, spatial), stream=stream,
                                          shape=shape, modality=modality["name"], parents=modality["parents"])
    if spatial:
        return spatial_features(raw, spatial)
    if align_3d and skeleton.alignable((None, *raw.shape[1:])):
        return skeleton.view_aligned_features(raw)
    return data_lib.default_features(stream)(raw)


def frame_features(frame: np.ndarray, stream: str, spatial: dict[str, Any] | None = None,
                   modality: dict[str, Any] | None = None) -> np.ndarray:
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
    (``jaxgest.serving.classifier.load_classifier``); it returns (B, K), or (B, T, K) per frame for the LSTM.
    """

    meta: dict[str, Any]
    forward: Callable[[np.ndarray, np.ndarray], np.ndarray]

    def features(self, raw_T: np.ndarray) -> np.ndarray:
        """(T, ...) raw recording -> (T, F) features, checked against the model's F."""
        x_TF = sequence_features(raw_T, self.stream, self.meta["align_3d"], self.meta.get("spatial"), self.meta.get("modality"))
        if x_TF.ndim != 2 or x_TF.shape[1] != self.num_features:
            raise UserError(f"a recording of shape {np.shape(raw_T)} gives features {x_TF.shape}; "
                            f"the model reads {self.num_features} per frame of stream {self.stream!r}")
        return x_TF

    def probabilities(self, raws: Sequence[np.ndarray]) -> np.ndarray:
        """Class probabilities (N, K) of raw recordings (the LSTM's at the last frame of the window)."""
        x, mask = prepare([self.features(r) for r in raws], self.meta["frames"], self.meta["crop"])
        probs = self.forward(x, mask)
        return last_valid(probs, mask) if probs.ndim == 3 else probs


def load_classifier(model: str | Path, threads: int | None = None) -> Classifier:
    """The sequence graph of an export (FILE.onnx, or FILE.step.onnx's sibling) and its sidecar; an exported
    multi-stream model (its fused FILE.json) as one ``fusion.FusedClassifier`` of its members."""
    from jaxgest.evaluation import fusion

    fused = fusion.fused_sidecar_path(model)
    if fused is not None:
        files, weights, names = fusion.read_fused_sidecar(fused)
        return fusion.FusedClassifier([load_classifier(f, threads) for f in files], weights, names)
    meta = read_sidecar(model)
    sess = session(Path(model).with_name(meta["graphs"]["sequence"]), threads)
    return Classifier(meta, lambda x_BTF, mask_BT: sess.run(["probs"], {"x": x_BTF, "mask": mask_BT})[0])


@dataclasses.dataclass
class Recogniser(_Described):
    """The exported LSTM step as ``step(state, x_F) -> (state, probs_K)``: ``jaxgest.serving.streaming.Recogniser``'s interface."""

    meta: dict[str, Any]
    session: Any

    def init_state(self) -> np.ndarray:
        """The all-zero carry of a new stream, (layers, 2, 1, hidden) float32."""
        return np.zeros(self.meta["state_shape"], np.float32)

    def features(self, frame: np.ndarray) -> np.ndarray:
        """One raw frame (e.g. (50, 3) OpenPose keypoints) -> its (F,) float32 features."""
        x_F = frame_features(frame, self.stream, self.meta.get("spatial"), self.meta.get("modality"))
        if x_F.shape != (self.num_features,):
            raise UserError(f"frame of shape {np.shape(frame)} gives {x_F.shape} features, the model has {self.num_features}")
        if not np.isfinite(x_F).all():  # a NaN fed to the step would stay in the carried state for good
            raise UserError("frame gives NaN or inf features (values beyond float32?); it is left out")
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
    check_streamable(meta["spatial"], model, meta["modality"])
    if problem := streaming_problem(meta.get("crop")):
        raise ModelFileError(f"{model}: {problem}")
    step_graph = Path(model).with_name(meta["graphs"]["step"])
    sess = session(step_graph, threads=1)
    declared = {i.name: list(i.shape) for i in sess.get_inputs()}.get("state")
    if declared is not None and any(isinstance(d, int) and d != s for d, s in zip(declared, meta["state_shape"])):
        raise ModelFileError(f"{sidecar_path(model)}: state_shape {meta['state_shape']} does not match the step graph "
                             f"{step_graph.name}'s state input {declared}")
    return Recogniser(meta, sess)
