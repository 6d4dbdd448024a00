"""NTU RGB+D ``.skeleton`` files -> jaxgest shards (offline, numpy only).

Command::

    python -m data_prep.ntu --src nturgb+d_skeletons/ --out data/ntu60 --workers 2 [--denoise]

walks ``--src`` for ``*.skeleton`` and writes ``data/ntu60/manifest.json`` plus shards with,
per sample (T = the file's frame count):

    x3d       (T, 2, 25, 3) float32   camera-space joints in metres (x y z)
    x2d       (T, 2, 25, 2) float32   colour-image pixels (colorX colorY, 1920x1080)
    tracking  (T, 2, 25)    int8      Kinect trackingState (0 not tracked, 1 inferred, 2 tracked)

the 2 most active bodies, most active first (see ``rank_bodies``); zeros where a body is
absent. Labels are ``action - 1`` over the 60 (``--classes 120``: 120) official action
names; metadata setup, camera, subject, replication, action, bodies, body_ids, removed,
num_removed; splits ``xsub_train/xsub_test/xview_train/xview_test`` (plus
``xsub120_*``/``xset_*`` with ``--classes 120``). The official missing-skeleton samples
and every file that fails to parse are listed in ``rejected`` with the reason.

Exit status: 0 when the run completed (rejected samples are reported, not fatal); 1 a missing or
empty ``--src``, or an ``--out`` that is not writable or holds a conversion of another source or other
arguments; 2 a bad argument (``jaxgest.errors``: every CLI's convention).

Parsing is exact and fast: a numba-compiled scanner (``data_prep.ntu_scan``) walks the
file's bytes once, values equal ``np.float32(float(token))`` bit for bit, body IDs stay
strings. Anything the scanner does not vouch for is re-read by a strict line-by-line
parser, which either returns the same result or raises ``SkeletonFormatError`` naming the
file, frame, line and what is wrong.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import os
import re
import stat
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import cli
from data_prep.ntu_missing import MISSING_SKELETONS_120
from jaxgest import argtypes
from jaxgest.data.shards import DatasetWriter, RejectSample, Sample, StreamSpec, check_apart, convert, display_name
from jaxgest.errors import UserError

CONVERTER_VERSION = 1
NUM_JOINTS = 25
MAX_BODIES = 2
_FIELDS = (
    "x",
    "y",
    "z",
    "depthX",
    "depthY",
    "colorX",
    "colorY",
    "orientationW",
    "orientationX",
    "orientationY",
    "orientationZ",
    "trackingState",
)
# bodyID clippedEdges handLeftConfidence handLeftState handRightConfidence handRightState
# isRestricted leanX leanY trackingState
_INFO_FIELDS = 10

NTU120_CLASSES = (
    "drink water",
    "eat meal/snack",
    "brushing teeth",
    "brushing hair",
    "drop",
    "pickup",
    "throw",
    "sitting down",
    "standing up (from sitting position)",
    "clapping",
    "reading",
    "writing",
    "tear up paper",
    "wear jacket",
    "take off jacket",
    "wear a shoe",
    "take off a shoe",
    "wear on glasses",
    "take off glasses",
    "put on a hat/cap",
    "take off a hat/cap",
    "cheer up",
    "hand waving",
    "kicking something",
    "reach into pocket",
    "hopping (one foot jumping)",
    "jump up",
    "make a phone call/answer phone",
    "playing with phone/tablet",
    "typing on a keyboard",
    "pointing to something with finger",
    "taking a selfie",
    "check time (from watch)",
    "rub two hands together",
    "nod head/bow",
    "shake head",
    "wipe face",
    "salute",
    "put the palms together",
    "cross hands in front (say stop)",
    "sneeze/cough",
    "staggering",
    "falling",
    "touch head (headache)",
    "touch chest (stomachache/heart pain)",
    "touch back (backache)",
    "touch neck (neckache)",
    "nausea or vomiting condition",
    "use a fan (with hand or paper)/feeling warm",
    "punching/slapping other person",
    "kicking other person",
    "pushing other person",
    "pat on back of other person",
    "point finger at the other person",
    "hugging other person",
    "giving something to other person",
    "touch other person's pocket",
    "handshaking",
    "walking towards each other",
    "walking apart from each other",
    # NTU RGB+D 120 adds actions 61-120
    "put on headphone",
    "take off headphone",
    "shoot at the basket",
    "bounce ball",
    "tennis bat swing",
    "juggling table tennis balls",
    "hush (quite)",
    "flick hair",
    "thumb up",
    "thumb down",
    "make ok sign",
    "make victory sign",
    "staple book",
    "counting money",
    "cutting nails",
    "cutting paper (using scissors)",
    "snapping fingers",
    "open bottle",
    "sniff (smell)",
    "squat down",
    "toss a coin",
    "fold paper",
    "ball up paper",
    "play magic cube",
    "apply cream on face",
    "apply cream on hand back",
    "put on bag",
    "take off bag",
    "put something into a bag",
    "take something out of a bag",
    "open a box",
    "move heavy objects",
    "shake fist",
    "throw up cap/hat",
    "hands up (both hands)",
    "cross arms",
    "arm circles",
    "arm swings",
    "running on the spot",
    "butt kicks (kick backward)",
    "cross toe touch",
    "side kick",
    "yawn",
    "stretch oneself",
    "blow nose",
    "hit other person with something",
    "wield knife towards other person",
    "knock over other person (hit with body)",
    "grab other person's stuff",
    "shoot at other person with a gun",
    "step on foot",
    "high-five",
    "cheers and drink",
    "carry something with other person",
    "take a photo of other person",
    "follow other person",
    "whisper in other person's ear",
    "exchange things with other person",
    "support somebody with hand",
    "finger-guessing game (playing rock-paper-scissors)",
)
NTU60_CLASSES = NTU120_CLASSES[:60]
NTU60_SETUPS = 17  # NTU RGB+D (60) is setups 1-17 of NTU RGB+D 120

XSUB_TRAIN_SUBJECTS = frozenset({1, 2, 4, 5, 8, 9, 13, 14, 15, 16, 17, 18, 19, 25, 27, 28, 31, 34, 35, 38})
XVIEW_TRAIN_CAMERAS = frozenset({2, 3})
XSUB120_TRAIN_SUBJECTS = XSUB_TRAIN_SUBJECTS | frozenset(
    {
        45,
        46,
        47,
        49,
        50,
        52,
        53,
        54,
        55,
        56,
        57,
        58,
        59,
        70,
        74,
        78,
        80,
        81,
        82,
        83,
        84,
        85,
        86,
        89,
        91,
        92,
        93,
        94,
        95,
        97,
        98,
        100,
        103,
    }
)  # NTU-120 cross-subject; cross-setup trains on even setup IDs

MISSING_SKELETONS_60 = frozenset(n for n in MISSING_SKELETONS_120 if int(n[1:4]) <= NTU60_SETUPS)

STREAMS = {
    "x3d": StreamSpec((MAX_BODIES, NUM_JOINTS, 3), "float32"),
    "x2d": StreamSpec((MAX_BODIES, NUM_JOINTS, 2), "float32"),
    "tracking": StreamSpec((MAX_BODIES, NUM_JOINTS), "int8"),
}

# Public NTU preprocessing (get_raw_denoised_data.py of View-Adaptive / SGN / CTR-GCN).
NOISE_LENGTH = 11  # a body seen in <= 11 frames is noise
NOISE_SPREAD_RATIO = 0.8  # a frame is noisy if x-spread > 0.8 * y-spread (a person is taller than wide)
NOISE_SPREAD_FRAMES = 0.69754  # a body with >= this fraction of noisy frames is noise


class SkeletonFormatError(UserError):
    """A ``.skeleton`` file that does not follow the NTU format; the message names file, frame and line."""

    def __init__(self, path: str, what: str, *, line: int | None = None, frame: str | None = None):
        where = ", ".join(p for p in (f"frame {frame}" if frame else "", f"line {line}" if line else "") if p)
        super().__init__(f"{path}: {where + ': ' if where else ''}{what}")
        self.path, self.line, self.frame, self.what = path, line, frame, what


class NtuNameError(UserError):
    """A file name that is not ``SsssCcccPpppRrrrAaaa``."""


# --------------------------------------------------------------------------- names and splits

_NAME_RE = re.compile(r"S([0-9]{3})C([0-9]{3})P([0-9]{3})R([0-9]{3})A([0-9]{3})")  # ASCII digits only


@dataclasses.dataclass(frozen=True)
class NtuName:
    """The fields of an NTU sample name ``SsssCcccPpppRrrrAaaa`` (label = action - 1)."""

    setup: int
    camera: int
    subject: int
    replication: int
    action: int

    @staticmethod
    def parse(name: str) -> NtuName:
        m = _NAME_RE.fullmatch(name)
        if m is None:
            raise NtuNameError(f"{name!r} is not an NTU sample name SsssCcccPpppRrrrAaaa")
        return NtuName(*(int(g) for g in m.groups()))

    def as_meta(self) -> dict[str, int]:
        return dataclasses.asdict(self)


def ntu_splits(records: Sequence[dict[str, Any]], num_classes: int = 60) -> dict[str, list[str]]:
    """Split name -> sample ids from per-sample records carrying ``subject``, ``camera``, ``setup``, ``action``."""
    ntu60 = [r for r in records if r["action"] <= 60 and r["setup"] <= NTU60_SETUPS]
    splits = {
        "xsub_train": [r["id"] for r in ntu60 if r["subject"] in XSUB_TRAIN_SUBJECTS],
        "xsub_test": [r["id"] for r in ntu60 if r["subject"] not in XSUB_TRAIN_SUBJECTS],
        "xview_train": [r["id"] for r in ntu60 if r["camera"] in XVIEW_TRAIN_CAMERAS],
        "xview_test": [r["id"] for r in ntu60 if r["camera"] not in XVIEW_TRAIN_CAMERAS],
    }
    if num_classes == 120:
        splits |= {
            "xsub120_train": [r["id"] for r in records if r["subject"] in XSUB120_TRAIN_SUBJECTS],
            "xsub120_test": [r["id"] for r in records if r["subject"] not in XSUB120_TRAIN_SUBJECTS],
            "xset_train": [r["id"] for r in records if r["setup"] % 2 == 0],
            "xset_test": [r["id"] for r in records if r["setup"] % 2 == 1],
        }
    return splits


def read_missing_list(path: str | os.PathLike) -> frozenset[str]:
    """Sample names in an official missing-skeleton list file (its header lines are skipped)."""
    with cli.open_regular(path) as f:
        text = f.read().decode("ascii", errors="replace")
    names = frozenset(m.group(0) for m in _NAME_RE.finditer(text))
    if not names and text.strip():
        raise OSError(
            f"no NTU sample name (SsssCcccPpppRrrrAaaa) in its {len(text):,} characters; is it a missing-skeleton list?"
        )
    return names


# --------------------------------------------------------------------------- the reader


@dataclasses.dataclass(frozen=True, eq=False)
class Skeleton:
    """Every body of one ``.skeleton`` file; M = distinct body IDs in first-seen order, zeros where absent."""

    body_ids: list[str]  # 64-bit Kinect body IDs, exactly as written
    xyz: np.ndarray  # (T, M, 25, 3) float32, metres
    depth_xy: np.ndarray  # (T, M, 25, 2) float32, depth-image pixels (512x424)
    color_xy: np.ndarray  # (T, M, 25, 2) float32, colour-image pixels (1920x1080)
    orientation: np.ndarray  # (T, M, 25, 4) float32, quaternion w x y z
    tracking: np.ndarray  # (T, M, 25) int8, 0 not tracked / 1 inferred / 2 tracked
    present: np.ndarray  # (T, M) bool, body m is listed in frame t

    @property
    def num_frames(self) -> int:
        return int(self.present.shape[0])

    @property
    def num_bodies(self) -> int:
        return len(self.body_ids)


def read_skeleton(path: str | os.PathLike) -> Skeleton:
    """Read one NTU RGB+D ``.skeleton`` file (CRLF or LF); raises ``SkeletonFormatError`` if malformed."""
    with cli.open_regular(path) as f:
        size = os.fstat(f.fileno()).st_size
        buf = np.empty(size + _PAD, np.uint8)  # read straight into the padded buffer: no copy
        got = f.readinto(buf[:size])
    if got != size:
        raise OSError(f"{path}: short read ({got} of {size} bytes)")
    buf[size:] = 32
    return _parse(buf, size, str(path))


def parse_skeleton(data: bytes, source: str = "<bytes>") -> Skeleton:
    """Parse the bytes of a ``.skeleton`` file; ``source`` names it in error messages."""
    buf = np.full(len(data) + _PAD, 32, np.uint8)
    buf[: len(data)] = np.frombuffer(data, np.uint8)
    return _parse(buf, len(data), source)


_PAD = 16  # spaces after the file's bytes (the compiled scanner's word loads read past the last token)
# A file's dense (T, M, 25, 12) float32 grid may take max(DENSE_FLOOR_BYTES, DENSE_PER_FILE_BYTE * its size)
# bytes (real files: about their own size); a file claiming more frames x distinct bodies is rejected
# before anything that size is allocated (as data_prep.ntu_scan checks it: FAIL_DENSE).
DENSE_FLOOR_BYTES = 8 << 20  # real files: under 2 MiB (300 frames x 4 bodies); 53,000 empty frames: 61
DENSE_PER_FILE_BYTE = 64
_FAIL_DENSE = 13


def _check_dense(source: str, num_frames: int, num_bodies: int, size: int) -> None:
    need = num_frames * num_bodies * NUM_JOINTS * len(_FIELDS) * 4
    if need > max(DENSE_FLOOR_BYTES, DENSE_PER_FILE_BYTE * size):
        raise SkeletonFormatError(
            source,
            f"{num_frames} frames x {num_bodies} distinct bodies would take {need / 2**20:,.0f} MiB for a "
            f"{size:,}-byte file (the limit is {DENSE_PER_FILE_BYTE}x the file's size, at least "
            f"{DENSE_FLOOR_BYTES >> 20} MiB): not a recording",
        )


@functools.cache
def _scanner() -> Any:
    """The compiled scanner (data_prep.ntu_scan), or None without numba: then the strict parser reads every file."""
    try:
        from data_prep import ntu_scan
    except ImportError:
        warnings.warn(
            "numba is not installed: NTU files are read by the strict line parser (about 25x slower)",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
    assert ntu_scan.PAD == _PAD and ntu_scan.FAIL_DENSE == _FAIL_DENSE
    assert (ntu_scan.DENSE_FLOOR_BYTES, ntu_scan.DENSE_PER_FILE_BYTE) == (DENSE_FLOOR_BYTES, DENSE_PER_FILE_BYTE)
    return ntu_scan.scan_skeleton


def load_scanner() -> None:
    """Load (or compile, the first time) the compiled scanner now rather than at the first file."""
    parse_skeleton(b"0")  # a file of 0 frames: goes through the scanner


def _parse(buf: np.ndarray, size: int, source: str) -> Skeleton:
    """Compiled scanner first; the strict line parser decides whatever the scanner does not vouch for."""
    fast = _parse_fast(buf, size, source)
    return fast if fast is not None else _parse_lines(buf[:size].tobytes(), source)


def _parse_fast(buf: np.ndarray, size: int, source: str) -> Skeleton | None:
    """The compiled scanner over ``buf`` (``size`` bytes of file, then _PAD spaces); None if it declines."""
    scan = _scanner()
    if scan is None:
        return None
    status, num_frames, full_TMJF, present_TM, id_span_M2, odd_K3 = scan(buf, size)
    if status == _FAIL_DENSE:
        _check_dense(source, int(id_span_M2[0, 0]), int(id_span_M2[0, 1]), size)
    if status:
        return None
    body_ids = [buf[i:j].tobytes().decode("ascii") for i, j in id_span_M2.tolist()]
    if len(odd_K3):  # valid numbers outside the scanner's exact range: float() them
        flat = full_TMJF.reshape(-1)
        with np.errstate(over="ignore"):  # beyond float32: inf, reported by _skeleton
            for k, i, j in odd_K3.tolist():
                flat[k] = np.float32(float(buf[i:j].tobytes()))
    # the scanner checked trackingState; plain decimals of its range are finite in float32
    return _skeleton(source, body_ids, full_TMJF, present_TM, check=bool(len(odd_K3)))


def _assemble(
    source: str, num_frames: int, occ_frame: list[int], occ_id: list[str], values_O25F: np.ndarray, size: int
) -> Skeleton:
    """Scatter per-occurrence joint blocks (O, 25, 12) into per-body (T, M, ...) arrays."""
    slot_of: dict[str, int] = {}
    occ_slot = [slot_of.setdefault(b, len(slot_of)) for b in occ_id]
    body_ids = list(slot_of)
    M = len(body_ids)
    _check_dense(source, num_frames, M, size)
    full_TMJF = np.zeros((num_frames, M, NUM_JOINTS, len(_FIELDS)), np.float32)
    present_TM = np.zeros((num_frames, M), bool)
    if occ_frame:
        t_O, m_O = np.asarray(occ_frame), np.asarray(occ_slot)
        full_TMJF[t_O, m_O] = values_O25F
        present_TM[t_O, m_O] = True
    return _skeleton(source, body_ids, full_TMJF, present_TM)


def _skeleton(
    source: str, body_ids: list[str], full_TMJF: np.ndarray, present_TM: np.ndarray, *, check: bool = True
) -> Skeleton:
    """The Skeleton of (T, M, 25, 12) values; ``check``: raise on non-finite values or a bad trackingState."""
    num_frames = full_TMJF.shape[0]
    trk = full_TMJF[..., 11]
    if check:
        if not np.isfinite(full_TMJF).all():
            t, m, j, k = (int(i) for i in np.argwhere(~np.isfinite(full_TMJF))[0])
            raise SkeletonFormatError(
                source,
                f"body {body_ids[m]} joint {j + 1} field {k + 1} ({_FIELDS[k]}) is beyond the float32 range",
                frame=f"{t + 1}/{num_frames}",
            )
        bad = (trk != 0) & (trk != 1) & (trk != 2)
        if bad.any():
            t, m, j = (int(i) for i in np.argwhere(bad)[0])
            raise SkeletonFormatError(
                source,
                f"body {body_ids[m]} joint {j + 1}: trackingState {float(trk[t, m, j]):g} is not 0, 1 or 2",
                frame=f"{t + 1}/{num_frames}",
            )
    return Skeleton(
        body_ids=body_ids,
        xyz=full_TMJF[..., 0:3],
        depth_xy=full_TMJF[..., 3:5],
        color_xy=full_TMJF[..., 5:7],
        orientation=full_TMJF[..., 7:11],
        tracking=trk.astype(np.int8),
        present=present_TM,
    )


# ---- strict line-by-line parser: the authority on errors (and the path for unusual whitespace)

_NUMBER_RE = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def _number(tok: bytes) -> float | None:
    """The float64 value of a decimal token, or None if it is not one (no nan/inf, no underscores)."""
    return float(tok) if _NUMBER_RE.fullmatch(tok) else None


def _parse_lines(data: bytes, source: str) -> Skeleton:
    """Strict reader, one line at a time; raises ``SkeletonFormatError`` with file, frame and line."""
    lines = data.split(b"\n")
    pos = 0  # next line index
    frame: str | None = None

    def fail(what: str, line: int | None = None) -> SkeletonFormatError:
        return SkeletonFormatError(source, what, line=line, frame=frame)

    def next_line(expect: int, what: str) -> tuple[int, list[bytes]]:
        nonlocal pos
        while pos < len(lines):
            raw = lines[pos]
            pos += 1
            try:
                raw.decode("ascii")
            except UnicodeDecodeError:
                raise fail("line is not ASCII text", pos) from None
            toks = raw.split()
            if toks:
                if len(toks) != expect:
                    cut = " (the file ends inside this line: truncated)" if pos == len(lines) else ""
                    raise fail(f"{what} has {len(toks)} fields, expected {expect}{cut}", pos)
                return pos, toks
        if frame is None:
            raise fail("file is empty" if not data.strip() else f"unexpected end of file reading {what}")
        raise fail(f"unexpected end of file reading {what} (truncated, or the header frame count is wrong)")

    def integer(tok: bytes, what: str, line: int) -> int:
        if not tok.isdigit():
            raise fail(f"{what} {tok.decode('ascii', 'replace')!r} is not a non-negative integer", line)
        return int(tok)

    ln, toks = next_line(1, "the header (frame count)")
    num_frames = integer(toks[0], "header frame count", ln)
    occ_frame: list[int] = []
    occ_id: list[str] = []
    blocks: list[list[float]] = []
    for t in range(num_frames):
        frame = f"{t + 1}/{num_frames}"
        ln, toks = next_line(1, "the body count line")
        num_bodies = integer(toks[0], "body count", ln)
        seen: set[str] = set()
        for m in range(num_bodies):
            ln, info = next_line(_INFO_FIELDS, f"body {m + 1} info line")
            body_id = info[0].decode("ascii")
            if not info[0].isdigit():
                raise fail(f"body {m + 1}: bodyID {body_id!r} is not an integer", ln)
            for k, tok in enumerate(info[1:], start=2):
                if _number(tok) is None:
                    raise fail(f"body {m + 1} info field {k} is not a number: {tok.decode('ascii')!r}", ln)
            if body_id in seen:
                raise fail(f"body ID {body_id} appears twice in the frame", ln)
            seen.add(body_id)
            ln, toks = next_line(1, f"body {m + 1} joint count line")
            joints = integer(toks[0], "joint count", ln)
            if joints != NUM_JOINTS:
                raise fail(f"body {body_id} has joint count {joints}, expected {NUM_JOINTS}", ln)
            values: list[float] = []
            for j in range(NUM_JOINTS):
                ln, toks = next_line(len(_FIELDS), f"body {m + 1} joint {j + 1} line")
                for k, tok in enumerate(toks):
                    v = _number(tok)
                    if v is None:
                        raise fail(
                            f"body {body_id} joint {j + 1} field {k + 1} ({_FIELDS[k]}) is not a number: "
                            f"{tok.decode('ascii')!r}",
                            ln,
                        )
                    values.append(v)
            occ_frame.append(t)
            occ_id.append(body_id)
            blocks.append(values)
    frame = None
    while pos < len(lines):
        pos += 1
        if lines[pos - 1].strip():
            raise fail(
                f"unexpected content after the {num_frames} frames announced in the header "
                "(the header frame count does not match the file)",
                pos,
            )
    # float64 then float32: the same rounding as the fast path
    with np.errstate(over="ignore"):  # beyond float32: inf, reported by _assemble
        values_O25F = np.asarray(blocks, np.float64).astype(np.float32).reshape(-1, NUM_JOINTS, len(_FIELDS))
    return _assemble(source, num_frames, occ_frame, occ_id, values_O25F, len(data))


# --------------------------------------------------------------------------- sample assembly


def body_energy(skel: Skeleton, frames_TM: np.ndarray | None = None) -> np.ndarray:
    """Motion energy per body (M,): temporal variance of each joint's x, y, z over its frames, summed.

    ``frames_TM`` restricts the frames (default: where the body is present); a body seen in
    fewer than 2 of them has energy 0.
    """
    use_TM = skel.present if frames_TM is None else frames_TM & skel.present
    T, M = use_TM.shape
    energy_M = np.zeros(M)
    every_M = use_TM.all(0) if T >= 2 else np.zeros(M, bool)
    if every_M.any():  # the usual case: the bodies seen in every frame, in one pass
        x_TMJD = skel.xyz if every_M.all() else skel.xyz[:, every_M]
        c_TMF = np.ascontiguousarray(x_TMJD, dtype=np.float64).reshape(T, -1, NUM_JOINTS * 3)
        c_TMF -= c_TMF.mean(axis=0)
        energy_M[every_M] = np.einsum("tmf,tmf->m", c_TMF, c_TMF) / T  # = sum of np.var over time
    for m in np.flatnonzero(~every_M).tolist():
        x_TJD = skel.xyz[use_TM[:, m], m]
        if len(x_TJD) >= 2:
            c_TF = x_TJD.reshape(len(x_TJD), -1).astype(np.float64)
            c_TF -= c_TF.mean(axis=0)
            energy_M[m] = np.einsum("tf,tf->", c_TF, c_TF) / len(c_TF)
    return energy_M


def denoise_bodies(skel: Skeleton) -> tuple[list[int], list[tuple[str, str]], np.ndarray]:
    """Drop spurious bodies with the length / spread rules of the public NTU preprocessing.

    Returns (kept body indices, [(body ID, reason)] removed, energy per body for ranking).
    Rules (after get_raw_denoised_data.py of View-Adaptive / SGN / CTR-GCN): a body seen in
    <= 11 frames is noise; then, while more than one body is left, a body whose frames are
    mostly (>= 69.754%) wider than tall (x-spread > 0.8 * y-spread of its 25 joints) is
    noise, and for the others the energy is taken over their not-too-wide frames if that is
    lower. The last body is never removed (the longest one is kept if all are short).
    """
    frames_M = skel.present.sum(0)
    alive = list(range(skel.num_bodies))
    removed: list[tuple[str, str]] = []
    short = [m for m in alive if frames_M[m] <= NOISE_LENGTH]
    if short and len(short) == len(alive):
        short.remove(max(short, key=lambda m: (frames_M[m], -m)))
    for m in short:
        alive.remove(m)
        removed.append((skel.body_ids[m], f"length {int(frames_M[m])} <= {NOISE_LENGTH} frames"))
    energy_M = body_energy(skel)
    x_TMJ, y_TMJ = skel.xyz[..., 0], skel.xyz[..., 1]
    wide_TM = (x_TMJ.max(2) - x_TMJ.min(2)) > NOISE_SPREAD_RATIO * (y_TMJ.max(2) - y_TMJ.min(2))
    wide_TM &= skel.present
    for m in list(alive):
        if len(alive) == 1:
            break
        ratio = wide_TM[:, m].sum() / max(int(frames_M[m]), 1)
        if ratio >= NOISE_SPREAD_FRAMES:
            alive.remove(m)
            removed.append((skel.body_ids[m], f"spread: {ratio:.0%} of frames wider than tall"))
        elif ratio > 0:
            energy_M[m] = min(energy_M[m], body_energy(skel, ~wide_TM)[m])
    return alive, removed, energy_M


def rank_bodies(skel: Skeleton, candidates: Sequence[int], energy_M: np.ndarray) -> list[int]:
    """Candidates, most active first: higher motion energy, then more frames, then first seen."""
    frames_M = skel.present.sum(0)
    return sorted(candidates, key=lambda m: (-float(energy_M[m]), -int(frames_M[m]), m))


def skeleton_to_sample(skel: Skeleton, sample_id: str, *, denoise: bool = False) -> Sample:
    """The shard sample of one file: the 2 most active bodies' x3d, x2d, tracking, plus metadata."""
    name = NtuName.parse(sample_id)
    if skel.num_frames == 0:
        raise RejectSample("the file has no frames")
    if skel.num_bodies == 0:
        raise RejectSample("no body in any frame")
    if denoise:
        candidates, removed, energy_M = denoise_bodies(skel)
    else:
        candidates, removed, energy_M = list(range(skel.num_bodies)), [], body_energy(skel)
    chosen = rank_bodies(skel, candidates, energy_M)[:MAX_BODIES]
    T = skel.num_frames
    x3d = np.zeros((T, MAX_BODIES, NUM_JOINTS, 3), np.float32)
    x2d = np.zeros((T, MAX_BODIES, NUM_JOINTS, 2), np.float32)
    trk = np.zeros((T, MAX_BODIES, NUM_JOINTS), np.int8)
    for slot, m in enumerate(chosen):
        x3d[:, slot] = skel.xyz[:, m]
        x2d[:, slot] = skel.color_xy[:, m]
        trk[:, slot] = skel.tracking[:, m]
    if not x3d.any() and not x2d.any():  # bodies listed, but every joint of every one at (0, 0, 0): nobody seen
        raise RejectSample(
            f"every joint of its {skel.num_bodies} bod{'y' if skel.num_bodies == 1 else 'ies'} is zero "
            "in every frame: nobody detected"
        )
    meta: dict[str, Any] = {
        "setup": name.setup,
        "camera": name.camera,
        "subject": name.subject,
        "replication": name.replication,
        "action": name.action,
    }
    meta |= {
        "bodies": skel.num_bodies,
        "body_ids": " ".join(skel.body_ids[m] for m in chosen),
        "removed": "; ".join(f"{bid} {why}" for bid, why in removed),
        "num_removed": len(removed),
    }
    return Sample(id=sample_id, label=name.action - 1, streams={"x3d": x3d, "x2d": x2d, "tracking": trk}, meta=meta)


