"""Labelled videos -> a shard dataset of MediaPipe keypoints in the OpenPose layouts (offline, JAX-free).

    python -m data_prep.videos --src ROOT --out DIR                 # ROOT/<class>/<video>.mp4 (any OpenCV format)
    python -m data_prep.videos --list videos.csv --out DIR          # lines path,label[,subject]
    python -m data_prep.videos --src ROOT --out DIR --write_json JSON_DIR   # and OpenPose-style JSON per frame

    -> DIR/manifest.json + shards: stream ``openpose`` (T, 50, 3) in pixels (body keypoints 0-7 and both
       hands, (x, y, confidence), 0 for undetected), ``body`` (T, 25, 3) BODY_25 with --body; splits
       train / test (--test_fraction per class, or --test_subjects with a subject column).

The keypoints are MediaPipe holistic's (``jaxgest.pose``, ``pip install -e '.[video]'``), mapped onto
OpenPose's layouts, so a dataset from videos trains the same models as one from OpenPose JSON (and a
model trained on OpenPose data runs on it). Re-running resumes (finished shards are kept); a video
that cannot be opened or has no frames is rejected with its reason and the run goes on; a progress
bar counts videos. Each sample records its frame range (``frames_first``, ``frames_last``), its
size and rate, and how many frames had a body and both hands. See docs/CAMERA.md.
"""

from __future__ import annotations

import csv
import functools
import hashlib
import itertools
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import cli
from data_prep.openpose import Recording, recording_id
from jaxgest import argtypes
from jaxgest.data.shards import DatasetWriter, RejectSample, Sample, StreamSpec, convert, display_name
from jaxgest.data.splits import splits_by_name
from jaxgest.errors import UserError
from jaxgest.skeleton import layouts as skeleton

CONVERTER_VERSION = 1
VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg", ".wmv", ".flv")


class VideoListError(UserError):
    """A video folder or list that cannot be read (names the file, the line and what is wrong)."""


def _is_video(p: Path) -> bool:
    return p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES and not p.name.startswith(".")


def find_videos(src: str | Path) -> tuple[list[str], list[Recording]]:
    """Classes (sorted folder names) and videos (``<class>/<file>``) under ``src``."""
    src = Path(src)
    if not src.is_dir():
        raise VideoListError(f"{src}: not a directory")
    classes = sorted(p.name for p in src.iterdir() if p.is_dir() and not p.name.startswith("."))
    items = []
    for label, name in enumerate(classes):
        if display_name(name) != name:
            raise VideoListError(f"{src / display_name(name)}: class folder name is not valid UTF-8; rename it")
        for video in sorted(p for p in (src / name).iterdir() if _is_video(p)):
            items.append(Recording(id=f"{name}/{video.stem}", directory=str(video), label=label))
    if not items:
        raise VideoListError(f"{src}: no <class>/<video> files ({', '.join(VIDEO_SUFFIXES)})")
    return classes, items


def read_video_list(path: str | Path) -> tuple[list[str], list[Recording]]:
    """Classes (sorted labels) and videos of a CSV of ``path,label[,subject]`` (paths relative to the CSV)."""
    path = Path(path)
    rows = []
    for n, row in enumerate(csv.reader(cli.read_text(path, VideoListError).splitlines()), 1):
        if not row or not "".join(row).strip() or row[0].lstrip().startswith("#"):
            continue
        if n == 1 and [c.strip().lower() for c in row[:2]] == ["path", "label"]:
            continue  # a header
        if len(row) not in (2, 3) or not row[0].strip() or not row[1].strip():
            raise VideoListError(f"{path}:{n}: expected 'path,label[,subject]', got {','.join(row)!r}")
        rows.append((n, *(c.strip() for c in row)))
    if not rows:
        raise VideoListError(f"{path}: no videos listed")
    classes = sorted({r[2] for r in rows})
    items, seen = [], {}
    for n, video, label, *subject in rows:
        file = (path.parent / video) if not Path(video).is_absolute() else Path(video)
        rid = f"{label}/{Path(video).with_suffix('').as_posix()}"
        if rid in seen:
            raise VideoListError(f"{path}:{n}: {video!r} listed twice (first on line {seen[rid]})")
        seen[rid] = n
        meta = (("subject", subject[0]),) if subject else ()
        items.append(Recording(id=rid, directory=str(file), label=classes.index(label), meta=meta))
    return classes, items


# --------------------------------------------------------------------------- one video


@functools.lru_cache(maxsize=2)
def _estimator(complexity: int, layout: str, mirror: bool):
    from jaxgest.pose import holistic

    return holistic.Estimator(complexity=complexity, layout=layout, mirror=mirror)  # one per process, reset per video


