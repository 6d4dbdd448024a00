"""A run's input pipeline on the host: features, normalisation, ``DataConfig`` and ``prepare_data``, batching
with padding + masks, and prefetch (numpy only; the device side is ``jaxgest.devices.mesh``).

``load_split`` puts the requested streams of one split in memory as ragged arrays of
per-frame feature vectors; ``train_batches`` / ``eval_batches`` turn those into fixed-shape
batches::

    {stream: (B, T, F) float32, "mask": (B, T) float32, "label": (B,) int32,
     "weight": (B,) float32 (0 for evaluation padding), "index": (B,) int32}

Training order is a pure function of (seed, step): batch s takes positions
s*B .. (s+1)*B of the concatenated per-epoch permutations, epoch e shuffled by
``np.random.default_rng((seed, e))``. A resumed run therefore sees the same batches. In a process
group each process builds only its rows of every batch (``jaxgest.devices.mesh.process_rows``), from the
same positions and crops, and ``shard_batch`` assembles the global one: the batches, in the same
order, of a single process.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import queue
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from jaxgest.data.format import MANIFEST
from jaxgest.data.reader import Dataset, DatasetError, Ragged, _load_npz, _read, open_dataset
from jaxgest.errors import DatasetWarning, UserError

Batch = dict[str, np.ndarray]
CROPS = ("random", "start", "center", "uniform")  # how a training sequence longer than T fills a row (frame_indices)

# --------------------------------------------------------------------------- features


def default_features(stream: str) -> Callable[[np.ndarray], np.ndarray]:
    """Per-frame feature function for a stream: OpenPose keypoints get the thesis's normalised
    100-value vector (jaxgest.skeleton.layouts.openpose_features); every other stream is flattened."""
    if stream == "openpose":
        from jaxgest.skeleton import layouts as skeleton

        return skeleton.openpose_features
    return lambda x: x.reshape(x.shape[0], -1)


def load_split(
    ds: Dataset,
    split: str | None,
    streams: Sequence[str],
    *,
    features: dict[str, Callable[[np.ndarray], np.ndarray]] | None = None,
    indices: np.ndarray | None = None,
) -> tuple[dict[str, Ragged], np.ndarray, np.ndarray]:
    """The streams of one split (None: all samples; or the dataset ``indices``) as ragged (sum T, F) float32 arrays.

    Returns (streams, labels (N,), dataset indices (N,)). Shards are read one at a time.
    """
    for s in streams:
        if s not in ds.streams:
            raise DatasetError(f"{ds.path / 'manifest.json'}: no stream {s!r}; available: {sorted(ds.streams)}")
    if indices is not None:
        idx = np.asarray(indices, np.int64)
    else:
        idx = ds.split_indices(split) if split is not None else np.arange(len(ds.ids))
    features = features or {}
    fns = {s: features.get(s) or default_features(s) for s in streams}
    lengths = ds.lengths[idx]
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    out: dict[str, np.ndarray | None] = {s: None for s in streams}
    for k in np.unique(ds.shard_of[idx]):
        spath = ds.path / ds.manifest["shards"][k]["file"]
        pos = np.nonzero(ds.shard_of[idx] == k)[0]
        with _load_npz(spath) as z:
            off = _read(z, "offsets", spath)
            for s in streams:
                data = _read(z, f"stream/{s}", spath)
                for p in pos:
                    r = ds.row_of[idx[p]]
                    with np.errstate(over="ignore"):  # beyond float32: inf, refused below
                        frames = np.asarray(data[off[r] : off[r + 1]], np.float32)
                    if not np.isfinite(frames).all():
                        raise DatasetError(
                            f"{spath}: stream {s!r} of sample {str(ds.ids[idx[p]])!r} holds NaN or inf "
                            "(or a value beyond float32); fix the source and convert again"
                        )
                    seq = fns[s](frames)
                    if out[s] is None:
                        out[s] = np.zeros((offsets[-1], seq.shape[1]), np.float32)
                    out[s][offsets[p] : offsets[p + 1]] = seq
    result = {s: Ragged(v if v is not None else np.zeros((0, 0), np.float32), offsets) for s, v in out.items()}
    return result, ds.labels[idx].astype(np.int32), idx


# --------------------------------------------------------------------------- normalisation


@dataclasses.dataclass(frozen=True)
class Normalizer:
    """Per-feature standardisation ``(x - mean) / std`` with statistics of the training frames."""

    mean_F: np.ndarray
    std_F: np.ndarray

    @staticmethod
    def fit(r: Ragged, eps: float = 1e-6) -> Normalizer:
        v = r.values.astype(np.float64)
        mean = v.mean(0) if len(v) else np.zeros(v.shape[1])
        std = v.std(0) if len(v) else np.ones(v.shape[1])
        return Normalizer(mean.astype(np.float32), np.maximum(std, eps).astype(np.float32))

    @staticmethod
    def identity(num_features: int) -> Normalizer:
        return Normalizer(np.zeros(num_features, np.float32), np.ones(num_features, np.float32))

    def __call__(self, x_TF: np.ndarray) -> np.ndarray:
        return ((x_TF - self.mean_F) / self.std_F).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean_F.tolist(), "std": self.std_F.tolist()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Normalizer:
        return Normalizer(np.asarray(d["mean"], np.float32), np.asarray(d["std"], np.float32))


def normalize(r: Ragged, norm: Normalizer) -> Ragged:
    """A new ragged array with every frame standardised."""
    return Ragged(norm(r.values), r.offsets)


# --------------------------------------------------------------------------- a run's data


SPATIAL_CENTERS = ("none", "sample", "frame")
VAL_BY = ("auto", "subject", "class")


@dataclasses.dataclass(frozen=True)
class DataConfig:
    """Where a run's data comes from and how it becomes (B, T, F) batches."""

    path: str
    streams: tuple[str, ...]
    train_split: str
    test_split: str
    val_split: str | None = (
        None  # a named split (or the test split itself); None: carved (val_fraction) or the test split
    )
    standardize: bool = True
    align_3d: bool = False  # express (T, M, 25, 3) NTU-25 streams in a body-centred frame (skeleton.align_view)
    # per-sample spatial normalisation (skeleton.normalize_body) of every point stream but 'openpose'
    # (whose features are already neck-centred and shoulder-scaled per frame); a stream of no known
    # layout is centred on its mean body position and scaled / rotated only by the bones given
    center: str = "none"  # none | sample (the root's mean) | frame (the root per frame)
    rotate: bool = False  # into the body frame (3D: up and side bones; 2D: side bone horizontal)
    scale: bool = False  # divide by the scale bone's mean length
    layout: str | None = None  # skeleton.LAYOUTS name; None: the manifest's hint, else by joint count
    root: int | None = None  # overrides of the layout's references (skeleton.BODY_REFS): joint indices
    up_bone: tuple[int, int] | None = None
    side_bone: tuple[int, int] | None = None
    scale_bone: tuple[int, int] | None = None
    # the input as joints, bones, joint motion or bone motion (jaxgest.skeleton.features), after the normalisation;
    # bones follow the stream's layout's kinematic tree, or ``parents`` (parents[j]: the joint j hangs from)
    modality: str = "joint"
    parents: tuple[int, ...] | None = None
    # validation carved out of the training split when val_split is None and val_fraction > 0
    val_fraction: float = 0.0
    val_by: str = "auto"  # auto (subject when the samples have one, else class) | subject | class
    val_seed: int = 0

    @property
    def spatial(self) -> bool:
        return self.center != "none" or self.rotate or self.scale

    def feature_fns(self, ds: Dataset) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
        """Per-stream feature functions for ``load_split`` (the default ones where empty)."""
        from jaxgest.skeleton import features as modality

        fns = self._point_fns(ds)
        if modality.check(self.modality) == "joint":
            return fns
        out = {}
        for s in self.streams:
            shape = point_shape(ds, s)
            if shape is None:
                raise DatasetError(
                    f"{ds.path / MANIFEST}: modality {self.modality!r} needs a stream of points; stream "
                    f"{s!r} has frames of shape {tuple(ds.streams[s]['shape'][1:])}"
                )
            parents = self.parents_of(ds, s) if modality.needs_parents(self.modality) else None
            out[s] = functools.partial(
                modality_features,
                base=fns.get(s) or default_features(s),
                stream=s,
                shape=shape,
                modality=self.modality,
                parents=parents,
            )
        return out

    def parents_of(self, ds: Dataset, stream: str) -> tuple[int, ...]:
        """The kinematic tree of a stream's joints: ``parents``, else its layout's."""
        joints = point_shape(ds, stream)[1]
        if self.parents is not None:
            if len(self.parents) != joints or not all(0 <= p < joints for p in self.parents):
                raise DatasetError(
                    f"parents {list(self.parents)} do not describe the {joints} joints of stream {stream!r} "
                    f"(one parent index in [0, {joints}) per joint)"
                )
            return tuple(self.parents)
        layout = stream_layout(ds, stream, self.layout)
        if layout is None or layout.num_joints != joints:
            raise DatasetError(
                f"{ds.path / MANIFEST}: bones of stream {stream!r} need its kinematic tree: no known "
                f"layout has its {joints} joints; give the parent list (--parents P0,P1,...)"
            )
        return layout.parents

    def _point_fns(self, ds: Dataset) -> dict[str, Callable[[np.ndarray], np.ndarray]]:
        from jaxgest.skeleton import layouts as skeleton

        if self.center not in SPATIAL_CENTERS:
            raise DatasetError(f"unknown centring {self.center!r} ({', '.join(SPATIAL_CENTERS)})")
        if self.align_3d and self.spatial:
            raise DatasetError(
                "align_3d and the spatial normalisation (center/rotate/scale) both move the body: choose one"
            )
        if self.spatial:
            fns = {}
            for s in self.streams:
                shape = point_shape(ds, s)
                if s == "openpose" or shape is None:
                    continue
                ref = self.body_ref(ds, s)
                if self.rotate and shape[-1] == 3 and (ref.up is None or ref.side is None):
                    raise DatasetError(f"rotate in 3D needs up and side bones; stream {s!r} has {ref}")
                fns[s] = functools.partial(
                    _normalized_features, shape=shape, ref=ref, center=self.center, rotate=self.rotate, scale=self.scale
                )
            return fns
        if not self.align_3d:
            return {}
        aligned = {s for s in self.streams if skeleton.alignable(ds.streams[s]["shape"])}
        if not aligned:
            raise DatasetError(
                f"{ds.path / MANIFEST}: align_3d needs a (T, M, 25, 3) NTU-25 stream among {list(self.streams)}"
            )
        return {s: skeleton.view_aligned_features for s in aligned}

    def body_ref(self, ds: Dataset, stream: str):
        """The stream's skeleton.BodyRef: its layout's, with this config's overrides."""
        from jaxgest.skeleton import layouts as skeleton

        layout = stream_layout(ds, stream, self.layout)
        if layout is not None and layout.num_joints != point_shape(ds, stream)[1]:
            raise DatasetError(
                f"layout {layout.name} has {layout.num_joints} joints; stream {stream!r} has "
                f"{point_shape(ds, stream)[1]}"
            )
        # an unknown layout: the mean body position, no bones unless given
        ref = layout.ref if layout is not None else None
        ref = ref or skeleton.BodyRef(root=None)
        given = {"root": self.root, "up": self.up_bone, "side": self.side_bone, "scale": self.scale_bone}
        return dataclasses.replace(
            ref, **{k: tuple(v) if isinstance(v, list) else v for k, v in given.items() if v is not None}
        )


