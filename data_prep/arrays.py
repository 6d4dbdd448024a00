"""Custom datasets from arrays in one ``.npz`` into shards (offline, JAX-free).

    python -m data_prep.arrays --npz FILE --out DIR [--test_fraction F] [--seed S] [--name NAME]

Keys of the ``.npz`` (N samples, padded to T frames):

    x         (N, T, ...) float   per-frame values of any shape, e.g. (N, T, 20, 3) joints x xyz
    y         (N,) int or str     labels 0..K-1, or class names (strings: the classes are the
                                  sorted distinct names, or 'classes' in its order)
    lengths   (N,) int, optional  valid frames per sample (1..T); the padding is not stored
    split     (N,) str, optional  split name per sample; without it --test_fraction holds out a
                                  seeded, per-class test split (without both, all go to 'train',
                                  with a warning: training needs a test split)
    classes   (K,) str, optional  class names (default '0'..'K-1' with K = max(y) + 1, or the
                                  sorted names of string labels)
    ids       (N,) str, optional  unique sample ids (default the row number)
    meta_<f>  (N,) int/float/str  optional per-sample metadata field <f> (e.g. meta_subject)
    rejected_ids, rejected_reasons (R,) str, optional: samples the producer dropped, copied
                                  into the manifest's rejected list

Output: stream ``x`` with per-frame shape x.shape[2:], float32, ragged by ``lengths``; the
manifest's ``info.frames`` is [shortest, longest] length (the training CLI's default T is the longest).
Disagreeing shapes, labels outside the classes, inf inside the valid frames and unknown keys are
errors naming the key. docs/OPENPOSE.md shows MSR Action3D as a worked example.

Undetected points (keypoints as they come from a pose estimator or a motion-capture rig). When x's
last axis holds points ((N, T, J, D) or (N, T, M, J, D) with D = 2 or 3):

    --missing nan    (default) a point with a NaN coordinate is undetected; in 2D an exact (0, 0)
                     point is too (OpenPose's mark, and the shard format's rule for 2D)
    --missing zero   also a 3D point exactly at (0, 0, 0)
    --missing none   NaN is an error, as for any other value
    --confidence auto  (default) a last axis of 3 whose third value lies in [0, 1] in every point,
                     while x and y span more than 10 (pixels), is (x, y, confidence); last: the
                     last value is a confidence whatever its range; none: every value is a coordinate

A 2D undetected point is stored as exactly (0, 0): the normalisation, augmentation, bones and motion
then ignore it (a missed wrist does not drag the centre to the image corner). A 3D undetected point
is filled by linear interpolation between the same joint's nearest detected frames (held at the
ends; a joint never detected in the sample takes its body's mean detected point of that frame);
a body frame with no detected point stays all zero (an absent body). The per-point confidence is
stored beside, as stream ``x_conf`` (x.shape[2:-1], float32: the given confidence, or 1 for a
detected point; 0 for an undetected one), named in ``info.confidence``; training reads ``x``.
Feature vectors that are not points ((N, T, F)): a NaN value is missing and stored as 0 (with
--missing none: an error). The converter prints how many points were undetected.
"""

from __future__ import annotations

import collections
import hashlib
import sys
import warnings
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import cli
from jaxgest import argtypes
from jaxgest.data.format import sha256_file
from jaxgest.data.shards import DatasetWriter, Sample, StreamSpec, convert
from jaxgest.data.splits import holdout_split, splits_by_name
from jaxgest.errors import DatasetWarning, UserError

CONVERTER_VERSION = 1
KEYS = ("x", "y", "lengths", "split", "classes", "ids", "rejected_ids", "rejected_reasons")


class ArraysError(UserError):
    """A custom-arrays ``.npz`` with a missing, mis-shaped or invalid key (the message names file and key)."""


MISSING = ("nan", "zero", "none")  # --missing: what marks an undetected point (module docstring)
CONFIDENCE = ("auto", "last", "none")  # --confidence: whether x's last value per point is a confidence
CONF_STREAM = "x_conf"  # the per-point confidence stream, beside 'x'
PIXEL_SPAN = (
    10.0  # auto: x and y spanning more than this (pixels, not metres or [0, 1] units) beside a [0, 1] third value
)
MAX_UNNAMED_CLASSES = 10_000  # without 'classes', K = max(y) + 1 names '0'..'K-1' are made up: beyond this, a mistake


