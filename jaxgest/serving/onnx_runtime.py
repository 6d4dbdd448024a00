"""The ONNX backend: exported models (``jaxgest.serving.export``) with numpy and onnxruntime only, no JAX.

    model = serving.load_classifier("deploy/restcn.onnx")      # reads deploy/restcn.json beside it
    probs_NK = model.probabilities([raw_TMJD, ...])             # raw recordings of the run's stream
    rec = serving.load_recogniser("deploy/lstm.onnx")           # the LSTM's streaming step (lstm.step.onnx)
    state = rec.init_state()
    state, probs_K = rec.step(state, rec.features(keypoints_50_3))

The sidecar JSON (``read_sidecar``, the one reader of an export's JSON, the fused sidecar of a multi-stream
export included) names the stream, its per-frame feature function (``data.default_features``,
e.g. the 100-value OpenPose vector), the run's per-sample spatial normalisation (``spatial``:
``DataConfig`` center / rotate / scale with the resolved reference joints and point shape, as
``skeleton.normalize_body`` applied it in training), its modality (``modality``: bones or motion,
``jaxgest.skeleton.features``, with the kinematic tree), the evaluation window (``frames``) and the
graph files; the input normaliser is inside the graphs. ``jaxgest.serving.recogniser`` applies them
(``sequence_features`` / ``frame_features`` / ``prepare``), for this runtime and for the JAX predictor alike.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest import serialize as record_lib
from jaxgest.data import pipeline as data_lib
from jaxgest.data import reader
from jaxgest.data.format import sha256_file
from jaxgest.errors import UserError
from jaxgest.serving import recogniser as protocol
from jaxgest.skeleton import layouts as skeleton
from jaxgest.training.config import EVAL_CROPS, TrainConfig, eval_crop, streaming_problem

SIDECAR_FORMAT = "jaxgest-onnx"
SIDECAR_VERSION = 5  # 2: "spatial"; 3: "modality"; 4: "crop" (before: joints as they are, from the start); 5: digests
READABLE_VERSIONS = (1, 2, 3, 4, 5)


class ModelFileError(UserError):
    """An exported model (or its sidecar JSON) that cannot be loaded; names the file."""


def sidecar_path(model: str | Path) -> Path:
    """FILE.json for FILE.onnx and FILE.step.onnx."""
    model = Path(model)
    return model.with_name(model.name.removesuffix(".onnx").removesuffix(".step") + ".json")


def read_sidecar(model: str | Path) -> dict[str, Any]:
    """The checked sidecar of an exported model file; of a multi-stream export (its fused FILE.json, or FILE.onnx
    that no single graph holds) the fused one, ``{"format": fusion.FUSED_FORMAT, "members": fusion.fused_members}``."""
    from jaxgest.evaluation import fusion

    if not (Path(model).suffix == ".onnx" and Path(model).is_file()):  # not one exported graph: a fused sidecar?
        fused_path = Path(model).with_suffix(".json")
        try:
            fused = json.loads(fused_path.read_text()) if fused_path.is_file() else None
        except (OSError, ValueError):
            fused = None  # not one: the model's own sidecar below says what is wrong
        if isinstance(fused, dict) and fused.get("format") == fusion.FUSED_FORMAT:
            return {**fused, "members": fusion.fused_members(fused, fused_path)}
    path = sidecar_path(model)
    if not Path(model).is_file():
        raise ModelFileError(f"{model}: no such model file")
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ModelFileError(
            f"{path}: the sidecar JSON of {model} is missing or unreadable ({e}); ship it beside the .onnx"
        ) from e
    if (
        not isinstance(meta, dict)
        or meta.get("format") != SIDECAR_FORMAT
        or meta.get("version") not in READABLE_VERSIONS
    ):
        raise ModelFileError(
            f"{path}: not a {SIDECAR_FORMAT} sidecar of version {' or '.join(map(str, READABLE_VERSIONS))} "
            "(re-export with experiments.export of this jaxgest)"
        )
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
    need(
        isinstance(classes, list)
        and len(classes) >= 2
        and all(isinstance(c, str) and c for c in classes)
        and len(set(classes)) == len(classes),
        "classes",
        "a list of at least 2 distinct class names",
    )
    need(isinstance(meta.get("stream"), str) and meta["stream"] != "", "stream", "a stream name")
    need(count(meta.get("num_features")), "num_features", "an integer >= 1")
    need(count(meta.get("frames")), "frames", "a frame count >= 1")
    graphs = meta.get("graphs")
    need(
        isinstance(graphs, dict)
        and isinstance(graphs.get("sequence"), str)
        and all(isinstance(g, str) and g and Path(g).name == g and g not in (".", "..") for g in graphs.values()),
        "graphs",
        "{kind: file name beside the sidecar} with a 'sequence' graph (no directories)",
    )
    if "step" in graphs:
        need(
            isinstance(meta.get("state_shape"), list)
            and len(meta["state_shape"]) == 4
            and all(map(count, meta["state_shape"]))
            and meta["state_shape"][1:3] == [2, 1],
            "state_shape",
            "[layers, 2, 1, hidden] of integers >= 1",
        )


def _check_digests(meta: dict[str, Any], path: Path, model: Path) -> None:
    """A sidecar (version 5 on) and its graphs must be the export's own: an edit or a swapped file is refused."""
    if "sidecar_sha256" not in meta and meta.get("version", 0) < 5:
        return  # exported before the digests
    if meta.get("sidecar_sha256") != sidecar_digest(meta):
        raise ModelFileError(
            f"{path}: the sidecar was edited since experiments.export (its sidecar_sha256 does not "
            "match its content: classes, frames, normalisation ...); re-export the run"
        )
    digests = meta.get("sha256")
    if not isinstance(digests, dict):
        raise ModelFileError(f"{path}: 'sha256' must be {{graph file: digest}}, got {digests!r}")
    for name in meta["graphs"].values():
        graph = model.with_name(name)
        if graph.is_file() and sha256_file(graph) != digests.get(name):
            raise ModelFileError(
                f"{graph}: sha256 differs from the one its sidecar {path.name} recorded (edited or "
                "replaced since experiments.export); re-export the run"
            )