def _normalized_features(
    x_T: np.ndarray, *, shape: tuple[int, int, int], ref: Any, center: str, rotate: bool, scale: bool
) -> np.ndarray:
    from jaxgest.skeleton import layouts as skeleton

    x_TMJD = x_T.reshape(x_T.shape[0], *shape)
    return skeleton.flatten_frames(skeleton.normalize_body(x_TMJD, ref, center=center, rotate=rotate, scale=scale))


def modality_features(
    x_T: np.ndarray,
    *,
    base: Callable[[np.ndarray], np.ndarray],
    stream: str,
    shape: tuple[int, int, int],
    modality: str,
    parents: tuple[int, ...] | None,
) -> np.ndarray:
    """A point stream's features (``base``: normalised or not) as bones / motion; which points were
    detected is read from the frames as converted (after centring, a detected root may sit at 0)."""
    from jaxgest.skeleton import features as modality_lib
    from jaxgest.skeleton import layouts as skeleton

    feats_TF = base(x_T)
    t = x_T.shape[0]
    if stream == "openpose":  # (T, 50, 3) keypoints: detected = confident, in a frame with a reference
        seen = (x_T[..., 2] > 0)[:, None, :] & feats_TF.any(axis=1)[:, None, None]
    else:
        seen = skeleton.present(x_T.reshape(t, *shape))
    return modality_lib.features(feats_TF.reshape(t, *shape), modality, parents, seen).reshape(t, -1)