def _strings(path: Path, key: str, a: np.ndarray, n: int) -> list[str]:
    if a.shape != (n,) or a.dtype.kind not in "US":
        raise ArraysError(f"{path}: '{key}' must be ({n},) strings, got {a.dtype} {a.shape}")
    if a.dtype.kind == "S":  # bytes: decoded, never stored as "b'...'"
        try:
            return [bytes(v).decode("utf-8") for v in a]
        except UnicodeDecodeError as e:
            raise ArraysError(f"{path}: '{key}' holds bytes that are not UTF-8 text ({e})") from e
    return [str(v) for v in a]


def _kind_of_file(path: Path) -> str | None:
    """None for a zip (an .npz); else what the file looks like, for the message."""
    try:
        with cli.open_regular(path) as f:
            head = f.read(8)
    except OSError:
        return None  # np.load says why
    if head.startswith(b"PK"):
        return None
    if head.startswith(b"\x93NUMPY"):
        return "a single .npy array, not an .npz archive with the keys x, y, ..."
    if not head:
        return "not a readable .npz: the file is empty"
    return f"not a readable .npz: it starts with {head!r} (a text file? an .npz is a zip archive)"


# The arrays of an .npz may take max(MAX_ARRAY_FLOOR_BYTES, MAX_EXPANSION x the file's size) bytes once loaded:
# skeleton values compress a few times at most, zero padding more; a file that claims more (a compressed
# run of zeros, a forged header) is refused before anything that size is allocated.
MAX_ARRAY_FLOOR_BYTES = 256 << 20
MAX_EXPANSION = 64


def _check_sizes(path: Path) -> None:
    """Each member's declared shape and dtype (its .npy header) against the budget above; an ArraysError if over."""
    try:
        size = path.stat().st_size
        with zipfile.ZipFile(path) as z:
            declared = []
            for info in z.infolist():
                with z.open(info) as f:
                    version = np.lib.format.read_magic(f)
                    shape, _, dtype = (
                        np.lib.format.read_array_header_1_0(f)
                        if version == (1, 0)
                        else np.lib.format.read_array_header_2_0(f)
                    )
                key = info.filename.removesuffix(".npy")
                declared.append((int(np.prod(shape, dtype=object)) * dtype.itemsize, key, shape, dtype))
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error):
        return  # np.load says what is wrong with it
    budget = max(MAX_ARRAY_FLOOR_BYTES, MAX_EXPANSION * size)
    total = sum(d[0] for d in declared)
    if total > budget:
        nbytes, key, shape, dtype = max(declared)
        raise ArraysError(
            f"{path}: its arrays declare {total / 2**20:,.0f} MB ('{key}' {shape} {dtype}: "
            f"{nbytes / 2**20:,.0f} MB) for a {size / 2**20:,.2f} MB file, more than "
            f"max({MAX_ARRAY_FLOOR_BYTES >> 20} MB, {MAX_EXPANSION} x the file) (MAX_EXPANSION): "
            "a forged header or a file of zeros? not loaded"
        )


