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

Exit status: 0 when the run completed (rejected samples are reported, not fatal); 2 for
a bad argument or a missing or empty ``--src``; 1 when ``--out`` is not writable or
holds a conversion of another source or other arguments.

Parsing is exact and fast: the whole file is tokenised and converted with vectorised
numpy (SWAR digit arithmetic), values equal ``np.float32(float(token))`` bit for bit,
body IDs stay strings. Anything the fast path does not recognise is re-read by a strict
line-by-line parser, which either returns the same result or raises
``SkeletonFormatError`` naming the file, frame, line and what is wrong.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import hashlib
import os
import re
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import cli
from data_prep.ntu_missing import MISSING_SKELETONS_120
from data_prep.shards import DatasetWriter, RejectSample, Sample, StreamSpec, convert

CONVERTER_VERSION = 1
NUM_JOINTS = 25
MAX_BODIES = 2
_FIELDS = ("x", "y", "z", "depthX", "depthY", "colorX", "colorY",
           "orientationW", "orientationX", "orientationY", "orientationZ", "trackingState")
# bodyID clippedEdges handLeftConfidence handLeftState handRightConfidence handRightState
# isRestricted leanX leanY trackingState
_INFO_FIELDS = 10

NTU120_CLASSES = (
    "drink water", "eat meal/snack", "brushing teeth", "brushing hair", "drop", "pickup", "throw",
    "sitting down", "standing up (from sitting position)", "clapping", "reading", "writing",
    "tear up paper", "wear jacket", "take off jacket", "wear a shoe", "take off a shoe",
    "wear on glasses", "take off glasses", "put on a hat/cap", "take off a hat/cap", "cheer up",
    "hand waving", "kicking something", "reach into pocket", "hopping (one foot jumping)", "jump up",
    "make a phone call/answer phone", "playing with phone/tablet", "typing on a keyboard",
    "pointing to something with finger", "taking a selfie", "check time (from watch)",
    "rub two hands together", "nod head/bow", "shake head", "wipe face", "salute",
    "put the palms together", "cross hands in front (say stop)", "sneeze/cough", "staggering",
    "falling", "touch head (headache)", "touch chest (stomachache/heart pain)",
    "touch back (backache)", "touch neck (neckache)", "nausea or vomiting condition",
    "use a fan (with hand or paper)/feeling warm", "punching/slapping other person",
    "kicking other person", "pushing other person", "pat on back of other person",
    "point finger at the other person", "hugging other person", "giving something to other person",
    "touch other person's pocket", "handshaking", "walking towards each other",
    "walking apart from each other",
    # NTU RGB+D 120 adds actions 61-120
    "put on headphone", "take off headphone", "shoot at the basket", "bounce ball",
    "tennis bat swing", "juggling table tennis balls", "hush (quite)", "flick hair", "thumb up",
    "thumb down", "make ok sign", "make victory sign", "staple book", "counting money",
    "cutting nails", "cutting paper (using scissors)", "snapping fingers", "open bottle",
    "sniff (smell)", "squat down", "toss a coin", "fold paper", "ball up paper", "play magic cube",
    "apply cream on face", "apply cream on hand back", "put on bag", "take off bag",
    "put something into a bag", "take something out of a bag", "open a box", "move heavy objects",
    "shake fist", "throw up cap/hat", "hands up (both hands)", "cross arms", "arm circles",
    "arm swings", "running on the spot", "butt kicks (kick backward)", "cross toe touch",
    "side kick", "yawn", "stretch oneself", "blow nose", "hit other person with something",
    "wield knife towards other person", "knock over other person (hit with body)",
    "grab other person's stuff", "shoot at other person with a gun", "step on foot", "high-five",
    "cheers and drink", "carry something with other person", "take a photo of other person",
    "follow other person", "whisper in other person's ear", "exchange things with other person",
    "support somebody with hand", "finger-guessing game (playing rock-paper-scissors)",
)
NTU60_CLASSES = NTU120_CLASSES[:60]
NTU60_SETUPS = 17  # NTU RGB+D (60) is setups 1-17 of NTU RGB+D 120