def point_shape(ds: Dataset, stream: str) -> tuple[int, int, int] | None:
    """(M, J, D) of the dataset's stream as the model sees it (``jaxgest.skeleton.layouts.point_shape``)."""
    from jaxgest.skeleton import layouts

    return layouts.point_shape(stream, ds.streams[stream]["shape"][1:])


def layout_hint(manifest: dict[str, Any], stream: str) -> str | None:
    """The layout a manifest names for ``stream``: ``streams[s].layout``,
    else ``info.layout`` (a name, or {stream: name})."""
    hint = manifest["streams"][stream].get("layout") or manifest.get("info", {}).get("layout")
    return hint.get(stream) if isinstance(hint, dict) else hint


def stream_layout(ds: Dataset, stream: str, name: str | None = None):
    """The stream's ``Layout``: ``name``, else the manifest's hint (streams[s].layout or info.layout), else
    ``layouts.infer_layout`` by the stream and its joint count; None when unknown."""
    from jaxgest.skeleton import layouts

    name = layout_hint(ds.manifest, stream) if name is None else name
    if name is not None:
        try:
            return layouts.by_name(name)
        except layouts.LayoutError as e:
            raise DatasetError(f"stream {stream!r}: {e}") from None
    shape = point_shape(ds, stream)
    return layouts.infer_layout(stream, shape[1]) if shape else None