def load_arrays(path: str | Path, *, missing: str = "nan", confidence: str = "auto") -> dict[str, Any]:
    """Read and validate a custom-arrays ``.npz``; returns plain, checked fields (undetected points as in the
    module docstring: ``x`` cleaned, ``conf`` the per-point confidence or None, ``undetected`` a count record)."""
    path = Path(path)
    if missing not in MISSING:
        raise ArraysError(f"missing must be one of {', '.join(MISSING)}, got {missing!r}")
    if confidence not in CONFIDENCE:
        raise ArraysError(f"confidence must be one of {', '.join(CONFIDENCE)}, got {confidence!r}")
    kind = _kind_of_file(path)
    if kind is not None:
        raise ArraysError(f"{path}: {kind}")
    _check_sizes(path)
    try:
        loaded = np.load(path, allow_pickle=False)
        if isinstance(loaded, np.lib.npyio.NpzFile):
            with loaded as z:
                raw = {k: z[k] for k in z.files}
        else:
            raw = None  # a .npy file: one array
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, zlib.error) as e:
        raise ArraysError(f"{path}: not a readable .npz without pickled objects: {e}") from e
    if raw is None:
        raise ArraysError(f"{path}: a single .npy array, not an .npz archive with the keys x, y, ...")
    unknown = [k for k in raw if k not in KEYS and not (k.startswith("meta_") and len(k) > 5)]
    if unknown:
        raise ArraysError(f"{path}: unknown keys {unknown}; allowed: {', '.join(KEYS)}, meta_<field>")
    for key in ("x", "y"):
        if key not in raw:
            raise ArraysError(f"{path}: missing key '{key}'")
    x = raw["x"]
    if x.dtype.kind not in "fiu" or x.ndim < 2:
        raise ArraysError(f"{path}: 'x' must be a numeric (N, T, ...) array, got {x.dtype} {x.shape}")
    n, t = x.shape[:2]
    if n == 0 or t == 0:
        raise ArraysError(f"{path}: 'x' {x.shape} holds no samples or no frames")
    if 0 in x.shape[2:]:
        raise ArraysError(f"{path}: 'x' {x.shape} has a per-frame axis of size 0 (no values per frame)")
    y = raw["y"]
    if y.shape != (n,) or y.dtype.kind not in "iuUS":
        raise ArraysError(
            f"{path}: 'y' must be ({n},) integers or class names to match 'x' {x.shape}, got {y.dtype} {y.shape}"
        )
    names = _strings(path, "y", y, n) if y.dtype.kind in "US" else None
    if names is not None and any(not v for v in names):
        raise ArraysError(f"{path}: 'y'[{names.index('')}] is an empty class name")
    if "lengths" in raw:
        lengths = raw["lengths"]
        if lengths.shape != (n,) or lengths.dtype.kind not in "iu":
            raise ArraysError(f"{path}: 'lengths' must be ({n},) integers, got {lengths.dtype} {lengths.shape}")
        bad = np.flatnonzero((lengths < 1) | (lengths > t))
        if bad.size:
            raise ArraysError(f"{path}: 'lengths'[{bad[0]}] = {lengths[bad[0]]} outside 1..{t} (the T of 'x')")
    else:
        lengths = np.full(n, t, np.int64)
    if "classes" in raw:
        c = raw["classes"]
        if c.ndim != 1 or c.size == 0 or c.dtype.kind not in "US":
            raise ArraysError(f"{path}: 'classes' must be (K,) strings, got {c.dtype} {c.shape}")
        classes = _strings(path, "classes", c, c.size)
        if len(set(classes)) != len(classes):
            raise ArraysError(f"{path}: 'classes' has duplicate names")
    elif names is not None:
        classes = sorted(set(names))
    else:
        if int(y.max()) >= MAX_UNNAMED_CLASSES:
            raise ArraysError(
                f"{path}: 'y' has label {int(y.max())} but no 'classes' key: that makes "
                f"{int(y.max()) + 1:,} classes; give 'classes' (names) or labels 0..K-1 "
                f"(at most {MAX_UNNAMED_CLASSES:,} without names)"
            )
        classes = [str(k) for k in range(max(int(y.max()), 0) + 1)]
    if names is not None:  # class names -> their index among the classes
        index = {c: k for k, c in enumerate(classes)}
        unknown = [v for v in names if v not in index]
        if unknown:
            raise ArraysError(
                f"{path}: 'y' names {len(set(unknown))} class(es) not in 'classes', e.g. {sorted(set(unknown))[:3]}"
            )
        y = np.asarray([index[v] for v in names], np.int64)
    bad = np.flatnonzero((y < 0) | (y >= len(classes)))
    if bad.size:
        raise ArraysError(f"{path}: 'y'[{bad[0]}] = {y[bad[0]]} outside the classes 0..{len(classes) - 1}")
    ids = (
        _strings(path, "ids", raw["ids"], n) if "ids" in raw else [f"{i:0{len(str(max(n - 1, 0)))}d}" for i in range(n)]
    )
    if len(set(ids)) != n:
        dup = sorted(i for i, c in collections.Counter(ids).items() if c > 1)[:3]
        raise ArraysError(f"{path}: 'ids' not unique, e.g. {dup}")
    split = _strings(path, "split", raw["split"], n) if "split" in raw else None
    if split is not None and any(not s for s in split):
        raise ArraysError(f"{path}: 'split' has empty names")
    valid_NT = np.arange(t)[None, :] < lengths[:, None]
    with np.errstate(over="ignore"):  # values beyond float32 become inf and are reported below
        x32 = x.astype(np.float32, copy=False)
    flat = x32.reshape(n, t, -1)
    allowed = np.isnan(flat) if missing != "none" else np.zeros(flat.shape, bool)  # NaN marks undetected
    bad_NT = ~(np.isfinite(flat) | allowed).all(-1) & valid_NT  # padding may hold anything
    bad = np.flatnonzero(bad_NT.any(1))
    if bad.size:
        i = int(bad[0])
        frame = int(np.flatnonzero(bad_NT[i])[0])
        what = "NaN or inf" if missing == "none" else "inf"
        raise ArraysError(
            f"{path}: 'x' has {what} (as float32) in sample {i} ({ids[i]!r}) frame {frame}"
            f" and {bad.size - 1} more samples"
        )
    x32, conf, undetected = _undetected_points(path, x32, valid_NT, missing, confidence)
    meta = {}
    for key in sorted(k for k in raw if k.startswith("meta_")):
        a = raw[key]
        if a.shape != (n,) or a.dtype.kind not in "biufUS":
            raise ArraysError(f"{path}: '{key}' must be ({n},) numbers or strings, got {a.dtype} {a.shape}")
        meta[key[5:]] = a.tolist()
    if "index" in meta:
        raise ArraysError(f"{path}: 'meta_index' is reserved (the converter writes each sample's row)")
    rejected = []
    if "rejected_ids" in raw or "rejected_reasons" in raw:
        if "rejected_ids" not in raw or "rejected_reasons" not in raw:
            raise ArraysError(f"{path}: 'rejected_ids' and 'rejected_reasons' go together")
        r = len(raw["rejected_ids"]) if raw["rejected_ids"].ndim == 1 else -1
        rej_ids = _strings(path, "rejected_ids", raw["rejected_ids"], r)
        reasons = _strings(path, "rejected_reasons", raw["rejected_reasons"], r)
        rejected = [{"id": i, "reason": why} for i, why in zip(rej_ids, reasons)]
    return {
        "x": x32,
        "conf": conf,
        "undetected": undetected,
        "y": y.astype(np.int64),
        "lengths": lengths.astype(np.int64),
        "classes": classes,
        "ids": ids,
        "split": split,
        "meta": meta,
        "rejected": rejected,
    }