XSUB_TRAIN_SUBJECTS = frozenset({1, 2, 4, 5, 8, 9, 13, 14, 15, 16, 17, 18, 19, 25, 27, 28, 31, 34, 35, 38})
XVIEW_TRAIN_CAMERAS = frozenset({2, 3})
XSUB120_TRAIN_SUBJECTS = XSUB_TRAIN_SUBJECTS | frozenset(
    {45, 46, 47, 49, 50, 52, 53, 54, 55, 56, 57, 58, 59, 70, 74, 78, 80, 81, 82, 83, 84, 85, 86,
     89, 91, 92, 93, 94, 95, 97, 98, 100, 103}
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


class SkeletonFormatError(ValueError):
    """A ``.skeleton`` file that does not follow the NTU format; the message names file, frame and line."""

    def __init__(self, path: str, what: str, *, line: int | None = None, frame: str | None = None):
        where = ", ".join(p for p in (f"frame {frame}" if frame else "", f"line {line}" if line else "") if p)
        super().__init__(f"{path}: {where + ': ' if where else ''}{what}")
        self.path, self.line, self.frame, self.what = path, line, frame, what


class NtuNameError(ValueError):
    """A file name that is not ``SsssCcccPpppRrrrAaaa``."""


# --------------------------------------------------------------------------- names and splits

_NAME_RE = re.compile(r"S(\d{3})C(\d{3})P(\d{3})R(\d{3})A(\d{3})")


@dataclasses.dataclass(frozen=True)
class NtuName:
    """The fields of an NTU sample name ``SsssCcccPpppRrrrAaaa`` (label = action - 1)."""

    setup: int
    camera: int
    subject: int
    replication: int
    action: int

    @staticmethod
    def parse(name: str) -> "NtuName":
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
    text = Path(path).read_text(encoding="ascii", errors="replace")
    return frozenset(m.group(0) for m in _NAME_RE.finditer(text))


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
    with open(path, "rb") as f:
        size = os.fstat(f.fileno()).st_size
        buf = bytearray(b" ") * (size + 2 * _PAD)  # read straight into the padded buffer: no copy
        got = f.readinto(memoryview(buf)[_PAD : _PAD + size])
    if got != size:
        raise OSError(f"{path}: short read ({got} of {size} bytes)")
    return _parse(buf, str(path))


def parse_skeleton(data: bytes, source: str = "<bytes>") -> Skeleton:
    """Parse the bytes of a ``.skeleton`` file; ``source`` names it in error messages."""
    return _parse(bytearray(b" " * _PAD) + data + b" " * _PAD, source)


def _parse(buf: bytearray, source: str) -> Skeleton:
    """Fast path first; the strict line parser decides whatever the fast path does not vouch for."""
    fast = _parse_fast(buf, source) if sys.byteorder == "little" else None
    return fast if fast is not None else _parse_lines(bytes(buf[_PAD:-_PAD]), source)


def _assemble(
    source: str, num_frames: int, occ_frame: list[int], occ_id: list[str], values_O25F: np.ndarray,
    *, check_finite: bool = True,
) -> Skeleton:
    """Scatter per-occurrence joint blocks (O, 25, 12) into per-body (T, M, ...) arrays."""
    slot_of: dict[str, int] = {}
    occ_slot = [slot_of.setdefault(b, len(slot_of)) for b in occ_id]
    body_ids = list(slot_of)
    M = len(body_ids)
    full_TMJF = np.zeros((num_frames, M, NUM_JOINTS, len(_FIELDS)), np.float32)
    present_TM = np.zeros((num_frames, M), bool)
    if occ_frame:
        t_O, m_O = np.asarray(occ_frame), np.asarray(occ_slot)
        full_TMJF[t_O, m_O] = values_O25F
        present_TM[t_O, m_O] = True
    if check_finite and not np.isfinite(full_TMJF).all():
        t, m, j, k = (int(i) for i in np.argwhere(~np.isfinite(full_TMJF))[0])
        raise SkeletonFormatError(
            source, f"body {body_ids[m]} joint {j + 1} field {k + 1} ({_FIELDS[k]}) is beyond the float32 range",
            frame=f"{t + 1}/{num_frames}",
        )
    trk = full_TMJF[..., 11]
    bad = (trk != 0) & (trk != 1) & (trk != 2)
    if bad.any():
        t, m, j = (int(i) for i in np.argwhere(bad)[0])
        raise SkeletonFormatError(
            source, f"body {body_ids[m]} joint {j + 1}: trackingState {float(trk[t, m, j]):g} is not 0, 1 or 2",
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
                            f"{tok.decode('ascii')!r}", ln,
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
                "(the header frame count does not match the file)", pos,
            )
    # float64 then float32: the same rounding as the fast path
    with np.errstate(over="ignore"):  # beyond float32: inf, reported by _assemble
        values_O25F = np.asarray(blocks, np.float64).astype(np.float32).reshape(-1, NUM_JOINTS, len(_FIELDS))
    return _assemble(source, num_frames, occ_frame, occ_id, values_O25F)


# ---- fast path: whole-file vectorised tokenising and decimal conversion
#
# Each token is read from the 16-byte window that ends at its last byte, as two
# little-endian uint64 words; bytes before the token are masked to ASCII '0'. Digits are
# combined 8 at a time with SWAR multiplies (as in simdjson), the dot's column gives the
# number of decimals, and the mantissa (<= 15 digits, < 2**53, exact in float64) is divided
# once by a power of ten: the correctly rounded float64 of the text, then cast to float32,
# i.e. bit for bit np.float32(float(token)).

_PAD = 16
_U64 = np.uint64
_C = {k: _U64(v) for k, v in {
    "30": 0x3030303030303030, "0f": 0x0F0F0F0F0F0F0F0F, "10": 0x1010101010101010, "ff00": 0x00FF00FF00FF00FF,
    "ffff": 0x0000FFFF0000FFFF, "m1": 10 * 256 + 1, "m2": 100 * 65536 + 1, "m3": 10000 * 2**32 + 1,
}.items()}
# q1 = decimals + 1 for a dot in byte k: word 0 -> 16 - k, word 1 -> 8 - k (read as the top nibble of dot * CQ)
_CQ = np.array([[0x100F0E0D0C0B0A09], [0x0807060504030201]], dtype=_U64)


def _tables() -> dict[str, np.ndarray]:
    """Lookup tables of the fast path: window masks by token length, powers of ten by q1 = decimals + 1."""
    keep = np.zeros((17, 16), np.uint8)
    for n in range(17):
        keep[n, 16 - n :] = 0xFF  # the last n bytes of the window are the token
    words = keep.view("<u8").astype(_U64)  # (17, 2): word 0 = bytes 0-7, word 1 = bytes 8-15
    q1 = np.arange(17)
    p0 = np.where(q1 > 0, 10.0 ** np.maximum(q1 - 1, 0), 1.0)  # 10**decimals
    p1 = np.where(q1 > 0, 10.0**q1, 1.0)  # 10**(decimals + 1), the dot counted as a digit
    dotw = np.where(q1 > 0, 14.0 * p0, 0.0)  # what the dot byte (0x2e & 0x0f = 14) added
    return {"keep0": words[:, 0].copy(), "keep1": words[:, 1].copy(), "p0": p0, "p1": p1, "dotw": dotw}


_T = _tables()


def _decimal_tokens(
    buf: bytearray, b: np.ndarray, starts: np.ndarray, ends: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(value_N float32, q1_N, ndl_N, neg_N, Lp_N) for tokens of the form ``-?digits[.digits]``.

    ``q1`` is decimals + 1 (0 without a dot) read from the first non-digit byte; ``ndl``
    counts the non-digit bytes after the sign (every non-digit of the alphabet has bit 4
    clear). Values are exact where Lp <= 15 and the token is all digits or has one non-digit
    which is the dot; the caller checks that.
    """
    n = len(starts)
    neg = b[starts] == 45
    Lp = ends - starts
    Lp -= neg  # the sign is masked away like the bytes before the token
    win = np.ndarray((len(buf) - 15,), dtype="V16", buffer=buf, strides=(1,))[ends - 16]
    W = np.ascontiguousarray(np.frombuffer(win, dtype=_U64).reshape(n, 2).T)  # (2, n)
    Lc = np.minimum(Lp, 16)
    W ^= _C["30"]  # bytes before the token -> '0': W = '0' ^ ((W ^ '0') & keep)
    W[0] &= _T["keep0"][Lc]  # (1-D lookups: much cheaper than a take along axis 1)
    W[1] &= _T["keep1"][Lc]
    W ^= _C["30"]
    dl = W & _C["10"]  # digits and the '0' fill have bit 4 set; '.', '-', '+', 'e', 'E' have not
    dl ^= _C["10"]
    ndl = np.bitwise_count(dl)
    ndl = ndl[0] + ndl[1]
    dl *= _CQ
    dl >>= _U64(60)
    q1 = dl[0]
    q1 += dl[1]
    q1 &= _U64(15)
    q1 = q1.view(np.intp)
    W &= _C["0f"]
    W *= _C["m1"]
    W >>= _U64(8)
    W &= _C["ff00"]
    W *= _C["m2"]
    W >>= _U64(16)
    W &= _C["ffff"]
    W *= _C["m3"]
    W >>= _U64(32)
    W[0] *= _U64(10**8)
    W[0] += W[1]  # all 16 columns as one integer (< 10**15 for Lp <= 15), the dot as a digit 14
    S = W[0].view(np.int64).astype(np.float64)  # (the signed cast is the fast one; S < 2**63)
    S -= _T["dotw"].take(q1)  # (take: cheaper than [] for a small table)
    p0 = _T["p0"].take(q1)
    p1 = _T["p1"].take(q1)
    hi = S / p1
    np.floor(hi, out=hi)  # exact: S / p1 has a fraction < 0.1
    p1 *= hi
    S -= p1  # the digits after the dot
    hi *= p0
    hi += S  # the mantissa without the dot: an integer < 2**53, exact
    hi /= p0  # the one rounding: the correctly rounded float64 of the text
    value = hi.astype(np.float32)
    value.view(np.uint32)[...] |= np.multiply(neg, np.uint32(1 << 31), dtype=np.uint32)  # sign bit; "-0" is -0.0
    return value, q1, ndl, neg, Lp


def _is_alphabet(b: np.ndarray, nonspace: np.ndarray) -> bool:
    """Every token byte is a digit or one of ``+,-./eE`` (the bytes between tokens are checked apart)."""
    plain = (b - np.uint8(0x2B)) <= 14  # + , - . / and the digits (all > 32)
    if np.count_nonzero(plain) == np.count_nonzero(nonspace):
        return True  # the usual file: no exponent anywhere
    plain |= (b | np.uint8(0x20)) == 0x65
    plain |= ~nonspace
    return bool(plain.all())


def _parse_fast(buf: bytearray, source: str) -> Skeleton | None:
    """Vectorised parse of a buffer padded with _PAD spaces each side; None if not plainly well-formed."""
    b = np.frombuffer(buf, np.uint8)
    nonspace = b > 32
    if len(b) <= 2 * _PAD or not _is_alphabet(b, nonspace):
        return None
    edges = np.flatnonzero(nonspace[1:] != nonspace[:-1])  # token starts and ends, alternating
    edges += 1
    if len(edges) == 0 or len(edges) % 2:
        return None
    edges = edges.reshape(-1, 2).T.copy()  # contiguous starts and ends
    starts, ends = edges[0], edges[1]
    # between tokens exactly one ' ', '\n' or '\r\n', and only CR/LF/space before and after them;
    # a token followed by a line break ends a row
    sep, nxt = b[ends], b[ends + 1]
    gap = starts[1:] - ends[:-1]
    single = (gap == 1) & ((sep[:-1] == 32) | (sep[:-1] == 10))
    single |= (gap == 2) & (sep[:-1] == 13) & (nxt[:-1] == 10)
    if not single.all() or buf[_PAD : starts[0]].strip(b" \r\n") or buf[ends[-1] : -_PAD].strip(b" \r\n"):
        return None
    line_end = sep != 32
    line_end[-1] = True
    last = np.flatnonzero(line_end)  # the last token of each line
    cnt = np.empty_like(last)  # tokens per line
    cnt[0] = last[0] + 1
    np.subtract(last[1:], last[:-1], out=cnt[1:])
    first = last - cnt + 1  # the first token of each line
    nlines = len(cnt)

    value, q1, ndl, neg, Lp = _decimal_tokens(buf, b, starts, ends)
    # Every alphabet byte other than a digit has bit 4 clear, so ndl == 0 is all digits and
    # ndl == 1 is a plain decimal iff that byte is the dot; the rest (exponents, '+', long
    # digit strings, stray signs) is converted one by one below or left to the strict parser.
    odd = (ndl > 1) | (Lp > 15) | (Lp <= ndl)
    odd |= (ndl == 1) & (b[ends - q1] != 46)

    def integers(i: np.ndarray | int) -> bool:  # plain non-negative integer tokens (exact in value)
        return bool(np.all(~odd[i] & (ndl[i] == 0) & ~neg[i]))

    # The structure: header; per frame a body count; per body info (10), joint count, 25 rows of
    # 12. Guess the body count lines (one-token lines other than the header and the joint count
    # lines), then require the file to be exactly what those counts describe.
    if cnt[0] != 1 or not integers(0):
        return None
    num_frames = int(value[0])
    one = cnt == 1
    one[0] = False
    one[1:] &= cnt[:-1] != _INFO_FIELDS
    count_lines = np.flatnonzero(one)
    if len(count_lines) != num_frames or not integers(first[count_lines]):
        return None
    per_frame = value[first[count_lines]].astype(np.intp)  # bodies in each frame
    frame_end = np.cumsum(1 + (2 + NUM_JOINTS) * per_frame) + 1  # the line after each frame
    if (frame_end[-1] if num_frames else 1) != nlines or not np.array_equal(count_lines[1:], frame_end[:-1]):
        return None
    occ_frame = np.repeat(np.arange(num_frames), per_frame)  # per body occurrence
    nth = np.arange(len(occ_frame)) - np.repeat(np.cumsum(per_frame) - per_frame, per_frame)
    info_lines = count_lines[occ_frame] + 1 + (2 + NUM_JOINTS) * nth
    expect = np.full(nlines, len(_FIELDS))
    expect[0] = 1
    expect[count_lines] = 1
    expect[info_lines] = _INFO_FIELDS
    expect[info_lines + 1] = 1
    if not np.array_equal(cnt, expect):
        return None
    ids = first[info_lines]
    jc = ids + _INFO_FIELDS
    if not (integers(jc) and (value[jc] == NUM_JOINTS).all()):
        return None
    occ_id = [buf[i:j].decode("ascii") for i, j in zip(starts[ids].tolist(), ends[ids].tolist())]
    frames = occ_frame.tolist()
    if not all(s.isdigit() for s in occ_id) or len(set(zip(frames, occ_id))) != len(occ_id):
        return None
    odd[ids] = False  # body IDs stay strings
    odd_i = np.flatnonzero(odd).tolist()
    for i in odd_i:
        v = _number(bytes(buf[starts[i] : ends[i]]))
        if v is None:
            return None
        with np.errstate(over="ignore"):  # beyond float32: inf, reported by _assemble
            value[i] = np.float32(v)
    idx = (ids[:, None] + np.arange(_INFO_FIELDS + 1, _INFO_FIELDS + 1 + NUM_JOINTS * len(_FIELDS))).ravel()
    values_OJF = value[idx].reshape(-1, NUM_JOINTS, len(_FIELDS))
    # a plain decimal of <= 15 characters is always finite in float32: only odd tokens can overflow
    return _assemble(source, num_frames, frames, occ_id, values_OJF, check_finite=bool(odd_i))


# --------------------------------------------------------------------------- sample assembly


def body_energy(skel: Skeleton, frames_TM: np.ndarray | None = None) -> np.ndarray:
    """Motion energy per body (M,): temporal variance of each joint's x, y, z over its frames, summed.

    ``frames_TM`` restricts the frames (default: where the body is present); a body seen in
    fewer than 2 of them has energy 0.
    """
    use_TM = skel.present if frames_TM is None else frames_TM & skel.present
    energy_M = np.zeros(skel.num_bodies)
    for m in range(skel.num_bodies):
        rows = use_TM[:, m]
        x_TJD = skel.xyz[:, m] if rows.all() else skel.xyz[rows, m]
        if len(x_TJD) >= 2:
            c_TF = x_TJD.reshape(len(x_TJD), -1).astype(np.float64)
            c_TF -= c_TF.mean(axis=0)
            energy_M[m] = np.einsum("tf,tf->", c_TF, c_TF) / len(c_TF)  # = sum of np.var over time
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
    meta: dict[str, Any] = {"setup": name.setup, "camera": name.camera, "subject": name.subject,
                            "replication": name.replication, "action": name.action}
    meta |= {
        "bodies": skel.num_bodies,
        "body_ids": " ".join(skel.body_ids[m] for m in chosen),
        "removed": "; ".join(f"{bid} {why}" for bid, why in removed),
        "num_removed": len(removed),
    }
    return Sample(id=sample_id, label=name.action - 1, streams={"x3d": x3d, "x2d": x2d, "tracking": trk}, meta=meta)


def ntu_sample(path: str, *, denoise: bool = False) -> Sample:
    """Read one ``.skeleton`` file and assemble its sample (the per-file job of the converter)."""
    return skeleton_to_sample(read_skeleton(path), Path(path).stem, denoise=denoise)


# --------------------------------------------------------------------------- the conversion


class NtuSourceError(ValueError):
    """A missing or empty ``--src``, duplicate sample names, or an unreadable ``--missing`` list."""


def _sample_id(path: str) -> str:
    return Path(path).stem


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
        listing.update(f"{f.relative_to(src)}\0{f.stat().st_size}\n".encode())
        try:
            name = NtuName.parse(f.stem)
        except NtuNameError as e:
            rejected.append({"id": f.stem, "reason": str(e)})
            continue
        if f.stem in missing_set:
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
    items, rejected, fingerprint = plan_conversion(src, classes=classes, missing=missing)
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
        epilog="Exit status: 0 done (rejected samples are listed in the manifest), 1 --out not writable "
        "or holding another conversion, 2 bad arguments or a missing/empty --src.",
    )
    p.add_argument("--src", required=True, help="directory searched recursively for *.skeleton files")
    p.add_argument("--out", required=True, help="dataset directory to write (manifest.json + shards)")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--denoise", action="store_true",
                   help="drop spurious bodies (length / spread rules of the public NTU preprocessing)")
    p.add_argument("--missing", default="official", metavar="FILE",
                   help="list of samples to exclude (default: the bundled official missing-skeleton list; "
                   "'none' keeps them)")
    p.add_argument("--classes", type=int, choices=(60, 120), default=60,
                   help="60: NTU RGB+D (actions > 60 and setups > 17 rejected); 120: NTU RGB+D 120")
    p.add_argument("--shard-size", type=int, default=1000, help="samples per shard (default 1000)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.workers < 1 or args.shard_size < 1:
        print("error: --workers and --shard-size must be >= 1", file=sys.stderr)
        return 2
    _tune_malloc()
    return cli.run_converter(
        lambda: convert_ntu(
            args.src, args.out, workers=args.workers, denoise=args.denoise,
            missing=None if args.missing == "none" else args.missing, classes=args.classes,
            shard_size=args.shard_size, progress=not args.no_progress, command=cli.command("data_prep.ntu", argv),
        ),
        args.out,
    )


if __name__ == "__main__":
    sys.exit(main())