def carve_validation(ds: Dataset, train_idx: np.ndarray, cfg: DataConfig) -> tuple[np.ndarray, dict[str, Any]]:
    """(dataset indices, record) of the validation samples carved out of the training split: whole subjects
    when the samples have a subject field (val_by auto/subject), else stratified per class; seeded."""
    by = cfg.val_by
    if by not in VAL_BY:
        raise DatasetError(f"unknown val_by {by!r} ({', '.join(VAL_BY)})")
    if not 0.0 < cfg.val_fraction < 1.0:
        raise DatasetError(f"val_fraction must lie in (0, 1), got {cfg.val_fraction}")
    rng = np.random.default_rng((cfg.val_seed, 0x5A1))
    subjects = ds.meta.get("subject")
    if by == "auto":
        by = "subject" if subjects is not None and len(np.unique(subjects[train_idx])) >= 2 else "class"
    if by == "subject":
        if subjects is None:
            raise DatasetError(f"{ds.path / MANIFEST}: val_by subject, but the samples have no subject field")
        pool = np.unique(subjects[train_idx])
        n = min(len(pool) - 1, max(1, round(cfg.val_fraction * len(pool))))
        chosen = np.sort(rng.choice(pool, n, replace=False)) if n > 0 else pool[:0]
        val = train_idx[np.isin(subjects[train_idx], chosen)]
        info = {"by": "subject", "subjects": chosen.tolist()}
    else:
        val = []
        for c in np.unique(ds.labels[train_idx]):
            members = train_idx[ds.labels[train_idx] == c]
            k = min(len(members) - 1, max(1, round(cfg.val_fraction * len(members))))
            val.extend(rng.permutation(members)[:k])
        val = np.sort(np.asarray(val, np.int64))
        info = {"by": "class"}
    return val, {
        "split": f"carved from {cfg.train_split}",
        **info,
        "fraction": cfg.val_fraction,
        "seed": cfg.val_seed,
        "samples": int(len(val)),
    }