# --------------------------------------------------------------------------- undetected points


def _has_confidence(x: np.ndarray, valid_NT: np.ndarray, confidence: str) -> bool:
    """Whether x's last axis is (x, y, confidence): --confidence last, or auto's pixel rule (module docstring)."""
    if confidence != "auto" or x.ndim < 4 or x.shape[-1] != 3:
        return confidence == "last"
    v = x[valid_NT].reshape(-1, 3)
    v = v[np.isfinite(v).all(-1)]
    if not v.size:
        return False
    c = v[:, 2]
    span = np.ptp(v[:, :2], axis=0).max()
    return bool(c.min() >= 0.0 and c.max() <= 1.0 and span > PIXEL_SPAN)


def _fill_3d(x_TPD: np.ndarray, ok_TP: np.ndarray) -> np.ndarray:
    """Undetected 3D points of one sample's (T, P, D) filled in time per point (module docstring)."""
    out = np.where(ok_TP[..., None], x_TPD, 0.0)
    t = np.arange(x_TPD.shape[0])
    for p in range(x_TPD.shape[1]):
        seen = ok_TP[:, p]
        if seen.all() or not seen.any():
            continue
        for d in range(x_TPD.shape[2]):
            out[~seen, p, d] = np.interp(t[~seen], t[seen], x_TPD[seen, p, d])
    return out


