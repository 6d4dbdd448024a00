"""MSR Action3D skeletons into a custom-arrays ``.npz`` for ``python -m data_prep.arrays`` (offline, JAX-free).

    python -m data_prep.msr_action3d --src DIR --out msr3d.npz
    python -m data_prep.arrays --npz msr3d.npz --out data/msr3d

``DIR`` holds ``aAA_sSS_eEE_skeleton3D.txt`` (action 1-20, subject 1-10, episode 1-3): 20 lines
per frame, one per joint, ``x y z c`` (real-world coordinates in metres; c a confidence flag,
not kept). By default only the sequences named in ``DIR/files_used_in_cvpr12_paper.txt`` (the
usual 557) are used. All-zero frames (tracking lost) are dropped; files that cannot be parsed,
whose line count is not a multiple of 20, or with fewer than --min_frames tracked frames are
skipped and reported (``rejected_ids`` / ``rejected_reasons`` in the ``.npz``). Each sequence is
centred on the hip centre of its first frame. Split: cross-subject, subjects 1 3 5 7 9 train,
2 4 6 8 10 test. Output keys: x (N, T, 20, 3), y, lengths, split, classes, ids,
meta_subject, meta_episode.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

import numpy as np

from data_prep import cli
from jaxgest import argtypes
from jaxgest.errors import UserError
from jaxgest.skeleton import layouts as skeleton

NUM_JOINTS = 20
# joint order of the dataset's skeleton files (Kinect v1 tracker used by MSR): the library's MSR20 layout
JOINTS = skeleton.MSR20.joints
HIP_CENTER = JOINTS.index("HipCenter")
ACTIONS = (
    "high arm wave",
    "horizontal arm wave",
    "hammer",
    "hand catch",
    "forward punch",
    "high throw",
    "draw x",
    "draw tick",
    "draw circle",
    "hand clap",
    "two hand wave",
    "side-boxing",
    "bend",
    "forward kick",
    "side kick",
    "jogging",
    "tennis swing",
    "tennis serve",
    "golf swing",
    "pick up & throw",
)
TRAIN_SUBJECTS = (1, 3, 5, 7, 9)
FILE_LIST = "files_used_in_cvpr12_paper.txt"
_NAME_RE = re.compile(r"^a([0-9]{2})_s([0-9]{2})_e([0-9]{2})_skeleton3D\.txt$")  # ASCII digits only


class MSRError(UserError):
    """An MSR Action3D skeleton file that cannot be used (the message names it)."""


def read_skeleton(path: str | Path) -> np.ndarray:
    """(T, 20, 4) x y z c of one ``*_skeleton3D.txt``."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as e:
        raise MSRError(f"{path}: cannot read: {e}") from e
    try:
        values = np.array(raw.split(), dtype=np.float64)
    except ValueError as e:
        raise MSRError(f"{path}: non-numeric value: {e}") from e
    if values.size == 0 or values.size % (NUM_JOINTS * 4):
        raise MSRError(f"{path}: {values.size} values, not a whole number of frames of 20 joints x 4")
    if not np.all(np.abs(values) <= np.finfo(np.float32).max):  # NaN fails this too
        raise MSRError(f"{path}: NaN, inf or values beyond float32")
    return values.reshape(-1, NUM_JOINTS, 4)


def prepare(joints_TJ4: np.ndarray, *, keep_zero_frames: bool = False, centre: bool = True) -> np.ndarray:
    """(T', 20, 3) metres: all-zero frames dropped, centred on the first frame's hip centre."""
    xyz_TJ3 = joints_TJ4[..., :3]
    if not keep_zero_frames:
        xyz_TJ3 = xyz_TJ3[np.abs(xyz_TJ3).sum((1, 2)) > 0]
    if centre and len(xyz_TJ3):
        xyz_TJ3 = xyz_TJ3 - xyz_TJ3[0, HIP_CENTER]
    return xyz_TJ3.astype(np.float32)