@dataclasses.dataclass
class PreparedData:
    """In-memory, standardised train, validation and test streams of one run."""

    classes: list[str]
    train: dict[str, Ragged]
    train_labels: np.ndarray
    test: dict[str, Ragged]
    test_labels: np.ndarray
    val: dict[str, Ragged]
    val_labels: np.ndarray
    normalizers: dict[str, Normalizer]
    test_ids: np.ndarray
    validation: dict[str, Any] = dataclasses.field(default_factory=dict)  # where val came from (run.json)
    point_shapes: dict[str, tuple[int, int, int] | None] = dataclasses.field(default_factory=dict)  # (M, J, D)
    mirrors: dict[str, tuple[int, ...] | None] = dataclasses.field(default_factory=dict)  # left-right joint swap
    train_standardized: bool = True  # False: train holds unstandardised features (an augmenting step standardises)


def load_split_normalized(
    cfg: DataConfig, ds: Dataset, split: str, normalizers: dict[str, Normalizer], streams: Sequence[str] | None = None
) -> tuple[dict[str, Ragged], np.ndarray, np.ndarray]:
    """A split as a run's model sees it: the run's feature functions, then its input normalisers."""
    streams = tuple(streams or cfg.streams)
    features = dataclasses.replace(cfg, streams=streams).feature_fns(ds)
    raw, labels, idx = load_split(ds, split, streams, features=features)
    return {s: normalize(r, normalizers[s]) for s, r in raw.items()}, labels, idx


def prepare_data(
    cfg: DataConfig, normalizers: dict[str, Normalizer] | None = None, *, standardize_train: bool = True
) -> PreparedData:
    """Open the dataset, load the splits' streams, fit (or reuse) the per-feature normalisers.

    Validation: ``cfg.val_split`` (a split; the test split itself is allowed and labelled so), else
    carved out of the training split when ``cfg.val_fraction`` > 0, else the test split.
    ``standardize_train=False`` keeps the training features unstandardised (an augmenting step
    standardises them on device after augmenting).
    """
    from jaxgest.skeleton import layouts as skeleton

    ds = open_dataset(cfg.path)
    features = cfg.feature_fns(ds)
    train_idx = ds.split_indices(cfg.train_split)
    val_idx, validation = None, {"split": cfg.val_split}
    if cfg.val_split is None and cfg.val_fraction > 0:
        val_idx, validation = carve_validation(ds, train_idx, cfg)
        train_idx = train_idx[~np.isin(train_idx, val_idx)]
        if len(val_idx) == 0:  # a class or subject with one sample each: nothing to hold out
            val_idx, validation = (
                None,
                {
                    "split": cfg.test_split,
                    "note": f"too few samples to carve a validation split out of {cfg.train_split!r}: the test split",
                },
            )
    elif cfg.val_split is None or cfg.val_split == cfg.test_split:
        validation = {
            "split": cfg.test_split,
            "note": "the test split (a literal reproduction, not held-out validation)",
        }
    train, train_labels, _ = load_split(ds, None, cfg.streams, features=features, indices=train_idx)
    if normalizers is None:
        normalizers = {
            s: Normalizer.fit(r) if cfg.standardize else Normalizer.identity(r.values.shape[1])
            for s, r in train.items()
        }
    if standardize_train:
        train = {s: normalize(r, normalizers[s]) for s, r in train.items()}
    _warn_overlap(ds, cfg)
    split = lambda name: load_split_normalized(cfg, ds, name, normalizers)
    test, test_labels, test_idx = split(cfg.test_split)
    if val_idx is not None:
        raw, val_labels, _ = load_split(ds, None, cfg.streams, features=features, indices=val_idx)
        val = {s: normalize(r, normalizers[s]) for s, r in raw.items()}
    elif cfg.val_split and cfg.val_split != cfg.test_split:
        val, val_labels, _ = split(cfg.val_split)
    else:
        val, val_labels = test, test_labels
    shapes = {s: point_shape(ds, s) for s in cfg.streams}
    layouts = {s: stream_layout(ds, s, cfg.layout) if shapes[s] else None for s in cfg.streams}
    mirrors = {
        s: skeleton.mirror_map(l) if l is not None and l.num_joints == shapes[s][1] else None
        for s, l in layouts.items()
    }
    return PreparedData(
        ds.classes,
        train,
        train_labels,
        test,
        test_labels,
        val,
        val_labels,
        normalizers,
        ds.ids[test_idx],
        validation,
        shapes,
        mirrors,
        standardize_train,
    )