def ntu_sample(path: str, *, denoise: bool = False) -> Sample:
    """Read one ``.skeleton`` file and assemble its sample (the per-file job of the converter)."""
    return skeleton_to_sample(read_skeleton(path), _sample_id(path), denoise=denoise)


# --------------------------------------------------------------------------- the conversion


class NtuSourceError(UserError):
    """A missing or empty ``--src``, duplicate sample names, or an unreadable ``--missing`` list."""


def _sample_id(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]  # = Path(path).stem, without building a Path per file


def plan_conversion(
    src: str | os.PathLike, *, classes: int = 60, missing: str | os.PathLike | None = "official"
) -> tuple[list[str], list[dict[str, str]], dict[str, Any]]:
    """(files to convert, rejected before parsing, fingerprint of the input) for ``src``."""
    if classes not in (60, 120):
        raise NtuSourceError(f"--classes must be 60 or 120, not {classes}")
    src = Path(src)
    if not src.is_dir():
        raise NtuSourceError(f"--src {src} does not exist or is not a directory")
    files = sorted(src.rglob("*.skeleton"), key=lambda p: (p.stem, str(p)))
    if not files:
        raise NtuSourceError(f"--src {src} holds no *.skeleton files")
    stems = [f.stem for f in files]
    dups = sorted({s for s, t in zip(stems, stems[1:]) if s == t})
    if dups:
        where = [str(f) for f in files if f.stem == dups[0]]
        raise NtuSourceError(f"--src {src} holds {len(dups)} duplicate sample names, e.g. {where}")
    if missing == "official":
        missing_set, missing_desc = (MISSING_SKELETONS_60 if classes == 60 else MISSING_SKELETONS_120), "official"
    elif missing is None:
        missing_set, missing_desc = frozenset(), "none"
    else:
        try:
            missing_set = read_missing_list(missing)
        except OSError as e:
            raise NtuSourceError(f"--missing {missing}: {e}") from e
        missing_desc = str(Path(missing).resolve())
    items: list[str] = []
    rejected: list[dict[str, str]] = []
    listing = hashlib.sha256()
    for f in files:
        try:  # a dangling symlink or a symlink loop is one rejected file, not the end of the run
            st = f.stat()
            size = st.st_size
        except OSError as e:
            rejected.append({"id": display_name(f.stem), "reason": f"cannot read: {e.strerror}"})
            continue
        if not stat.S_ISREG(st.st_mode):  # a FIFO would block the reader forever
            rejected.append(
                {"id": display_name(f.stem), "reason": "not a regular file (a FIFO, socket or device); not read"}
            )
            continue
        listing.update(os.fsencode(f.relative_to(src)) + f"\0{size}\n".encode())
        try:
            name = NtuName.parse(f.stem)
        except NtuNameError as e:
            shown = display_name(f.stem)
            reason = str(e) if shown == f.stem else f"'{shown}' is not an NTU sample name (nor valid UTF-8)"
            rejected.append({"id": shown, "reason": reason})
            continue
        if name.action < 1:
            rejected.append(
                {"id": f.stem, "reason": "action A000: NTU actions are numbered from A001 (label = action - 1)"}
            )
        elif f.stem in missing_set:
            rejected.append({"id": f.stem, "reason": "on the official list of samples with missing skeletons"})
        elif classes == 60 and name.action > 60:
            rejected.append({"id": f.stem, "reason": f"action A{name.action:03d} is NTU-120 only; use --classes 120"})
        elif classes == 60 and name.setup > NTU60_SETUPS:
            rejected.append({"id": f.stem, "reason": f"setup S{name.setup:03d} is NTU-120 only; use --classes 120"})
        else:
            items.append(str(f))
    fingerprint = {
        "converter": "data_prep.ntu",
        "version": CONVERTER_VERSION,
        "src": str(src.resolve()),
        "files": {"count": len(files), "sha256": listing.hexdigest()},
        "classes": classes,
        "missing": {"list": missing_desc, "sha256": hashlib.sha256(" ".join(sorted(missing_set)).encode()).hexdigest()},
    }
    return items, rejected, fingerprint