def check_spatial(spatial: Any, where: str | Path) -> dict[str, Any] | None:
    """A sidecar's ``spatial`` entry, checked (None: no spatial normalisation)."""
    if spatial is None:
        return None
    shape = spatial.get("point_shape") if isinstance(spatial, dict) else None
    ok = (
        isinstance(spatial, dict)
        and spatial.get("center") in data_lib.SPATIAL_CENTERS
        and isinstance(spatial.get("rotate"), bool)
        and isinstance(spatial.get("scale"), bool)
        and isinstance(shape, list)
        and len(shape) == 3
        and all(type(v) is int and v > 0 for v in shape)
        and shape[-1] in (2, 3)
        and isinstance(spatial.get("ref"), dict)
    )
    if not ok:
        raise ModelFileError(
            f"{where}: 'spatial' must be {{center, rotate, scale, point_shape [M, J, D], ref}}, got {spatial!r}"
        )
    try:
        ref = skeleton.BodyRef.from_dict(spatial["ref"])
    except UserError as e:
        raise ModelFileError(f"{where}: 'spatial': {e}") from e
    used = [j for j in [ref.root] if j is not None] + [
        j for bone in (ref.up, ref.side, ref.scale) if bone for j in bone
    ]
    if used and max(used) >= shape[1]:
        raise ModelFileError(
            f"{where}: 'spatial': reference joints {used} outside the {shape[1]} joints of point_shape {shape}"
        )
    return spatial