def check_batch_memory(streams: dict[str, Ragged], batch_size: int, frames: int, *, in_flight: int = 8) -> None:
    """Refuse, before allocating, a (batch, frames) whose host batches alone would not fit in this machine's memory.

    ``in_flight``: batches alive at once (the prefetch queue, the one being built, the one on device).
    """
    features = sum(int(r.values.shape[1]) for r in streams.values()) + 2  # + mask, weight (per frame, roughly)
    need = in_flight * batch_size * frames * features * 4
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > have:
        raise UserError(
            f"--batch_size {batch_size} x --frames {frames} x {features - 2} features needs about "
            f"{need / 2**30:,.1f} GiB of host batches ({in_flight} in flight), more than this machine's "
            f"{have / 2**30:,.1f} GiB; lower --batch_size or --frames"
        )


def _warn_overlap(ds: Dataset, cfg: DataConfig) -> None:
    """A sample in both the training split and the test (or validation) split is a warning: the score is not a test."""
    train = set(ds.splits.get(cfg.train_split, ()))
    if cfg.test_split == cfg.train_split:
        warnings.warn(
            f"{ds.path / MANIFEST}: the test split is the training split {cfg.train_split!r}: its accuracy "
            "is on training samples, not a test",
            DatasetWarning,
            stacklevel=3,
        )
    for other in dict.fromkeys(s for s in (cfg.test_split, cfg.val_split) if s and s != cfg.train_split):
        both = train & set(ds.splits.get(other, ()))
        if both:
            warnings.warn(
                f"{ds.path / MANIFEST}: splits {cfg.train_split!r} and {other!r} share {len(both)} samples, "
                f"e.g. {sorted(both)[:3]}",
                DatasetWarning,
                stacklevel=3,
            )


# --------------------------------------------------------------------------- batching


def _crop_start(length: int, frames: int, mode: str, rng: np.random.Generator | None) -> int:
    if length <= frames or mode == "start":
        return 0
    if mode == "center":
        return (length - frames) // 2
    if mode == "random":
        assert rng is not None
        return int(rng.integers(0, length - frames + 1))
    raise UserError(f"unknown crop mode {mode!r} ({', '.join(CROPS)})")


def _check_clip(clip: int, clips: int) -> None:
    if not 0 <= clip < clips:
        raise ValueError(f"clip {clip} of {clips}")


def clip_start(length: int, frames: int, clip: int, clips: int) -> int:
    """First frame of window ``clip`` of ``clips`` uniformly placed ``frames``-frame windows over a sequence.

    The first window starts at frame 0 and the last ends at the last frame; one clip is the start crop.
    A sequence of at most ``frames`` frames fits whole: all its windows are the same, the whole sequence.
    """
    _check_clip(clip, clips)
    if length <= frames or clips == 1:
        return 0
    return int(round(clip * (length - frames) / (clips - 1)))