def openpose_json(body: np.ndarray, left: np.ndarray, right: np.ndarray) -> dict[str, Any]:
    """One frame in OpenPose's ``--write_json`` format (version 1.3); no person when the body is undetected."""
    if not (body[:, 2] > 0).any():
        return {"version": 1.3, "people": []}
    flat = lambda a: [round(float(v), 3) for v in a.reshape(-1)]  # noqa: E731
    return {
        "version": 1.3,
        "people": [
            {
                "person_id": [-1],
                "pose_keypoints_2d": flat(body),
                "hand_left_keypoints_2d": flat(left),
                "hand_right_keypoints_2d": flat(right),
            }
        ],
    }


def video_sample(
    rec: Recording,
    *,
    body: bool = False,
    write_json: str | None = None,
    complexity: int = 1,
    max_frames: int | None = None,
    mirror: bool = False,
) -> Sample:
    """One video -> a Sample (``openpose`` (T, 50, 3), ``body`` (T, 25, 3) with ``body``); an unreadable video
    raises ``RejectSample`` with the reason."""
    from jaxgest.pose import sources  # the video extra: imported where a video is read

    path = Path(rec.directory)
    if not path.is_file():
        raise RejectSample(f"{path}: no such video file")
    try:
        frames = sources.read_video(str(path), max_frames=max_frames)
        first = next(frames, None)
    except sources.VideoError as e:
        raise RejectSample(str(e)) from None
    if first is None:
        raise RejectSample(f"{path}: no frames (empty or unreadable video)")
    est = _estimator(complexity, "BODY_25", mirror)
    est.reset()
    json_dir = Path(write_json) / rec.id if write_json else None
    if json_dir is not None:
        json_dir.mkdir(parents=True, exist_ok=True)
    bodies, lefts, rights = [], [], []
    height, width = first.image.shape[:2]
    for f in itertools.chain([first], frames):
        kp = est.estimate(f.image)
        bodies.append(kp.body)
        lefts.append(kp.left_hand)
        rights.append(kp.right_hand)
        if json_dir is not None:
            name = json_dir / f"{path.stem}_{f.index:012d}_keypoints.json"
            name.write_text(json.dumps(openpose_json(kp.body, kp.left_hand, kp.right_hand)))
    body_T, left_T, right_T = (np.stack(a).astype(np.float32) for a in (bodies, lefts, rights))
    streams = {"openpose": skeleton.assemble_openpose(body_T, left_T, right_T)}
    if body:
        streams["body"] = body_T
    has_body = (body_T[..., 2] > 0).any(1)
    both = (left_T[..., 2] > 0).any(1) & (right_T[..., 2] > 0).any(1)
    meta = {
        "source": str(path),
        "layout": "BODY_25",
        "pose": "mediapipe holistic",
        "frames_first": 0,
        "frames_last": len(body_T) - 1,
        "num_files": len(body_T),
        "width": int(width),
        "height": int(height),
        "fps": round(first.fps, 3),
        "body_frames": int(has_body.sum()),
        "both_hands_frames": int(both.sum()),
    }
    meta.update(dict(rec.meta))
    return Sample(id=rec.id, label=rec.label, streams=streams, meta=meta)


# --------------------------------------------------------------------------- the dataset


def _inside(a: Path, b: Path) -> bool:
    a, b = a.resolve(), b.resolve()
    return a == b or b in a.parents


