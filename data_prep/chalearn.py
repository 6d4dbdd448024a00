"""ChaLearn LAP IsoGD with OpenPose keypoints into shards (offline, JAX-free).

    python -m data_prep.chalearn --lists DIR --keypoints DIR --out DIR [--classes FILE]

``--lists`` holds the IsoGD list files ``train_list.txt``, ``valid_list.txt``, ``test_list.txt``
(any that exist; lines ``train/001/M_00001.avi train/001/K_00001.avi 10``: RGB video, depth
video, label id 1..249; a line without the label is unlabelled). ``--keypoints`` mirrors the
RGB video paths without ``.avi``: the OpenPose output of ``train/001/M_00001.avi`` is the
directory ``KEYPOINTS/train/001/M_00001/`` of ``*_keypoints.json`` frame files.

``--classes`` maps IsoGD label ids to names, one ``<id> <name>`` a line (e.g. the 9
helicopter-marshalling signals); only those classes are kept, relabelled 0..K-1 in the file's
order. Without it all 249 labels are kept, class k named ``str(k + 1)``. Output: splits
``train``, ``valid``, ``test`` (one per list file), stream ``openpose`` (T, 50, 3) in pixels
(plus ``body`` with --body), sample ids ``train/001/M_00001``. Missing keypoint directories,
unreadable sequences and unlabelled lines are rejected with reasons; the run goes on.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Any

from data_prep import cli
from data_prep.openpose import Recording, add_common_args, convert_recordings
from jaxgest.errors import UserError

SPLITS = ("train", "valid", "test")
NUM_ISOGD_LABELS = 249


class ChaLearnError(UserError):
    """A ChaLearn list or class file that cannot be read (the message names file and line)."""


@dataclasses.dataclass(frozen=True)
class ListEntry:
    """One list line: RGB video, depth video, IsoGD label id (None when unlabelled)."""

    rgb: str
    depth: str
    label: int | None
    line: int


def read_list(path: str | Path) -> list[ListEntry]:
    """Entries of one IsoGD list file (``rgb depth [label]`` per line)."""
    path = Path(path)
    entries, seen = [], {}
    for n, line in enumerate(cli.read_text(path, ChaLearnError).splitlines(), 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) not in (2, 3):
            raise ChaLearnError(f"{path}:{n}: expected 'RGB.avi DEPTH.avi [label]', got {line.strip()!r}")
        label = None
        if len(parts) == 3:
            try:
                label = int(parts[2])
            except ValueError:
                raise ChaLearnError(f"{path}:{n}: label {parts[2]!r} is not an integer") from None
        if parts[0] in seen:
            raise ChaLearnError(f"{path}:{n}: {parts[0]} already listed on line {seen[parts[0]]}")
        seen[parts[0]] = n
        entries.append(ListEntry(parts[0], parts[1], label, n))
    return entries


def read_classes(path: str | Path | None) -> tuple[list[int], list[str]]:
    """IsoGD label ids and class names (file order) from ``<id> <name>`` lines; None: all 249, named by id."""
    if path is None:
        ids = list(range(1, NUM_ISOGD_LABELS + 1))
        return ids, [str(i) for i in ids]
    path = Path(path)
    ids, names = [], []
    for n, line in enumerate(cli.read_text(path, ChaLearnError).splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split(maxsplit=1)
        if len(parts) != 2:
            raise ChaLearnError(f"{path}:{n}: expected '<IsoGD label id> <name>', got {line!r}")
        try:
            label = int(parts[0])
        except ValueError:
            raise ChaLearnError(f"{path}:{n}: label id {parts[0]!r} is not an integer") from None
        if label in ids or parts[1] in names:
            raise ChaLearnError(f"{path}:{n}: label id {label} or name {parts[1]!r} listed twice")
        ids.append(label)
        names.append(parts[1].strip())
    if not ids:
        raise ChaLearnError(f"{path}: no classes")
    return ids, names


def sample_id(rgb: str) -> str:
    """``train/001/M_00001.avi`` -> ``train/001/M_00001`` (also the keypoint directory, relative)."""
    return rgb[:-4] if rgb.lower().endswith(".avi") else rgb


def plan(
    lists: str | Path, keypoints: str | Path, classes: str | Path | None = None
) -> tuple[list[str], list[Recording], list[dict[str, str]], dict[str, Any]]:
    """Class names, recordings to convert, unlabelled entries (rejected) and counts, from the list files."""
    lists, keypoints = Path(lists), Path(keypoints)
    label_ids, names = read_classes(classes)
    relabel = {lab: k for k, lab in enumerate(label_ids)}
    items, unlabelled, info = [], [], {"list_files": {}, "other_classes": {}}
    for split in SPLITS:
        path = lists / f"{split}_list.txt"
        if not path.exists():
            continue
        entries = read_list(path)
        info["list_files"][split] = len(entries)
        other = 0
        for e in entries:
            sid = sample_id(e.rgb)
            if Path(sid).is_absolute() or ".." in Path(sid).parts:  # would read a directory outside --keypoints
                unlabelled.append(
                    {
                        "id": sid,
                        "reason": f"{path.name}:{e.line}: {e.rgb!r} is not a path inside --keypoints "
                        "(absolute, or with '..')",
                    }
                )
            elif e.label is None:
                unlabelled.append({"id": sid, "reason": f"{path.name}:{e.line}: no label (unlabelled list)"})
            elif e.label in relabel:
                meta = (("split", split), ("isogd_label", e.label), ("rgb", e.rgb), ("depth", e.depth))
                items.append(Recording(id=sid, directory=str(keypoints / sid), label=relabel[e.label], meta=meta))
            elif classes is None:
                raise ChaLearnError(f"{path}:{e.line}: label {e.label} outside the IsoGD ids 1..{NUM_ISOGD_LABELS}")
            else:
                other += 1  # another class than the kept ones: not an error
        info["other_classes"][split] = other
    if not info["list_files"]:
        raise ChaLearnError(f"{lists}: none of {', '.join(f'{s}_list.txt' for s in SPLITS)}")
    return names, items, unlabelled, info


def convert_chalearn(
    lists: str | Path,
    keypoints: str | Path,
    out: str | Path,
    *,
    classes: str | Path | None = None,
    body_layout: str | None = None,
    interpolate: bool = False,
    workers: int = 1,
    shard_size: int = 1000,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict[str, Any]:
    """Convert IsoGD lists + OpenPose keypoint directories into a shard dataset; returns the manifest."""
    names, items, unlabelled, info = plan(lists, keypoints, classes)
    present = list(info["list_files"])

    def split_fn(records: list[dict[str, Any]]) -> dict[str, list[str]]:
        return {s: [r["id"] for r in records if r["split"] == s] for s in present}

    return convert_recordings(
        items,
        out,
        name="chalearn-isogd",
        classes=names,
        fingerprint={
            "converter": "chalearn-isogd",
            "lists": str(Path(lists).resolve()),
            "keypoints": str(Path(keypoints).resolve()),
            "classes": names,
        },
        splits=split_fn,
        body_layout=body_layout,
        interpolate=interpolate,
        workers=workers,
        shard_size=shard_size,
        extra_rejected=unlabelled,
        info={"source": "ChaLearn LAP IsoGD", **info},
        progress=progress,
        command=command,
        desc="chalearn",
        sources={"--keypoints": keypoints, "--lists": lists},
    )


def main(argv: list[str] | None = None) -> int:
    ap = cli.parser(
        "data_prep.chalearn",
        "Convert ChaLearn LAP IsoGD (list files + per-video OpenPose keypoint "
        "directories KEYPOINTS/<split>/<dir>/M_xxxxx/) into a jaxgest shard dataset.",
    )
    ap.add_argument(
        "--lists", required=True, metavar="DIR", help="directory with train_list.txt / valid_list.txt / test_list.txt"
    )
    ap.add_argument(
        "--keypoints", required=True, metavar="DIR", help="root of the OpenPose output, KEYPOINTS/train/001/M_00001/"
    )
    ap.add_argument(
        "--classes",
        metavar="FILE",
        help="'<IsoGD label id> <name>' per line: keep these classes, relabelled "
        "0..K-1 in file order (default: all 249, named by id)",
    )
    add_common_args(ap)
    args = ap.parse_args(argv)
    return cli.run_converter(
        lambda: convert_chalearn(
            args.lists,
            args.keypoints,
            args.out,
            classes=args.classes,
            body_layout=args.body,
            interpolate=args.interpolate,
            workers=args.workers,
            shard_size=args.shard_size,
            progress=not args.no_progress,
            command=cli.command("data_prep.chalearn", argv),
        ),
        args.out,
    )


if __name__ == "__main__":
    sys.exit(main())