def frame_indices(
    length: int,
    frames: int,
    crop: str = "start",
    rng: np.random.Generator | None = None,
    clip: tuple[int, int] | None = None,
) -> np.ndarray:
    """The frames (increasing, at most ``frames`` of them) of a ``length``-frame sequence that fill a batch row.

    A sequence that fits is kept whole. A longer one: ``start`` / ``center`` / ``random`` take a
    window of ``frames`` consecutive frames (``clip`` (i, n): window i of n, ``clip_start``);
    ``uniform`` cuts the sequence into ``frames`` equal segments and takes one frame of each (PYSKL's
    ``UniformSample``): at a random place in each with ``rng`` (training), at the segments' middles
    without it (evaluation), at the fraction (i + 0.5) / n of each with ``clip`` (i, n); distinct
    frames, a frame that two segments' draws share moved on by one.
    """
    if crop == "uniform" and length > frames:
        if clip is not None:
            _check_clip(*clip)
            offset: Any = (clip[0] + 0.5) / clip[1]
        else:
            offset = rng.random(frames) if rng is not None else 0.5
        k = np.arange(frames)
        idx = np.floor((k + offset) * length / frames).astype(np.int64)
        # two draws may floor to one frame at a segment border: keep the frames distinct and in order
        return np.minimum(np.maximum.accumulate(idx - k), length - frames) + k
    start = clip_start(length, frames, *clip) if clip is not None else _crop_start(length, frames, crop, rng)
    return np.arange(start, start + min(length, frames), dtype=np.int64)


def make_batch(
    streams: dict[str, Ragged],
    labels: np.ndarray,
    positions: np.ndarray,
    frames: int,
    *,
    valid: np.ndarray | None = None,
    crop: str = "start",
    rng: np.random.Generator | None = None,
    rows: np.ndarray | None = None,
    clip: tuple[int, int] | None = None,
) -> Batch:
    """Gather samples ``positions`` into a fixed (B, T) batch: zero-pad, or take ``frame_indices(crop)`` of, ``frames``.

    ``rows``: build only these rows of that batch (one process's share), each exactly as in the whole
    batch (the random crops are drawn for every row first). ``clip``: (i, n), clip i of n
    (``frame_indices``), for multi-clip testing.
    """
    first = next(iter(streams.values()))
    picks = [frame_indices(int(l), frames, crop, rng, clip) for l in first.lengths[positions]]
    if rows is not None:
        positions, picks = positions[rows], [picks[r] for r in rows]
        valid = None if valid is None else valid[rows]
    b = len(positions)
    used = np.asarray([len(f) for f in picks], np.int64)
    mask = (np.arange(frames)[None, :] < used[:, None]).astype(np.float32)
    batch: Batch = {"mask": mask}
    for name, r in streams.items():
        x = np.zeros((b, frames, r.values.shape[1]), np.float32)
        for i, p in enumerate(positions):
            f = picks[i]
            if len(f) and f[-1] - f[0] == len(f) - 1:  # consecutive frames: one slice
                x[i, : used[i]] = r.values[r.offsets[p] + f[0] : r.offsets[p] + f[0] + used[i]]
            else:
                x[i, : used[i]] = r.values[r.offsets[p] + f]
        batch[name] = x
    batch["label"] = labels[positions].astype(np.int32)
    batch["weight"] = np.ones(b, np.float32) if valid is None else valid.astype(np.float32)
    batch["index"] = positions.astype(np.int32)
    if valid is not None:
        batch["mask"] = batch["mask"] * batch["weight"][:, None]
    return batch


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    """The permutation of epoch ``epoch``: a pure function of (seed, epoch)."""
    return np.random.default_rng((seed, epoch)).permutation(n)


