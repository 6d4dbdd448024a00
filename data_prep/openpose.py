"""OpenPose JSON keypoints: readers, and the class-folder converter into shards (offline, JAX-free).

One OpenPose output directory per video holds one ``<name>_<12-digit frame>_keypoints.json``
per frame (``people[i].pose_keypoints_2d``, ``hand_left_keypoints_2d``,
``hand_right_keypoints_2d``; before OpenPose 1.3 the keys lack ``_2d``). ``read_frame`` reads
every person of one file, ``read_sequence`` the main person of one directory.

Generic datasets, one folder per class and one folder of frame files per recording::

    python -m data_prep.openpose --src ROOT --out DIR [--test_fraction 0.2 | --split_file FILE] [--seed 0]

    ROOT/<class>/<recording>/*_keypoints.json  ->  DIR/manifest.json + shards, stream
    ``openpose`` (T, 50, 3) in pixels (and ``body`` (T, K, 3) with --body), splits train/test.

See docs/OPENPOSE.md for the main-person rule, the features and the normalisation.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import json
import os
import re
import sys
from collections.abc import Sequence as SequenceABC
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import cli
from jaxgest import argtypes
from jaxgest.data.shards import DatasetWriter, RejectSample, Sample, StreamSpec, check_apart, convert, display_name
from jaxgest.data.splits import splits_by_name
from jaxgest.errors import UserError
from jaxgest.skeleton import layouts as skeleton

CONVERTER_VERSION = 1
LAYOUT_BY_COUNT = {25: "BODY_25", 18: "COCO"}
NUM_BODY = {v: k for k, v in LAYOUT_BY_COUNT.items()}
HAND = skeleton.HAND21.num_joints
_POSE_KEYS = ("pose_keypoints_2d", "pose_keypoints")
_LEFT_KEYS = ("hand_left_keypoints_2d", "hand_left_keypoints")
_RIGHT_KEYS = ("hand_right_keypoints_2d", "hand_right_keypoints")
_FRAME_RE = re.compile(r"(?:^|_)([0-9]{12})_keypoints\.json$")  # ASCII digits only
SUFFIX = "_keypoints.json"


class OpenPoseError(UserError):
    """An OpenPose file or directory that cannot be read as keypoints (the message names it)."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """Every person of one frame file, (x, y, confidence) in pixels; P may be 0."""

    body: np.ndarray  # (P, K, 3)
    left_hand: np.ndarray  # (P, 21, 3)
    right_hand: np.ndarray  # (P, 21, 3)
    layout: str | None  # 'BODY_25' or 'COCO'; None when nobody is in the frame

    @property
    def num_people(self) -> int:
        return int(self.body.shape[0])


@dataclasses.dataclass(frozen=True)
class Sequence:
    """The main person of one video: frame numbers as in the file names (gaps kept) and keypoints."""

    frames: np.ndarray  # (T,) int64
    body: np.ndarray  # (T, K, 3) float32
    left_hand: np.ndarray  # (T, 21, 3)
    right_hand: np.ndarray  # (T, 21, 3)
    layout: str
    source: str
    num_people: np.ndarray  # (T,) people in each frame file

    @property
    def missing_frames(self) -> int:
        """Frame numbers between the first and the last that have no file."""
        return int(self.frames[-1] - self.frames[0] + 1 - self.frames.size)

    def openpose(self) -> np.ndarray:
        """The (T, 50, 3) ``openpose`` stream: body 0-7, left hand, right hand."""
        return skeleton.assemble_openpose(self.body, self.left_hand, self.right_hand)

    def interpolated(self) -> Sequence:
        """The sequence on the uniform grid first..last frame, gaps filled by linear interpolation."""
        grid, body, left, right = skeleton.interpolate_missing(
            self.frames, self.body, self.left_hand, self.right_hand, keypoints=True
        )
        people = np.zeros(grid.shape, np.int64)
        people[np.searchsorted(grid, self.frames)] = self.num_people
        return dataclasses.replace(self, frames=grid, body=body, left_hand=left, right_hand=right, num_people=people)


# --------------------------------------------------------------------------- frame files


FLOAT32_MAX = float(np.finfo(np.float32).max)
MAX_FRAME_BYTES = 16 << 20  # a frame of 100 people with face and hands is < 1 MB
_NUMBERS = object()


def _json_kind(value: Any) -> str:
    """How a JSON value that is not a number reads in a message (never recursing into it)."""
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    if isinstance(value, str):
        return f"the string {json.dumps(value[:20])}"
    return "a list" if isinstance(value, list) else "an object"


def _keypoints(person: dict, keys: tuple[str, ...], path: Path, p: int) -> tuple[str | None, np.ndarray]:
    """The first of ``keys`` present in ``person`` as a flat float array (empty when absent)."""
    for key in keys:
        if key in person:
            value = person[key]
            if not isinstance(value, list):
                raise OpenPoseError(f"{path}: person {p}: {key} is not a list")
            odd = next((v for v in value if type(v) is not float and type(v) is not int), _NUMBERS)  # not bool, not "1"
            if odd is None:
                raise OpenPoseError(f"{path}: person {p}: {key} holds NaN, inf or null")
            if odd is not _NUMBERS:
                raise OpenPoseError(f"{path}: person {p}: {key} holds {_json_kind(odd)}, not a number")
            try:
                arr = np.asarray(value, dtype=np.float64)
            except OverflowError as e:  # an integer beyond float64
                raise OpenPoseError(f"{path}: person {p}: {key} holds a number beyond float32 ({e})") from e
            if not np.all(np.abs(arr) <= FLOAT32_MAX):
                raise OpenPoseError(f"{path}: person {p}: {key} holds NaN, inf or a number beyond float32")
            return key, arr
    return None, np.zeros(0)


def _hand(person: dict, keys: tuple[str, ...], path: Path, p: int) -> np.ndarray:
    key, arr = _keypoints(person, keys, path, p)
    if arr.size == 0:  # hands not run or not found: undetected
        return np.zeros((HAND, 3))
    if arr.size != 3 * HAND:
        raise OpenPoseError(f"{path}: person {p}: {key} has {arr.size} values, expected {3 * HAND} (21 keypoints x 3)")
    return arr.reshape(HAND, 3)


def read_frame(path: str | Path) -> Frame:
    """Every person in one ``*_keypoints.json``: body (P, K, 3), hands (P, 21, 3); K = 25 or 18 from the data."""
    path = Path(path)
    try:
        with cli.open_regular(path) as f:
            size = os.fstat(f.fileno()).st_size
            doc = json.load(f) if size <= MAX_FRAME_BYTES else None
    except (ValueError, RecursionError) as e:  # bad JSON or UTF-8, an over-long integer, too deep nesting
        raise OpenPoseError(f"{path}: malformed JSON: {e}") from e
    except OSError as e:
        raise OpenPoseError(f"{path}: cannot read: {e}") from e
    if size > MAX_FRAME_BYTES:
        raise OpenPoseError(
            f"{path}: {size:,} bytes; an OpenPose frame file is at most {MAX_FRAME_BYTES:,} (MAX_FRAME_BYTES)"
        )
    people = doc.get("people") if isinstance(doc, dict) else None
    if not isinstance(people, list):
        raise OpenPoseError(f"{path}: not an OpenPose keypoint file (no 'people' list)")
    bodies, lefts, rights, layout = [], [], [], None
    for p, person in enumerate(people):
        if not isinstance(person, dict):
            raise OpenPoseError(f"{path}: person {p} is not an object")
        key, pose = _keypoints(person, _POSE_KEYS, path, p)
        if key is None:
            raise OpenPoseError(f"{path}: person {p} has no pose_keypoints_2d (or pre-1.3 pose_keypoints)")
        k = pose.size // 3
        if pose.size % 3 or k not in LAYOUT_BY_COUNT:
            raise OpenPoseError(
                f"{path}: person {p}: {key} has {pose.size} values, expected 75 (BODY_25) or 54 (COCO-18)"
            )
        if layout is not None and LAYOUT_BY_COUNT[k] != layout:
            raise OpenPoseError(f"{path}: person {p} is {LAYOUT_BY_COUNT[k]} but person 0 is {layout}")
        layout = LAYOUT_BY_COUNT[k]
        bodies.append(pose.reshape(k, 3))
        lefts.append(_hand(person, _LEFT_KEYS, path, p))
        rights.append(_hand(person, _RIGHT_KEYS, path, p))
    k = NUM_BODY[layout] if layout else 0
    return Frame(
        body=np.asarray(bodies, np.float32).reshape(len(bodies), k, 3),
        left_hand=np.asarray(lefts, np.float32).reshape(len(lefts), HAND, 3),
        right_hand=np.asarray(rights, np.float32).reshape(len(rights), HAND, 3),
        layout=layout,
    )


def frame_files(directory: str | Path, *, odd: list[OpenPoseError] | None = None) -> list[tuple[int, Path]]:
    """(frame number, path) of every ``*_keypoints.json`` in ``directory``, sorted by frame number.

    A name without a frame number, or a second file of a frame number, is an ``OpenPoseError``; with
    ``odd`` (a live stream) it is appended there instead and the file left out.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise OpenPoseError(f"{directory}: not a directory")
    found: dict[int, Path] = {}

    def bad(error: OpenPoseError) -> None:
        if odd is None:
            raise error
        odd.append(error)

    for path in sorted(directory.iterdir()):
        if not path.name.endswith(SUFFIX):
            continue
        m = _FRAME_RE.search(path.name)
        if m is None:
            bad(OpenPoseError(f"{display_name(str(path))}: no 12-digit frame number before {SUFFIX}"))
            continue
        n = int(m.group(1))
        if n in found:
            bad(
                OpenPoseError(
                    f"{display_name(str(path))}: frame {n} also in {display_name(found[n].name)} "
                    "(two videos in one directory?)"
                )
            )
            continue
        found[n] = path
    if not found:
        raise OpenPoseError(f"{directory}: no *{SUFFIX} files")
    return sorted(found.items())