def check_modality(spec: Any, where: str | Path) -> dict[str, Any] | None:
    """A sidecar's ``modality`` entry, checked (None: joints)."""
    from jaxgest.skeleton import features as modality_lib

    if spec is None:
        return None
    shape = spec.get("point_shape") if isinstance(spec, dict) else None
    parents = spec.get("parents") if isinstance(spec, dict) else None
    ok = (
        isinstance(spec, dict)
        and spec.get("name") in modality_lib.MODALITIES[1:]
        and isinstance(shape, list)
        and len(shape) == 3
        and all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in shape)
        and (
            parents is None
            or (
                isinstance(parents, list)
                and len(parents) == shape[1]
                and all(isinstance(v, int) and 0 <= v < shape[1] for v in parents)
            )
        )
        and (parents is not None or not modality_lib.needs_parents(spec["name"]))
    )
    if not ok:
        raise ModelFileError(
            f"{where}: 'modality' must be {{name (bone, motion, bone_motion), point_shape [M, J, D], "
            f"parents (one per joint, for bones)}}, got {spec!r}"
        )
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
        raise UserError(
            f"{where}: {why}, which its manifest names: {e}; pass --data DIR (the dataset, or a folder "
            "holding a copy of its manifest.json)"
        ) from e
    if list(manifest["classes"]) != list(record.get("classes", manifest["classes"])):
        raise UserError(
            f"{path}: this dataset's classes differ from the run's ({where}); pass the run's dataset as --data"
        )
    empty = np.zeros(0, np.int64)
    return reader.Dataset(path, manifest, np.zeros(0, str), empty, empty, {}, empty, empty)


def _spatial_summary(dc: data_lib.DataConfig) -> str:
    return f"center={dc.center}, rotate={dc.rotate}, scale={dc.scale}"


def input_specs(
    record: dict[str, Any], workdir: str | Path, data: str | Path | None = None
) -> tuple[dict[str, Any] | None, dict[str, Any] | None]:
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
    why = (
        [f"normalised each sample spatially ({_spatial_summary(dc)}) with the reference joints of its dataset's layout"]
        if spatial_used
        else []
    )
    why += (
        [f"input is {dc.modality} of its stream {stream!r} (the layout's kinematic tree)"]
        if dc.modality != "joint"
        else []
    )
    ds = _manifest_dataset(record, workdir, data, f"the run {' and '.join(why)}")
    fn = dc.feature_fns(ds).get(stream)
    kw = getattr(fn, "keywords", None)
    modality = None
    if isinstance(kw, dict) and "modality" in kw:  # bones / motion of the (normalised) points: the normalisation inside
        modality = {
            "name": kw["modality"],
            "point_shape": [int(v) for v in kw["shape"]],
            "parents": None if kw["parents"] is None else [int(p) for p in kw["parents"]],
        }
        fn = kw["base"]
        kw = getattr(fn, "keywords", None)
    if not spatial_used or fn is None:
        return None, modality  # fn None: a stream of no point shape, flattened as it is
    if not isinstance(kw, dict) or set(kw) != {"shape", "ref", "center", "rotate", "scale"}:
        raise UserError(
            f"{where}: the feature function of stream {stream!r} is not the spatial normalisation this runtime knows"
        )
    layout = data_lib.stream_layout(ds, stream, dc.layout)
    spatial = {
        "center": kw["center"],
        "rotate": bool(kw["rotate"]),
        "scale": bool(kw["scale"]),
        "point_shape": [int(v) for v in kw["shape"]],
        "ref": kw["ref"].to_dict(),
        "layout": layout.name if layout is not None else None,
    }
    return spatial, modality


def model_meta(
    record: dict[str, Any], graphs: dict[str, str], workdir: str | Path, data: str | Path | None = None
) -> dict[str, Any]:
    """The sidecar of a run's export (``graphs``: kind -> file name): everything applied around the graphs.
    ``data``: where the run's dataset (its manifest) is, when not at the recorded path (``input_specs``)."""
    stream = record["data_config"]["streams"][0]  # the 2D-only hallucination predictor reads the first (2D) stream
    spatial, modality = input_specs(record, workdir, data)
    meta = {
        "format": SIDECAR_FORMAT,
        "version": SIDECAR_VERSION,
        "task": record["task"],
        "classes": list(record["classes"]),
        "stream": stream,
        "num_features": len(record["normalizers"][stream]["mean"]),
        "features": "openpose_features" if stream == "openpose" else "flatten",
        "align_3d": bool(record["data_config"].get("align_3d", False)),
        "spatial": spatial,
        "modality": modality,
        "normalizer": "inside the graphs: (x - mean) / std",
        "frames": int(record["train_config"]["frames"]),
        # how a longer recording is cut to `frames` (data.frame_indices): start, or uniform (segment middles)
        "crop": eval_crop(record["train_config"].get("crop", TrainConfig.crop)),
        "graphs": dict(graphs),
        "exported_from": str(Path(workdir).absolute()),
    }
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
        return ort.InferenceSession(
            source if isinstance(source, bytes) else str(source), opts, providers=["CPUExecutionProvider"]
        )
    except Exception as e:  # onnxruntime raises its own exception types for a bad file
        raise ModelFileError(f"{path}: onnxruntime cannot load it: {e}") from e