def convert_ntu(
    src: str | os.PathLike,
    out: str | os.PathLike,
    *,
    workers: int = 1,
    denoise: bool = False,
    missing: str | os.PathLike | None = "official",
    classes: int = 60,
    shard_size: int = 1000,
    progress: bool = True,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Convert every ``*.skeleton`` under ``src`` into the dataset directory ``out``; returns the manifest.

    Resumable: finished shards in ``out`` are kept. ``missing`` is "official" (the bundled
    list), a list file, or None (keep those samples).
    """
    check_apart(out, {"--src": src} | ({"--missing": missing} if missing not in (None, "official") else {}))
    items, rejected, fingerprint = plan_conversion(src, classes=classes, missing=missing)
    load_scanner()  # here, so forked workers start with it (~0.8 s each)
    fingerprint |= {"denoise": bool(denoise), "shard_size": int(shard_size)}
    writer = DatasetWriter(
        out,
        name=f"ntu{classes}",
        classes=NTU60_CLASSES if classes == 60 else NTU120_CLASSES,
        streams=STREAMS,
        fingerprint=fingerprint,
        command=command,
    )
    info = {
        "source": "NTU RGB+D" if classes == 60 else "NTU RGB+D 120",
        "body_selection": "2 most active bodies (data_prep.ntu.rank_bodies), most active first",
        "denoise": bool(denoise),
        "missing_list": fingerprint["missing"]["list"],
        "x2d": "colorX colorY pixels of the 1920x1080 colour image",
    }
    return convert(
        items,
        functools.partial(ntu_sample, denoise=denoise),
        writer,
        splits=functools.partial(ntu_splits, num_classes=classes),
        item_id=_sample_id,
        shard_size=shard_size,
        workers=workers,
        extra_rejected=rejected,
        info=info,
        progress=progress,
        desc=f"NTU-{classes}",
    )


# --------------------------------------------------------------------------- CLI


def _tune_malloc() -> None:
    """Keep freed memory in the heap instead of returning it to the kernel after every file.

    The parser makes dozens of short-lived 0.1-0.5 MB arrays per file; with glibc's
    defaults each one is mapped and unmapped again (about 900 page faults per file), which
    measured about a third of the conversion time. Best effort: only glibc has mallopt.
    """
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return
    M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3
    libc.mallopt(M_MMAP_THRESHOLD, 32 << 20)
    libc.mallopt(M_TRIM_THRESHOLD, 128 << 20)
    libc.mallopt(M_TOP_PAD, 16 << 20)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m data_prep.ntu",
        description="Convert NTU RGB+D .skeleton files into jaxgest shards (x3d, x2d, tracking; "
        "splits xsub/xview). Re-running into the same --out resumes.",
        epilog="Rejected samples are listed in the manifest. " + cli.EXIT_STATUS,
    )
    p.add_argument("--src", required=True, help="directory searched recursively for *.skeleton files")
    p.add_argument("--out", required=True, help="dataset directory to write (manifest.json + shards)")
    p.add_argument("--workers", type=argtypes.positive_int, default=1, help="parallel worker processes (default 1)")
    p.add_argument(
        "--denoise",
        action="store_true",
        help="drop spurious bodies (length / spread rules of the public NTU preprocessing)",
    )
    p.add_argument(
        "--missing",
        default="official",
        metavar="FILE",
        help="list of samples to exclude (default: the bundled official missing-skeleton list; 'none' keeps them)",
    )
    p.add_argument(
        "--classes",
        type=int,
        choices=(60, 120),
        default=60,
        help="60: NTU RGB+D (actions > 60 and setups > 17 rejected); 120: NTU RGB+D 120",
    )
    cli.add_flag(p, "--shard_size", type=argtypes.positive_int, default=1000, help="samples per shard (default 1000)")
    cli.add_flag(p, "--no_progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _tune_malloc()
    return cli.run_converter(
        lambda: convert_ntu(
            args.src,
            args.out,
            workers=args.workers,
            denoise=args.denoise,
            missing=None if args.missing == "none" else args.missing,
            classes=args.classes,
            shard_size=args.shard_size,
            progress=not args.no_progress,
            command=cli.command("data_prep.ntu", argv),
        ),
        args.out,
    )


if __name__ == "__main__":
    sys.exit(main())