def _undetected_points(
    path: Path, x: np.ndarray, valid_NT: np.ndarray, missing: str, confidence: str
) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]]:
    """(x cleaned, per-point confidence or None, counts) under the module docstring's rules."""
    n, t = x.shape[:2]
    with_conf = _has_confidence(x, valid_NT, confidence)
    if with_conf and (x.ndim not in (4, 5) or x.shape[-1] not in (3, 4)):
        raise ArraysError(
            f"{path}: --confidence last needs points (N, T, ..., J, D + 1) with D = 2 or 3, got 'x' {x.shape}"
        )
    pts = x[..., :-1] if with_conf else x
    if pts.ndim not in (4, 5) or pts.shape[-1] not in (2, 3):  # feature vectors: a NaN is a missing value, stored as 0
        nan = np.isnan(x) & valid_NT.reshape(n, t, *([1] * (x.ndim - 2)))
        return np.nan_to_num(x, nan=0.0), None, {"values": int(nan.sum()), "of": int(valid_NT.sum() * x[0, 0].size)}
    d = pts.shape[-1]
    bodies = pts.shape[2:-2] if pts.ndim == 5 else ()
    nan_P = np.isnan(pts).any(-1)
    conf = np.nan_to_num(x[..., -1], nan=0.0) if with_conf else None
    zero_P = (pts == 0).all(-1) & ~nan_P
    undetected = nan_P | (zero_P if d == 2 or missing == "zero" else False)
    if conf is not None:
        undetected |= conf <= 0.0
    counts = {
        "points": int((undetected & valid_NT[(...,) + (None,) * (undetected.ndim - 2)]).sum()),
        "nan": int((nan_P & valid_NT[(...,) + (None,) * (nan_P.ndim - 2)]).sum()),
        "of": int(valid_NT.sum() * int(np.prod(pts.shape[2:-1]))),
        "confidence_given": with_conf,
    }
    out = np.where(undetected[..., None], 0.0, np.nan_to_num(pts, nan=0.0)).astype(np.float32)
    if d == 3 and undetected.any():
        shape = out.shape
        flat = out.reshape(n, t, -1, 3) if not bodies else out.reshape(n, t, bodies[0], -1, 3)
        ok = ~undetected.reshape(flat.shape[:-1])
        for i in np.flatnonzero(undetected.reshape(n, -1).any(1)):
            vt = valid_NT[i]
            groups = (
                [(flat[i, vt], ok[i, vt])] if not bodies else [(flat[i, vt, m], ok[i, vt, m]) for m in range(bodies[0])]
            )
            filled = []
            for x_TPD, ok_TP in groups:
                f = _fill_3d(x_TPD, ok_TP)
                body_T = ok_TP.any(1)  # a body frame with a detected point; else it stays absent (all zero)
                never = ~ok_TP.any(0)
                if never.any():
                    mean_TD = (x_TPD * ok_TP[..., None]).sum(1) / np.maximum(ok_TP.sum(1), 1)[:, None]
                    f[:, never] = mean_TD[:, None, :]
                filled.append(np.where(body_T[:, None, None], f, 0.0))
            block = np.stack(filled, 1) if bodies else filled[0]
            flat[i, vt] = block
        out = flat.reshape(shape)
    if conf is None:
        if not counts["points"]:  # every point detected and no confidence given: nothing to store beside x
            return out, None, counts
        conf = (~undetected).astype(np.float32)
    conf = np.where(undetected, 0.0, conf).astype(np.float32)
    return out, conf, counts


def _row_sample(index: int, data: dict[str, Any]) -> Sample:
    meta = {k: v[index] for k, v in data["meta"].items()}
    meta["index"] = index
    n_t = data["lengths"][index]
    streams = {"x": data["x"][index, :n_t]}
    if data["conf"] is not None:
        streams[CONF_STREAM] = data["conf"][index, :n_t]
    return Sample(id=data["ids"][index], label=int(data["y"][index]), streams=streams, meta=meta)


def _report_undetected(npz: Path, counts: dict[str, Any]) -> None:
    """One line on stderr: how many points (or values) were undetected, and what was taken as a confidence."""
    if "values" in counts:
        if counts["values"]:
            print(
                f"{npz}: {counts['values']:,} of {counts['of']:,} values are NaN: stored as 0 (missing)",
                file=sys.stderr,
            )
        return
    if not counts["points"] and not counts["confidence_given"]:
        return
    conf = "the last value of each point taken as its confidence; " if counts["confidence_given"] else ""
    print(
        f"{npz}: {conf}{counts['points']:,} of {counts['of']:,} points undetected ({counts['nan']:,} NaN); "
        f"confidences in stream {CONF_STREAM!r}",
        file=sys.stderr,
    )