def train_positions(n: int, batch_size: int, seed: int, step: int) -> np.ndarray:
    """Sample positions of training batch ``step`` (epochs concatenated, no sample dropped)."""
    start = step * batch_size
    out = []
    while len(out) < batch_size:
        epoch, offset = divmod(start + len(out), n)
        order = epoch_order(n, seed, epoch)
        take = min(batch_size - len(out), n - offset)
        out.extend(order[offset : offset + take])
    return np.asarray(out, np.int64)


def train_batches(
    streams: dict[str, Ragged],
    labels: np.ndarray,
    *,
    batch_size: int,
    frames: int,
    seed: int,
    start_step: int = 0,
    num_steps: int | None = None,
    crop: str = "random",
    augment: Callable[[Batch, np.random.Generator], Batch] | None = None,
    rows: np.ndarray | None = None,
) -> Iterator[Batch]:
    """Training batches from ``start_step`` on; batch s depends only on (seed, s).

    ``rows``: only these rows of each batch of ``batch_size`` (a process's share, ``process_rows``).
    """
    n = len(labels)
    if n == 0:
        raise DatasetError("training split is empty")
    if rows is not None and augment is not None:
        raise ValueError("a host-side augment sees whole batches: it cannot run on a process's rows")
    step = start_step
    while num_steps is None or step < start_step + num_steps:
        rng = np.random.default_rng((seed, 1 << 20, step))
        batch = make_batch(
            streams, labels, train_positions(n, batch_size, seed, step), frames, crop=crop, rng=rng, rows=rows
        )
        if augment is not None:
            batch = augment(batch, rng)
        yield batch
        step += 1


def eval_batches(
    streams: dict[str, Ragged],
    labels: np.ndarray,
    *,
    batch_size: int,
    frames: int,
    crop: str = "start",
    rows: np.ndarray | None = None,
    clip: tuple[int, int] | None = None,
) -> Iterator[Batch]:
    """Every sample once, in order; the last batch is padded with weight-0 copies (same shape).

    ``rows``: only these rows of each batch (a process's share); the processes together cover every sample once.
    ``crop``: ``start``, or ``uniform`` (the segments' middles; ``frame_indices``). ``clip``: (i, n), every
    sample's clip i of n of that crop.
    """
    n = len(labels)
    for start in range(0, n, batch_size):
        pos, valid = eval_positions(n, batch_size, start)
        yield make_batch(streams, labels, pos, frames, valid=valid, crop=crop, rows=rows, clip=clip)


def eval_positions(n: int, batch_size: int, start: int) -> tuple[np.ndarray, np.ndarray]:
    """(positions, valid) of the evaluation batch from sample ``start``: padded with weight-0 copies of its first."""
    pos = np.arange(start, min(start + batch_size, n))
    valid = np.ones(batch_size, bool)
    if len(pos) < batch_size:
        valid[len(pos) :] = False
        pos = np.concatenate([pos, np.full(batch_size - len(pos), pos[0] if len(pos) else 0)])
    return pos, valid


def num_eval_batches(n: int, batch_size: int) -> int:
    return -(-n // batch_size)


class Prefetch:
    """Runs an iterator in a background thread, ``depth`` items ahead; errors surface in the consumer."""

    _END = object()

    def __init__(self, it: Iterator[Any], depth: int = 4):
        self._q: queue.Queue = queue.Queue(maxsize=depth)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(it,), daemon=True)
        self._thread.start()

    def _run(self, it: Iterator[Any]) -> None:
        try:
            for item in it:
                while not self._stop.is_set():
                    try:
                        self._q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if self._stop.is_set():
                    return
            self._q.put(self._END)
        except BaseException as e:  # re-raised in the consumer thread
            self._q.put(e)

    def __iter__(self) -> Prefetch:
        return self

    def __next__(self) -> Any:
        item = self._q.get()
        if item is self._END:
            raise StopIteration
        if isinstance(item, BaseException):
            raise item
        return item

    def close(self) -> None:
        self._stop.set()
        while not self._q.empty():
            self._q.get_nowait()
        self._thread.join(timeout=1.0)