# --------------------------------------------------------------------------- main person


def _person_summary(body_PK3: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per person: position (P, 2), scale (P,), upper-body confidence (P,), anything detected (P,)."""
    det_PK = body_PK3[..., 2] > 0
    n_P = det_PK.sum(1)
    pos_P2 = (body_PK3[..., :2] * det_PK[..., None]).sum(1) / np.maximum(n_P, 1)[:, None]
    rs, ls = skeleton.R_SHOULDER, skeleton.L_SHOULDER
    both = det_PK[:, rs] & det_PK[:, ls]
    width = np.linalg.norm(body_PK3[:, rs, :2] - body_PK3[:, ls, :2], axis=-1)
    big = np.where(det_PK[..., None], body_PK3[..., :2], -np.inf).max(1)
    small = np.where(det_PK[..., None], body_PK3[..., :2], np.inf).min(1)
    extent = np.where(n_P > 1, np.nan_to_num(big - small, posinf=0, neginf=0).max(1), 0.0)
    scale_P = np.where(both, width, extent)
    upper_P = body_PK3[:, : skeleton.NUM_UPPER_BODY, 2].sum(1)
    return pos_P2, scale_P, upper_P, n_P > 0


MAX_TRACKED_PEOPLE = 64  # people of one frame linked into tracks: bounds the work of a crowded frame


def select_main_person(bodies: SequenceABC[np.ndarray], *, gate: float = 1.5) -> list[int | None]:
    """Index of the main person in each frame (None: not in the frame), from each frame's (P, K, 3) body.

    With at most one person per frame, that person. Otherwise people are linked frame to
    frame into tracks: each goes to the nearest free track (mean of its detected body
    keypoints) within ``gate`` x the track's scale (shoulder width, else body extent), or
    starts a new one; the main person is the track with the largest upper-body
    (keypoints 0-7) confidence summed over the sequence, the earliest on a tie. A frame of
    more than ``MAX_TRACKED_PEOPLE`` people (a crowd) tracks its most confident upper bodies.
    """
    if max((b.shape[0] for b in bodies), default=0) <= 1:
        return [0 if b.shape[0] == 1 else None for b in bodies]
    tracks: list[dict[str, Any]] = []
    for t, body_PK3 in enumerate(bodies):
        if body_PK3.shape[0] == 0:
            continue
        pos_P2, scale_P, upper_P, seen_P = _person_summary(body_PK3)
        people = np.flatnonzero(seen_P)
        if len(people) > MAX_TRACKED_PEOPLE:  # a crowd: its most confident upper bodies (the main person is one)
            people = np.sort(people[np.argsort(-upper_P[people], kind="stable")[:MAX_TRACKED_PEOPLE]])
        placed: dict[int, int] = {}
        if tracks and len(people):
            pos_J2 = np.asarray([tr["pos"] for tr in tracks], pos_P2.dtype)
            scale_J = np.asarray([tr["scale"] for tr in tracks], np.float64)
            d_PJ = np.linalg.norm(pos_P2[people, None, :] - pos_J2[None], axis=-1).astype(np.float64)
            limit_PJ = gate * np.maximum(scale_J[None], scale_P[people, None].astype(np.float64))
            pi, ji = np.nonzero((limit_PJ == 0) | (d_PJ <= limit_PJ))
            order = np.lexsort((people[pi], ji, d_PJ[pi, ji]))  # nearest first; ties: lower track, then person
            taken_tracks = set()
            for i, j in zip(pi[order].tolist(), ji[order].tolist()):
                p = int(people[i])
                if j not in taken_tracks and p not in placed:
                    taken_tracks.add(j)
                    placed[p] = j
                    if len(placed) == len(people) or len(taken_tracks) == len(tracks):
                        break
        for p in people.tolist():
            if p not in placed:
                tracks.append({"pos": pos_P2[p], "scale": 0.0, "score": 0.0, "members": {}})
                placed[p] = len(tracks) - 1
            tr = tracks[placed[p]]
            tr["pos"] = pos_P2[p]
            tr["scale"] = float(scale_P[p]) or tr["scale"]
            tr["score"] += float(upper_P[p])
            tr["members"][t] = p
    if not tracks:
        return [None] * len(bodies)
    main = max(range(len(tracks)), key=lambda j: (tracks[j]["score"], -j))
    return [tracks[main]["members"].get(t) for t in range(len(bodies))]


def read_sequence(directory: str | Path, *, gate: float = 1.5) -> Sequence:
    """The main person of one OpenPose output directory (see select_main_person); frames with nobody are zeros."""
    directory = Path(directory)
    files = frame_files(directory)
    frames = [read_frame(path) for _, path in files]
    layout, first = None, None
    for (_, path), fr in zip(files, frames):
        if fr.layout is None:
            continue
        if layout is None:
            layout, first = fr.layout, path
        elif fr.layout != layout:
            raise OpenPoseError(f"{path}: layout {fr.layout}, but {first.name} is {layout} (mixed layouts)")
    if layout is None:
        raise OpenPoseError(f"{directory}: nobody detected in any of the {len(files)} frame files")
    chosen = select_main_person([fr.body for fr in frames], gate=gate)
    if all(p is None for p in chosen):
        raise OpenPoseError(
            f"{directory}: nobody detected in any of the {len(files)} frame files (every person listed "
            "has all keypoints zero)"
        )
    t_, k = len(frames), NUM_BODY[layout]
    body = np.zeros((t_, k, 3), np.float32)
    left = np.zeros((t_, HAND, 3), np.float32)
    right = np.zeros((t_, HAND, 3), np.float32)
    for t, (fr, p) in enumerate(zip(frames, chosen)):
        if p is not None:
            body[t], left[t], right[t] = fr.body[p], fr.left_hand[p], fr.right_hand[p]
    return Sequence(
        frames=np.asarray([n for n, _ in files], np.int64),
        body=body,
        left_hand=left,
        right_hand=right,
        layout=layout,
        source=str(directory),
        num_people=np.asarray([fr.num_people for fr in frames], np.int64),
    )


# --------------------------------------------------------------------------- shared by the OpenPose-based converters


@dataclasses.dataclass(frozen=True)
class Recording:
    """One item to convert: a sample id, its keypoint directory, label and extra metadata."""

    id: str
    directory: str
    label: int
    meta: tuple[tuple[str, Any], ...] = ()


def recording_id(rec: Recording) -> str:
    return rec.id


def streams_for(body_layout: str | None) -> dict[str, StreamSpec]:
    """Streams the OpenPose-based converters write: ``openpose``, and ``body`` when a layout is given."""
    streams = {"openpose": StreamSpec((skeleton.NUM_ONLINE_KEYPOINTS, 3))}
    if body_layout is not None:
        streams["body"] = StreamSpec((NUM_BODY[body_layout], 3))
    return streams


# --interpolate fills a recording's gaps up to max(MAX_FILL_FLOOR, MAX_FILL x its frame files) frames in all
MAX_FILL = 4
MAX_FILL_FLOOR = 1000


def recording_sample(rec: Recording, *, body_layout: str | None = None, interpolate: bool = False) -> Sample:
    """Read one recording into a Sample (raw pixels + confidence); bad input raises for the rejected list."""
    if not Path(rec.directory).is_dir():
        raise RejectSample(f"no keypoint directory {rec.directory}")
    seq = read_sequence(rec.directory)
    if body_layout is not None and seq.layout != body_layout:
        raise RejectSample(f"{rec.directory}: layout {seq.layout}, but --body asks for {body_layout}")
    meta = {
        "source": seq.source,
        "layout": seq.layout,
        "num_files": int(seq.frames.size),
        "frames_first": int(seq.frames[0]),
        "frames_last": int(seq.frames[-1]),
        "missing_frames": seq.missing_frames,
        "max_people": int(seq.num_people.max()),
        "interpolated": int(interpolate),
    }
    if interpolate:
        span = int(seq.frames[-1] - seq.frames[0] + 1)
        if span > max(MAX_FILL_FLOOR, MAX_FILL * seq.frames.size):
            raise RejectSample(
                f"{rec.directory}: frames {seq.frames[0]}..{seq.frames[-1]} in {seq.frames.size} files: "
                f"--interpolate would make {span:,} frames, more than max({MAX_FILL_FLOOR}, {MAX_FILL} x "
                "the files) (MAX_FILL): a frame number out of place?"
            )
        seq = seq.interpolated()
    streams = {"openpose": seq.openpose()}
    if body_layout is not None:
        streams["body"] = seq.body
    meta.update(dict(rec.meta))
    return Sample(id=rec.id, label=rec.label, streams=streams, meta=meta)


def items_digest(items: SequenceABC[Recording]) -> str:
    """sha256 of the item list (ids, labels; the root directory is fingerprinted apart, resolved)."""
    h = hashlib.sha256()
    for rec in items:
        h.update(f"{rec.id}\t{rec.label}\n".encode("utf-8", "surrogateescape"))  # a name need not be UTF-8
    return h.hexdigest()


def convert_recordings(
    items: SequenceABC[Recording],
    out: str | Path,
    *,
    name: str,
    classes: SequenceABC[str],
    fingerprint: dict[str, Any],
    splits: Any,
    body_layout: str | None = None,
    interpolate: bool = False,
    workers: int = 1,
    shard_size: int = 1000,
    extra_rejected: SequenceABC[dict[str, str]] = (),
    info: dict[str, Any] | None = None,
    progress: bool = True,
    command: list[str] | None = None,
    desc: str = "openpose",
    sources: dict[str, str | Path] | None = None,
) -> dict[str, Any]:
    """Recordings -> a shard dataset (``openpose`` stream, ``body`` with ``body_layout``); returns the manifest.

    ``fingerprint`` names the source; the converter version, the recordings' digest and the
    reading options are added, so a resumed run must match all of them.
    """
    writer = DatasetWriter(
        out,
        name=name,
        classes=list(classes),
        streams=streams_for(body_layout),
        command=command,
        sources=sources,
        fingerprint={
            **fingerprint,
            "version": CONVERTER_VERSION,
            "items": items_digest(items),
            "body": body_layout,
            "interpolate": interpolate,
        },
    )
    fn = functools.partial(recording_sample, body_layout=body_layout, interpolate=interpolate)
    return convert(
        items,
        fn,
        writer,
        splits=splits,
        item_id=recording_id,
        shard_size=shard_size,
        workers=workers,
        extra_rejected=extra_rejected,
        info=info,
        progress=progress,
        desc=desc,
        frame_range=True,
    )


def add_common_args(ap: argparse.ArgumentParser) -> None:
    """Arguments shared by the OpenPose-based CLIs."""
    ap.add_argument(
        "--out", required=True, metavar="DIR", help="output dataset directory (created; re-running resumes)"
    )
    ap.add_argument(
        "--body",
        nargs="?",
        const="BODY_25",
        choices=sorted(NUM_BODY),
        default=None,
        help="also write the full body stream (T, K, 3) in this layout (default BODY_25); "
        "sequences in another layout are rejected",
    )
    ap.add_argument(
        "--interpolate",
        action="store_true",
        help="fill missing frame numbers by linear interpolation (uniform time grid); off by default",
    )
    ap.add_argument(
        "--workers",
        type=argtypes.positive_int,
        default=1,
        metavar="N",
        help="parallel reader processes (default %(default)s)",
    )
    ap.add_argument(
        "--shard_size",
        type=argtypes.positive_int,
        default=1000,
        metavar="N",
        help="recordings per shard (default %(default)s)",
    )
    ap.add_argument("--no_progress", action="store_true", help="no progress bar")


# --------------------------------------------------------------------------- class-folder datasets


def find_recordings(src: str | Path) -> tuple[list[str], list[Recording]]:
    """Classes (sorted folder names) and recordings (``<class>/<recording>``) under ``src``."""
    src = Path(src)
    if not src.is_dir():
        raise OpenPoseError(f"{src}: not a directory")
    classes = sorted(p.name for p in src.iterdir() if p.is_dir() and not p.name.startswith("."))
    items = []
    for label, name in enumerate(classes):
        if display_name(name) != name:  # a class name goes into the manifest: it must be text
            raise OpenPoseError(f"{src / display_name(name)}: class folder name is not valid UTF-8; rename it")
        try:
            recordings = sorted(p for p in (src / name).iterdir() if p.is_dir() and not p.name.startswith("."))
        except OSError as e:
            raise OpenPoseError(f"{src / name}: cannot list the class folder: {e.strerror}") from e
        for rec in recordings:
            items.append(Recording(id=f"{name}/{rec.name}", directory=str(rec), label=label))
    if not items:
        raise OpenPoseError(f"{src}: no <class>/<recording>/ folders")
    return classes, items


def read_split_file(path: str | Path, ids: SequenceABC[str]) -> dict[str, list[str]]:
    """Splits from lines ``<class>/<recording> <split>``; every recording must be named exactly once."""
    path = Path(path)
    known, assigned = set(ids), {}
    for n, line in enumerate(cli.read_text(path, OpenPoseError).splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 2:
            raise OpenPoseError(f"{path}:{n}: expected '<class>/<recording> <split>', got {line!r}")
        rid, split = parts
        if rid not in known:
            raise OpenPoseError(f"{path}:{n}: unknown recording {rid!r}")
        if rid in assigned:
            raise OpenPoseError(f"{path}:{n}: {rid!r} already in split {assigned[rid]!r}")
        assigned[rid] = split
    missing = [i for i in ids if i not in assigned]
    if missing:
        raise OpenPoseError(f"{path}: no split for {len(missing)} recordings, e.g. {missing[:3]}")
    return splits_by_name(ids, [assigned[i] for i in ids])


def convert_folders(
    src: str | Path,
    out: str | Path,
    *,
    test_fraction: float = 0.2,
    split_file: str | Path | None = None,
    seed: int = 0,
    body_layout: str | None = None,
    interpolate: bool = False,
    workers: int = 1,
    shard_size: int = 1000,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict[str, Any]:
    """Convert ``src/<class>/<recording>/`` OpenPose folders into a shard dataset; returns the manifest."""
    check_apart(out, {"--src": src})  # before listing: the output would be read as a class
    classes, items = find_recordings(src)
    ids = [r.id for r in items]
    if split_file is not None:
        splits: Any = read_split_file(split_file, ids)
        split_rule = {"split_file": str(Path(split_file).resolve())}

        def split_fn(records: list[dict[str, Any]]) -> dict[str, list[str]]:
            done = {r["id"] for r in records}
            return {k: [i for i in v if i in done] for k, v in splits.items()}
    else:
        split_rule, split_fn = cli.holdout_splits(
            out, items, classes, test_fraction, seed, "name the test recordings with --split_file"
        )

    return convert_recordings(
        items,
        out,
        name=Path(src).resolve().name,
        classes=classes,
        fingerprint={"converter": "openpose-folders", "src": str(Path(src).resolve()), **split_rule},
        splits=split_fn,
        body_layout=body_layout,
        interpolate=interpolate,
        workers=workers,
        shard_size=shard_size,
        info={"source": "openpose class folders", **split_rule},
        progress=progress,
        command=command,
        desc="openpose",
        sources={"--src": src, **({"--split_file": split_file} if split_file is not None else {})},
    )


def main(argv: list[str] | None = None) -> int:
    ap = cli.parser(
        "data_prep.openpose",
        "Convert OpenPose keypoints, one folder per class and one subfolder of "
        "*_keypoints.json per recording, into a jaxgest shard dataset.",
    )
    ap.add_argument("--src", required=True, metavar="ROOT", help="ROOT with ROOT/<class>/<recording>/*_keypoints.json")
    group = ap.add_mutually_exclusive_group()
    group.add_argument(
        "--test_fraction",
        type=argtypes.fraction,
        default=0.2,
        metavar="F",
        help="fraction of each class's recordings for split 'test', the rest 'train' (seeded; default %(default)s)",
    )
    group.add_argument(
        "--split_file",
        metavar="FILE",
        help="lines '<class>/<recording> <split>' naming every recording (instead of --test_fraction)",
    )
    ap.add_argument(
        "--seed", type=argtypes.seed, default=0, help="seed of the --test_fraction split (default %(default)s)"
    )
    add_common_args(ap)
    args = ap.parse_args(argv)
    return cli.run_converter(
        lambda: convert_folders(
            args.src,
            args.out,
            test_fraction=args.test_fraction,
            split_file=args.split_file,
            seed=args.seed,
            body_layout=args.body,
            interpolate=args.interpolate,
            workers=args.workers,
            shard_size=args.shard_size,
            progress=not args.no_progress,
            command=cli.command("data_prep.openpose", argv),
        ),
        args.out,
    )


if __name__ == "__main__":
    sys.exit(main())