def convert_arrays(
    npz: str | Path,
    out: str | Path,
    *,
    test_fraction: float | None = None,
    seed: int = 0,
    name: str | None = None,
    shard_size: int = 4096,
    progress: bool = True,
    command: list[str] | None = None,
    missing: str = "nan",
    confidence: str = "auto",
) -> dict[str, Any]:
    """Convert a custom-arrays ``.npz`` (see the module docstring) into a shard dataset; returns the manifest."""
    npz = Path(npz)
    data = load_arrays(npz, missing=missing, confidence=confidence)
    _report_undetected(npz, data["undetected"])
    ids = data["ids"]
    if data["split"] is not None:
        if test_fraction is not None:
            raise ArraysError(f"{npz}: has 'split'; --test_fraction applies only without it")
        splits = dict(sorted(splits_by_name(ids, data["split"]).items()))
    elif test_fraction:
        splits = holdout_split(ids, data["y"].tolist(), test_fraction, seed)
        cli.warn_unheld_classes(
            out, splits, dict(zip(ids, data["y"].tolist())), data["classes"], test_fraction, "give a 'split' key"
        )
    else:
        splits = {"train": list(ids)}
        warnings.warn(
            f"{out}: all {len(ids)} samples are in split 'train' ({npz} has no 'split' key and no --test_fraction "
            "was given), and training needs a test split: convert again into a new --out with --test_fraction "
            "0.2 (a seeded hold-out per class) or add a 'split' key",
            DatasetWarning,
            stacklevel=2,
        )
    writer = DatasetWriter(
        out,
        name=name or npz.stem,
        classes=data["classes"],
        streams={
            "x": StreamSpec(tuple(int(s) for s in data["x"].shape[2:])),
            **(
                {CONF_STREAM: StreamSpec(tuple(int(s) for s in data["conf"].shape[2:]))}
                if data["conf"] is not None
                else {}
            ),
        },
        fingerprint={
            "converter": "arrays",
            "version": CONVERTER_VERSION,
            "npz": str(npz.resolve()),
            "sha256": sha256_file(npz),
            "test_fraction": test_fraction,
            "seed": seed,
            "missing": missing,
            "confidence": confidence,
        },
        command=command,
        sources={"--npz": npz},
    )
    digest = hashlib.sha256("\n".join(ids).encode()).hexdigest()[:16]
    rows = list(range(len(ids)))
    return convert(
        rows,
        lambda i: _row_sample(i, data),
        writer,
        splits=splits,
        item_id=lambda i: ids[i],
        shard_size=shard_size,
        workers=1,
        extra_rejected=data["rejected"],
        info={
            "source": str(npz),
            "ids_sha256_16": digest,
            "test_fraction": test_fraction,
            "seed": seed,
            # shortest and longest sample: training pads/crops to the longest unless --frames says otherwise
            "frames": [int(data["lengths"].min()), int(data["lengths"].max())],
            "undetected": data["undetected"],
            **({"confidence": {"x": CONF_STREAM}} if data["conf"] is not None else {}),
        },
        progress=progress,
        desc="arrays",
    )


def main(argv: list[str] | None = None) -> int:
    ap = cli.parser(
        "data_prep.arrays",
        "Convert a custom skeleton dataset given as arrays in one .npz (x, y as integers or class names, optional "
        "lengths / split / classes / ids / meta_<field>) into a jaxgest shard dataset.",
    )
    ap.add_argument(
        "--npz",
        required=True,
        metavar="FILE",
        help="the .npz: x (N, T, ...), y (N,) and optional lengths, split, classes, ids, meta_<field>, "
        "rejected_ids/rejected_reasons (see docs/OPENPOSE.md)",
    )
    ap.add_argument(
        "--out", required=True, metavar="DIR", help="output dataset directory (created; re-running resumes)"
    )
    ap.add_argument(
        "--test_fraction",
        type=argtypes.fraction,
        default=None,
        metavar="F",
        help="without a 'split' key: fraction of each class held out as split 'test' (seeded; "
        "default: none, all samples in split 'train', with a warning)",
    )
    ap.add_argument(
        "--seed", type=argtypes.seed, default=0, help="seed of the --test_fraction split (default %(default)s)"
    )
    ap.add_argument("--name", help="dataset name in the manifest (default: the .npz file's stem)")
    ap.add_argument(
        "--shard_size",
        type=argtypes.positive_int,
        default=4096,
        metavar="N",
        help="samples per shard (default %(default)s)",
    )
    ap.add_argument(
        "--missing",
        choices=MISSING,
        default="nan",
        help="what marks an undetected point: nan (a NaN coordinate; in 2D also an exact (0, 0) point), "
        "zero (also a 3D point at exactly (0, 0, 0)), none (NaN is an error) (default %(default)s)",
    )
    ap.add_argument(
        "--confidence",
        choices=CONFIDENCE,
        default="auto",
        help="whether each point's last value is a confidence: auto (a third value in [0, 1] beside x, y "
        "spanning more than 10 pixels), last, none (default %(default)s)",
    )
    ap.add_argument("--no_progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    return cli.run_converter(
        lambda: convert_arrays(
            args.npz,
            args.out,
            test_fraction=args.test_fraction,
            seed=args.seed,
            name=args.name,
            shard_size=args.shard_size,
            progress=not args.no_progress,
            command=cli.command("data_prep.arrays", argv),
            missing=args.missing,
            confidence=args.confidence,
        ),
        args.out,
    )


if __name__ == "__main__":
    sys.exit(main())