def classifier_from_export(model: str | Path, threads: int | None = None) -> Any:
    """The sequence graph of an export (FILE.onnx, or FILE.step.onnx's sibling) and its sidecar as a
    ``recogniser.Classifier`` (``serving.load_classifier`` of an .onnx); an exported multi-stream model (its fused
    FILE.json) as one ``fusion.FusedClassifier`` of its members."""
    from jaxgest.evaluation import fusion

    meta = read_sidecar(model)
    if meta["format"] == fusion.FUSED_FORMAT:
        members = meta["members"]
        return fusion.FusedClassifier(
            [classifier_from_export(m["model"], threads) for m in members],
            [m["weight"] for m in members],
            [m["modality"] for m in members],
        )
    sess = session(Path(model).with_name(meta["graphs"]["sequence"]), threads)
    return protocol.Classifier(meta, lambda x_BTF, mask_BT: sess.run(["probs"], {"x": x_BTF, "mask": mask_BT})[0])


@dataclasses.dataclass
class OnnxRecogniser(protocol.Recogniser):
    """The exported LSTM step as ``step(state, x_F) -> (state, probs_K)`` in onnxruntime."""

    meta: dict[str, Any]
    session: Any

    def __post_init__(self):
        self.classes, self.stream = tuple(self.meta["classes"]), self.meta["stream"]
        self.num_features = int(self.meta["num_features"])

    def init_state(self) -> np.ndarray:
        """The all-zero carry of a new stream, (layers, 2, 1, hidden) float32."""
        return np.zeros(self.meta["state_shape"], np.float32)

    def frame_features(self, frame: np.ndarray) -> np.ndarray:
        return protocol.frame_features(frame, self.stream, self.meta.get("spatial"), self.meta.get("modality"))

    def step(self, state: np.ndarray, x_F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        probs, state = self.session.run(
            ["probs", "state_out"], {"x": np.asarray(x_F, np.float32)[None], "state": state}
        )
        return state, probs[0]


def recogniser_from_export(model: str | Path) -> OnnxRecogniser:
    """The streaming step of an exported LSTM (FILE.onnx or FILE.step.onnx), one onnxruntime thread
    (``serving.load_recogniser`` of an .onnx)."""
    from jaxgest.evaluation import fusion

    meta = read_sidecar(model)
    if meta["format"] == fusion.FUSED_FORMAT or "step" not in meta["graphs"]:
        what = "multi-stream" if meta["format"] == fusion.FUSED_FORMAT else repr(meta["task"])
        raise ModelFileError(f"{model}: a {what} export has no streaming step; the online recogniser needs an LSTM")
    protocol.check_streamable(meta["spatial"], model, meta["modality"])
    if problem := streaming_problem(meta.get("crop")):
        raise ModelFileError(f"{model}: {problem}")
    step_graph = Path(model).with_name(meta["graphs"]["step"])
    sess = session(step_graph, threads=1)
    declared = {i.name: list(i.shape) for i in sess.get_inputs()}.get("state")
    if declared is not None and any(isinstance(d, int) and d != s for d, s in zip(declared, meta["state_shape"])):
        raise ModelFileError(
            f"{sidecar_path(model)}: state_shape {meta['state_shape']} does not match the step graph "
            f"{step_graph.name}'s state input {declared}"
        )
    return OnnxRecogniser(meta, sess)