def convert_videos(
    classes: Sequence[str],
    items: Sequence[Recording],
    out: str | Path,
    *,
    source: str | Path,
    src_folder: bool = True,
    test_fraction: float = 0.2,
    test_subjects: Sequence[str] | None = None,
    seed: int = 0,
    body: bool = False,
    write_json: str | Path | None = None,
    complexity: int = 1,
    max_frames: int | None = None,
    mirror: bool = False,
    workers: int = 1,
    shard_size: int = 1000,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict[str, Any]:
    """Videos -> a shard dataset; returns the manifest (see the module docstring)."""
    for where in filter(None, (Path(out), Path(write_json) if write_json else None)) if src_folder else ():
        if _inside(where, Path(source)) or _inside(Path(source), where):  # else a re-run reads its own output
            raise VideoListError(f"{where}: the output must lie outside the source {source} (and not contain it)")
    from jaxgest.pose import extra, holistic

    extra.require("cv2", "video", "data_prep.videos")  # one line naming the install before any video is read
    holistic.require_mediapipe()
    if test_subjects is not None:
        subject = {r.id: dict(r.meta).get("subject") for r in items}
        if None in subject.values():
            raise VideoListError("--test_subjects needs a subject column in every line of --list")
        split_rule: dict[str, Any] = {"test_subjects": sorted(test_subjects)}

        def split_fn(records: list[dict[str, Any]]) -> dict[str, list[str]]:
            ids = [r["id"] for r in records]
            return splits_by_name(ids, ["test" if str(subject[i]) in test_subjects else "train" for i in ids])
    else:
        split_rule, split_fn = cli.holdout_splits(
            out, items, classes, test_fraction, seed, "name the test subjects with --test_subjects"
        )

    streams = {"openpose": StreamSpec((skeleton.NUM_ONLINE_KEYPOINTS, 3))}
    if body:
        streams["body"] = StreamSpec((skeleton.BODY25.num_joints, 3))
    h = hashlib.sha256()
    for rec in items:
        h.update(f"{rec.id}\t{rec.label}\t{rec.directory}\n".encode("utf-8", "surrogateescape"))
    writer = DatasetWriter(
        out,
        name=Path(source).resolve().stem,
        classes=list(classes),
        streams=streams,
        command=command,
        fingerprint={
            "converter": "videos",
            "src": str(Path(source).resolve()),
            "version": CONVERTER_VERSION,
            "items": h.hexdigest(),
            "body": body,
            "complexity": complexity,
            "max_frames": max_frames,
            "mirror": mirror,
            **split_rule,
        },
    )
    fn = functools.partial(
        video_sample,
        body=body,
        write_json=str(write_json) if write_json else None,
        complexity=complexity,
        max_frames=max_frames,
        mirror=mirror,
    )
    return convert(
        items,
        fn,
        writer,
        splits=split_fn,
        item_id=recording_id,
        shard_size=shard_size,
        workers=workers,
        info={"source": "videos (MediaPipe holistic keypoints in the OpenPose layouts)", **split_rule},
        progress=progress,
        desc="videos",
    )


def main(argv: list[str] | None = None) -> int:
    ap = cli.parser("data_prep.videos", __doc__.split("\n\n")[0] + " Needs pip install -e '.[video]'.")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--src", metavar="ROOT", help="ROOT/<class>/<video> files")
    src.add_argument("--list", metavar="CSV", help="lines path,label[,subject] (paths relative to the CSV)")
    ap.add_argument(
        "--out", required=True, metavar="DIR", help="output dataset directory (created; re-running resumes)"
    )
    group = ap.add_mutually_exclusive_group()
    group.add_argument(
        "--test_fraction",
        type=argtypes.fraction,
        default=0.2,
        metavar="F",
        help="fraction of each class's videos for split 'test' (seeded; default %(default)s)",
    )
    group.add_argument(
        "--test_subjects", metavar="S,S", help="with --list and a subject column: these subjects are 'test'"
    )
    ap.add_argument("--seed", type=int, default=0, help="seed of the --test_fraction split (default %(default)s)")
    ap.add_argument("--body", action="store_true", help="also write the BODY_25 body stream (T, 25, 3)")
    ap.add_argument(
        "--write_json", metavar="DIR", help="also write OpenPose-style JSON per frame: DIR/<class>/<video>/"
    )
    ap.add_argument(
        "--complexity", type=int, choices=(0, 1, 2), default=1, help="MediaPipe's pose model (default %(default)s)"
    )
    ap.add_argument(
        "--max_frames", type=argtypes.positive_int, default=None, help="read at most this many frames per video"
    )
    ap.add_argument(
        "--mirror", action="store_true", help="x -> width - x (the synthetic set's mirrored image geometry)"
    )
    ap.add_argument(
        "--workers", type=argtypes.positive_int, default=1, metavar="N", help="parallel processes (default %(default)s)"
    )
    ap.add_argument(
        "--shard_size",
        type=argtypes.positive_int,
        default=1000,
        metavar="N",
        help="videos per shard (default %(default)s)",
    )
    ap.add_argument("--no_progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)

    def job() -> dict[str, Any]:
        classes, items = find_videos(args.src) if args.src else read_video_list(args.list)
        subjects = [s.strip() for s in args.test_subjects.split(",")] if args.test_subjects else None
        return convert_videos(
            classes,
            items,
            args.out,
            source=args.src or args.list,
            src_folder=bool(args.src),
            test_fraction=args.test_fraction,
            test_subjects=subjects,
            seed=args.seed,
            body=args.body,
            write_json=args.write_json,
            complexity=args.complexity,
            max_frames=args.max_frames,
            mirror=args.mirror,
            workers=args.workers,
            shard_size=args.shard_size,
            progress=not args.no_progress,
            command=cli.command("data_prep.videos", argv),
        )

    return cli.run_converter(job, args.out)


if __name__ == "__main__":
    sys.exit(main())