def build_arrays(
    src: str | Path,
    *,
    file_list: str | Path | None = "default",
    min_frames: int = 10,
    keep_zero_frames: bool = False,
    centre: bool = True,
) -> dict[str, np.ndarray]:
    """The custom-arrays fields for MSR Action3D under ``src`` (cross-subject split)."""
    src = Path(src)
    files = sorted(p for p in src.iterdir() if _NAME_RE.match(p.name)) if src.is_dir() else []
    if not files:
        raise MSRError(f"{src}: no aAA_sSS_eEE_skeleton3D.txt files")
    if file_list == "default":
        file_list = src / FILE_LIST if (src / FILE_LIST).exists() else None
    wanted = set(cli.read_text(file_list, MSRError).split()) if file_list is not None else None
    seqs, ids, ys, subjects, episodes, rej_ids, reasons = [], [], [], [], [], [], []
    for path in files:
        a, s, e = (int(g) for g in _NAME_RE.match(path.name).groups())
        sid = path.name[: -len("_skeleton3D.txt")]
        if wanted is not None and sid not in wanted:
            rej_ids.append(sid)
            reasons.append(f"not in {Path(file_list).name}")
            continue
        if not 1 <= a <= len(ACTIONS):
            rej_ids.append(sid)
            reasons.append(f"action {a} outside 1..{len(ACTIONS)}")
            continue
        try:
            xyz = prepare(read_skeleton(path), keep_zero_frames=keep_zero_frames, centre=centre)
        except MSRError as err:
            rej_ids.append(sid)
            reasons.append(str(err))
            continue
        if len(xyz) < min_frames:
            rej_ids.append(sid)
            reasons.append(f"{path}: {len(xyz)} tracked frames, fewer than {min_frames}")
            continue
        seqs.append(xyz)
        ids.append(sid)
        ys.append(a - 1)
        subjects.append(s)
        episodes.append(e)
    if not seqs:
        raise MSRError(f"{src}: no usable sequences")
    lengths = np.array([len(q) for q in seqs], np.int64)
    x = np.zeros((len(seqs), lengths.max(), NUM_JOINTS, 3), np.float32)
    for i, q in enumerate(seqs):
        x[i, : len(q)] = q
    return {
        "x": x,
        "y": np.array(ys, np.int64),
        "lengths": lengths,
        "split": np.array(["train" if s in TRAIN_SUBJECTS else "test" for s in subjects]),
        "classes": np.array(ACTIONS),
        "ids": np.array(ids),
        "meta_subject": np.array(subjects, np.int64),
        "meta_episode": np.array(episodes, np.int64),
        "rejected_ids": np.array(rej_ids, dtype=str),
        "rejected_reasons": np.array(reasons, dtype=str),
    }


def _write_npz(args: argparse.Namespace) -> cli.Report:
    """Read the sequences named by the CLI flags and save them as one custom-arrays .npz."""
    data = build_arrays(
        args.src,
        file_list=None if args.file_list == "none" else args.file_list,
        min_frames=args.min_frames,
        keep_zero_frames=args.keep_zero_frames,
        centre=not args.no_centre,
    )
    out = Path(args.out)
    out = out if out.suffix == ".npz" else out.with_name(out.name + ".npz")  # what np.savez writes
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savez(out, **data)
    n_train = int((data["split"] == "train").sum())
    skipped = [{"id": i, "reason": why} for i, why in zip(data["rejected_ids"], data["rejected_reasons"])]
    summary = (f"{out}: {len(data['ids'])} sequences (train {n_train}, test {len(data['ids']) - n_train}), "
               f"T max {data['x'].shape[1]}, {int(data['lengths'].sum())} frames; {len(skipped)} skipped")  # fmt: skip
    return cli.Report(summary, skipped, "skipped", f"'rejected_ids' of {out}")


def main(argv: list[str] | None = None) -> int:
    ap = cli.parser(
        "data_prep.msr_action3d",
        "Read MSR Action3D skeleton files into a custom-arrays .npz (cross-subject split) "
        "for python -m data_prep.arrays.",
        "Skipped files are listed with reasons and kept in the .npz. " + cli.EXIT_STATUS,
    )
    ap.add_argument("--src", required=True, metavar="DIR", help="directory of aAA_sSS_eEE_skeleton3D.txt files")
    ap.add_argument(
        "--out", required=True, metavar="FILE", help="the .npz to write (input of python -m data_prep.arrays)"
    )
    ap.add_argument(
        "--file_list",
        default="default",
        metavar="FILE",
        help=f"ids to use, whitespace-separated (default: SRC/{FILE_LIST} if present; 'none': all files)",
    )
    ap.add_argument(
        "--min_frames",
        type=argtypes.positive_int,
        default=10,
        metavar="N",
        help="skip sequences with fewer tracked frames (default %(default)s)",
    )
    ap.add_argument("--keep_zero_frames", action="store_true", help="keep all-zero (untracked) frames")
    ap.add_argument("--no_centre", action="store_true", help="keep camera coordinates (no hip-centre shift)")
    args = ap.parse_args(argv)
    return cli.run(lambda: _write_npz(args))


if __name__ == "__main__":
    sys.exit(main())
