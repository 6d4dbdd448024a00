"""The built-in synthetic helicopter-marshalling dataset (numpy only, deterministic from a seed).

An articulated 3D skeleton (NTU-25 body plus a 21-point hand per side) performs the 9
helicopter marshalling signals (docs/SYNTHETIC.md), seen by a Kinect-like depth camera
and an OpenPose-like colour detector. Each sample holds paired streams:

    x3d       (T, 1, 25, 3) float32  Kinect camera-frame metres, with Kinect noise and tracking loss
    x2d       (T, 1, 25, 2) float32  x3d projected into the 1920x1080 colour image (pixels)
    tracking  (T, 1, 25)    int8     Kinect tracking state: 2 tracked, 1 inferred, 0 lost
    openpose  (T, 50, 3)    float32  body keypoints 0-7, left hand 21, right hand 21 (x, y, conf);
                                     undetected points are exactly (0, 0, 0)

and metadata ``subject``, ``view`` (0/1/2 = yaw -45/0/+45 degrees), ``yaw_deg``, ``seed``,
``index``, ``repetition``, ``left_handed``. ``make_sample`` is a pure function of (index,
seed): a dataset of N samples is the first N samples of any larger one. docs/SYNTHETIC.md
describes what is modelled; ``python -m data_prep.synthetic`` writes it to disk.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest.data.format import MANIFEST
from jaxgest.data.shards import DatasetWriter, Sample, StreamSpec, convert
from jaxgest.errors import UserError
from jaxgest.skeleton import layouts as skeleton

CLASSES = (
    "HoldOver", "Land", "LiftOff", "MoveDownward", "MoveForward",
    "MoveLeft", "MoveRight", "MoveUpward", "ReleaseSlingLoad",
)  # fmt: skip
GENERATOR_VERSION = (
    3  # bump whenever the output of make_sample changes (v1: development builds; v3: palms-only Up/Down)
)
DATASET_NAME = "synthetic-marshalling"

FPS = 30.0
MIN_FRAMES, MAX_FRAMES = 40, 128
NUM_SAMPLES = 1800  # the default set's size (the CLIs' --synthetic_samples, --num_samples)
IMAGE_SIZE = (1920, 1080)  # colour image (width, height), as NTU's colorX / colorY
FOCAL_PX = 1050.0  # Kinect v2 colour camera, fitted to NTU's colorX/Y vs x/z, y/z
PRINCIPAL_PX = (960.0, 540.0)
COLOR_BASELINE_M = 0.052  # colour camera sits beside the depth camera: NTU colorX ~ +15 px at 3.5 m
VIEW_YAWS_DEG = (-45, 0, 45)  # view index -> camera yaw, like NTU's three cameras
NUM_SUBJECTS = 40
# cross-view as NTU: train on the two side cameras (NTU's 2 and 3), test on the middle one (NTU's 1)
XVIEW_TRAIN_VIEWS = (0, 2)  # yaw -45 and +45
XVIEW_TEST_VIEWS = (1,)  # yaw 0: the performer faces this camera
SHARD_SIZE = 500

STREAMS = {
    "x3d": StreamSpec((1, 25, 3)),
    "x2d": StreamSpec((1, 25, 2)),
    "tracking": StreamSpec((1, 25), "int8"),
    "openpose": StreamSpec((skeleton.NUM_ONLINE_KEYPOINTS, 3)),
}

_J = {name: i for i, name in enumerate(skeleton.NTU25.joints)}
_R, _L = 0, 1  # arm index in the (T, 2, P) arm-parameter arrays
# per-arm pose parameters (angles in degrees, side-local frame: lateral / up / forward)
_E1, _A1, _E2, _A2, _NX, _NY, _NZ, _W, _C = range(9)
_NUM_ARM_PARAMS = 9
# rng stream tags, so subject, sample and noise draws never share a seed
_SUBJECT_STREAM, _SAMPLE_STREAM = 0x5B1EC7, 0x5A4B1E

# arms at the sides, hands together in front, behind the back, on the hips, arms folded
_REST_STYLES = ("hanging", "clasped", "behind", "hips", "folded")
_REST_STYLE_P = (0.4, 0.2, 0.15, 0.15, 0.1)


class SyntheticError(UserError):
    """Bad arguments to the generator, or a cache directory that is not a dataset of it."""


def is_xsub_test(subject: int) -> bool:
    """Cross-subject protocol: every third subject (2, 5, 8, ...) is a test subject (2:1 split)."""
    return subject % 3 == 2


def sample_plan(index: int) -> tuple[int, int, int, int]:
    """(subject, label, view, repetition) of sample ``index``: classes cycle fastest, then subjects.

    The view rotates with the repetition, so every (subject, class) pair is seen from all three
    cameras and each view holds the same number of samples per class.
    """
    label = index % len(CLASSES)
    subject = (index // len(CLASSES)) % NUM_SUBJECTS
    rep = index // (len(CLASSES) * NUM_SUBJECTS)
    view = (rep + subject + label) % len(VIEW_YAWS_DEG)
    return subject, label, view, rep


def sample_id(index: int) -> str:
    """The sample id: sortable by index and readable (subject, view, class)."""
    subject, label, view, _ = sample_plan(index)
    return f"{index:05d}-P{subject:02d}-V{view}-{CLASSES[label]}"


# --------------------------------------------------------------------------- subjects


@dataclasses.dataclass(frozen=True)
class Subject:
    """One performer: body proportions and habits, shared by all of their samples."""

    id: int
    seed: int
    height: float
    upper_arm: float
    forearm: float
    hand: float
    shoulder_half: float
    hip_half: float
    tempo: float  # multiplies every gesture frequency
    amplitude: float  # multiplies every gesture's range of motion
    elev_offset: tuple[float, float]  # per arm (R, L): habitual arm elevation error, degrees
    azim_offset: tuple[float, float]  # per arm: habitual forward/backward error, degrees
    arm_lag: float  # two-arm gestures: left arm phase lag in cycles
    left_handed: bool  # swaps the arms' roles in LiftOff, Land and ReleaseSlingLoad
    rest_style: str  # one of _REST_STYLES
    rest_abduction: float
    lean: float  # habitual forward lean, degrees
    sloppiness: float  # scales the random wobble of every movement


def subject_params(seed: int, subject: int) -> Subject:
    """The subject's body and habits, a pure function of (seed, subject)."""
    rng = np.random.default_rng([int(seed), _SUBJECT_STREAM, int(subject)])
    h = rng.uniform(1.55, 1.95)
    ratio = lambda mean, rel: mean * h * (1.0 + rel * rng.standard_normal())
    return Subject(
        id=int(subject),
        seed=int(seed),
        height=float(h),
        upper_arm=float(ratio(0.186, 0.04)),
        forearm=float(ratio(0.146, 0.04)),
        hand=float(ratio(0.108, 0.05)),
        shoulder_half=float(ratio(0.105, 0.06)),
        hip_half=float(ratio(0.052, 0.06)),
        tempo=float(np.exp(rng.uniform(np.log(0.8), np.log(1.25)))),
        amplitude=float(rng.uniform(0.65, 1.35)),
        elev_offset=tuple(float(v) for v in rng.normal(0.0, 4.0, 2) + rng.normal(0.0, 8.0)),
        azim_offset=tuple(float(v) for v in rng.normal(0.0, 4.0, 2) + rng.normal(0.0, 8.0)),
        arm_lag=float(rng.normal(0.0, 0.05)),
        left_handed=bool(rng.random() < 0.15),
        rest_style=str(rng.choice(_REST_STYLES, p=_REST_STYLE_P)),
        rest_abduction=float(rng.uniform(5.0, 16.0)),
        lean=float(rng.normal(2.0, 2.5)),
        sloppiness=float(rng.uniform(0.6, 1.4)),
    )


# --------------------------------------------------------------------------- timeline


@dataclasses.dataclass(frozen=True)
class _Timeline:
    """Frame times and the gesture's envelope / phase over them."""

    t_T: np.ndarray  # seconds
    act_T: np.ndarray  # 0 at rest, 1 while the gesture is performed (smooth ramps between)
    phase_T2: np.ndarray  # radians per arm: 0 .. 2*pi*cycles over the active part (repetitive gestures)
    throw_T: np.ndarray  # LiftOff: 0 before the throw, 1 after it
    cycles: float


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _wobble(
    rng: np.random.Generator, t_T: np.ndarray, scale: float, shape: tuple[int, ...] = (), fmax: float = 1.0
) -> np.ndarray:
    """Smooth random drift (sum of 3 random sinusoids per channel) with std about ``scale``."""
    n = 3
    f = rng.uniform(0.15, fmax, (n, *shape))
    ph = rng.uniform(0.0, 2 * np.pi, (n, *shape))
    a = rng.normal(0.0, 1.0, (n, *shape))
    t = t_T.reshape(-1, *([1] * (len(shape) + 1)))
    s = (a * np.sin(2 * np.pi * f * t + ph)).sum(1)
    return s * (scale * np.sqrt(2.0 / n))


_REPETITIVE_FREQ_HZ = {
    "MoveDownward": 1.2, "MoveUpward": 1.2, "MoveForward": 1.0, "MoveLeft": 1.0, "MoveRight": 1.0,
    "ReleaseSlingLoad": 1.1,
}  # fmt: skip


def _timeline(label: int, subj: Subject, rng: np.random.Generator) -> _Timeline:
    """Rest, ramp in, the gesture (held, repeated, or circles + throw), ramp out, rest."""
    name = CLASSES[label]
    tempo = subj.tempo * rng.uniform(0.92, 1.08)
    rest_pre = rng.uniform(0.05, 1.1)
    rest_post = rng.uniform(0.0, 0.7)
    ramp_in = rng.uniform(0.3, 0.5) / tempo
    ramp_out = rng.uniform(0.3, 0.5) / tempo
    budget = MAX_FRAMES / FPS - ramp_in - ramp_out - 0.2
    throw = hold = 0.0
    freq = 0.0
    if name in _REPETITIVE_FREQ_HZ:
        freq = _REPETITIVE_FREQ_HZ[name] * tempo
        cycles = float(rng.choice([2, 3, 4], p=[0.45, 0.4, 0.15]))
        while cycles > 2 and cycles / freq > budget:
            cycles -= 1
        freq = max(freq, cycles / budget)
        active = cycles / freq
    elif name == "LiftOff":
        freq = 0.9 * tempo
        cycles = float(rng.choice([1.0, 1.5, 2.0, 2.5]))
        throw, hold = rng.uniform(0.35, 0.5) / tempo, rng.uniform(0.2, 0.5)
        while cycles > 1 and cycles / freq + throw + hold > budget:
            cycles -= 0.5
        active = cycles / freq + throw + hold
    else:  # held signals
        cycles = 0.0
        active = rng.uniform(1.3, 2.9)  # about as long as the repeated signals: duration is no cue
    spare = MAX_FRAMES / FPS - (ramp_in + active + ramp_out)
    rest_pre, rest_post = (r * min(1.0, max(spare, 0.0) / (rest_pre + rest_post)) for r in (rest_pre, rest_post))
    total = rest_pre + ramp_in + active + ramp_out + rest_post
    T = int(np.clip(round(total * FPS), MIN_FRAMES, MAX_FRAMES))
    t = np.arange(T) / FPS
    a0, a1 = rest_pre, rest_pre + ramp_in
    b0 = a1 + active
    act = _smoothstep((t - a0) / ramp_in) * (1.0 - _smoothstep((t - b0) / ramp_out))
    # tempo drifts a little within a performance; phase still ends at exactly `cycles` turns
    rep_end = b0 - throw - hold
    rate = np.clip(1.0 + _wobble(rng, t, 0.08, fmax=0.5), 0.5, 1.5) * ((t >= a1) & (t < rep_end))
    cum = np.cumsum(rate) / max(rate.sum(), 1e-9)
    phase = 2 * np.pi * cycles * cum
    lag = 2 * np.pi * subj.arm_lag
    phase_T2 = np.stack([phase, np.clip(phase - lag, 0.0, 2 * np.pi * cycles)], axis=1)
    throw_T = _smoothstep((t - rep_end) / throw) if throw > 0 else np.zeros_like(t)
    return _Timeline(t, act, phase_T2, throw_T, cycles)


# --------------------------------------------------------------------------- gestures


def _arm(T: int, e1, a1, e2, a2, palm, w, c) -> np.ndarray:
    """(T, 9) arm parameters from scalars or (T,) arrays; palm is a (3,) or (T, 3) target normal."""
    out = np.empty((T, _NUM_ARM_PARAMS))
    for k, v in ((_E1, e1), (_A1, a1), (_E2, e2), (_A2, a2), (_W, w), (_C, c)):
        out[:, k] = v
    out[:, _NX : _NZ + 1] = palm
    return out


def _rest_arms(tl: _Timeline, subj: Subject, rng: np.random.Generator) -> np.ndarray:
    """(T, 2, 9) the relaxed pose before and after the signal: usually the subject's own rest style."""
    T = len(tl.t_T)
    arms = []
    style = subj.rest_style if rng.random() < 0.5 else str(rng.choice(_REST_STYLES))
    for side in (_R, _L):
        wob = _wobble(rng, tl.t_T, 2.0 * subj.sloppiness, (4,), fmax=0.6)
        if style == "folded":
            pose = (-62.0, 75.0, 5.0 + (4.0 if side == _R else -4.0), 172.0, (0.0, 0.0, -1.0), 0.0, 0.5)
        elif style == "clasped":
            pose = (-72.0, 40.0, -30.0, 150.0, (-0.3, 0.0, -1.0), 0.0, 0.5)
        elif style == "hips":
            pose = (-55.0, -25.0, -45.0, 150.0, (-1.0, 0.0, 0.0), 0.0, 0.2)
        elif style == "behind":
            pose = (-75.0, -30.0, -40.0, -130.0, (0.0, 0.0, 1.0), 0.0, 0.4)
        else:
            pose = (-90.0 + subj.rest_abduction, 8.0, -80.0, 40.0, (-1.0, 0.0, 0.15), 0.0, 0.35)
        e1, a1, e2, a2, palm, w, c = pose
        arms.append(_arm(T, e1 + wob[:, 0], a1 + wob[:, 1], e2 + wob[:, 2], a2 + wob[:, 3], palm, w, c))
    return np.stack(arms, axis=1)


def _wave(phase: np.ndarray) -> np.ndarray:
    """0 at whole cycles, 1 half-way: a smooth back-and-forth (slicing, circling)."""
    return 0.5 * (1.0 - np.cos(phase))


def _beat(phase: np.ndarray, stroke: float = 0.28, back: float = 0.42) -> np.ndarray:
    """One beat per cycle: a quick stroke out (0 -> 1), a slower return, then a dwell at 0.

    Signals such as "move upward" are a base pose with repeated strokes away from it, so
    the pose spends most of the time near the base: the direction of the stroke, not the
    average pose, tells the classes apart.
    """
    u = np.mod(phase / (2 * np.pi), 1.0)
    return _smoothstep(u / stroke) * (1.0 - _smoothstep((u - stroke) / back))


def _saw(phase: np.ndarray, stroke: float = 0.3) -> np.ndarray:
    """A quick stroke from 0 to 1 (first ``stroke`` of the cycle), then a slow return to 0.

    ``_saw(-phase)`` is the same movement played backwards: a slow rise and a quick fall.
    """
    u = np.mod(phase / (2 * np.pi), 1.0)
    return _smoothstep(u / stroke) * (1.0 - _smoothstep((u - stroke) / (1.0 - stroke)))


def _gesture_arms(
    label: int, tl: _Timeline, subj: Subject, amp: float, rng: np.random.Generator
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """(T, 2, 9) arm parameters of the gesture itself, and torso offsets (lean, twist) in degrees."""
    name = CLASSES[label]
    T = len(tl.t_T)
    # habits: the subject's own offsets, their way of doing this signal, and this take's
    style = np.random.default_rng([subj.seed, _SUBJECT_STREAM, subj.id, label]).normal(0.0, 12.0, 2)
    eo = np.asarray(subj.elev_offset) + style[0] + rng.normal(0.0, 4.0, 2)
    ao = np.asarray(subj.azim_offset) + style[1] + rng.normal(0.0, 4.0, 2)
    jit = _wobble(rng, tl.t_T, 2.5 * subj.sloppiness, (2, 4), fmax=1.2)  # execution wobble per arm and angle
    lean = np.zeros(T)
    twist = np.zeros(T)
    arms = np.zeros((T, 2, _NUM_ARM_PARAMS))
    dom, off = (_L, _R) if subj.left_handed else (_R, _L)

    def put(side: int, e1, a1, e2, a2, palm, w, c) -> None:
        j = jit[:, side]
        e, a = eo[side], ao[side]
        arms[:, side] = _arm(T, e1 + e + j[:, 0], a1 + a + j[:, 1], e2 + e + j[:, 2], a2 + a + j[:, 3], palm, w, c)

    if name == "HoldOver":  # arms extended sideways, fists closed, held
        for s in (_R, _L):
            put(s, 0.0, 5.0, 2.0, 5.0, (0.0, -1.0, 0.0), 0.0, 1.0)
    elif name == "Land":  # arms crossed, extended down in front
        for s in (_R, _L):
            front = 5.0 if s == dom else -3.0  # the dominant arm crosses in front
            put(s, -50.0, 105.0 + front, -36.0, 153.0, (0.0, 0.3, -1.0), 0.0, 0.25)
        lean += 4.0
    elif name in ("MoveUpward", "MoveDownward"):  # arms sideways, palms up / down, beckoning up / down
        # v3: the signals differ in the palms (FM 21-60: "palms up" / "palms down"). With the arms
        # sideways the palm shows as the thumb behind / in front of the hand, a depth cue: a camera
        # facing the performer sees it hardly at all in 2D. The up-and-down movement is the same
        # in both; its asymmetry (which stroke is the quick one) is the take's own habit and only
        # weakly follows the signal (v2 tied it to the class, a cue every view shows in 2D).
        sign = 1.0 if name == "MoveUpward" else -1.0
        stroke = float(np.clip(0.5 - 0.05 * sign + rng.normal(0.0, 0.12), 0.25, 0.75))
        for s in (_R, _L):
            ph = tl.phase_T2[:, s]
            e1 = 60.0 * amp * (_saw(ph, stroke) - 0.5)
            e2 = 60.0 * amp * (_saw(ph - 0.5, stroke) - 0.5)  # the forearm trails the stroke
            # the relaxed hand trails the arm the same way in the world whichever way the palm faces
            # (flexion bends towards the palm, so its sign follows the palm)
            bend = 15.0 * (_saw(ph - 0.8, stroke) - 0.5)
            put(s, e1, 3.0, e2, 3.0, (0.0, sign, 0.0), sign * bend, 0.05)  # flat open hands
    elif name == "MoveForward":  # arms a little forward-aside, palms back, forearms beckon up and back
        for s in (_R, _L):
            w = _beat(tl.phase_T2[:, s])
            whip = _beat(tl.phase_T2[:, s] - 0.5)
            put(
                s, -8.0 + 8.0 * amp * w, 30.0, 2.0 + 70.0 * amp * w, 30.0 - 25.0 * w, (0.0, 0.2, -1.0), 35.0 * whip, 0.1
            )
        lean += 2.0 * _beat(tl.phase_T2[:, _R])
    elif name in ("MoveLeft", "MoveRight"):  # one arm points sideways; the other sweeps across, same way
        point, sweep = (_L, _R) if name == "MoveLeft" else (_R, _L)
        put(point, 2.0, 0.0, 3.0, 0.0, (0.0, -1.0, 0.3), 0.0, 0.5)
        w = _beat(tl.phase_T2[:, sweep])
        put(
            sweep,
            8.0 + 12.0 * w,
            5.0 + 120.0 * amp * w,
            10.0 + 10.0 * w,
            5.0 + 150.0 * amp * w,
            (-1.0, 0.0, 0.2),
            0.0,
            0.1,
        )
        # the trunk turns with the sweep: towards the pointing side
        twist += (7.0 if name == "MoveLeft" else -7.0) * w
    elif name == "LiftOff":  # dominant hand circles overhead, then throws towards take-off direction
        ph = tl.phase_T2[:, dom]
        s = tl.throw_T
        circ = (
            (68.0 + 8.0 * np.sin(ph)),
            (30.0 + 45.0 * amp * np.cos(ph)),
            (78.0 + 6.0 * np.sin(ph + 0.5)),
            (40.0 + 50.0 * amp * np.cos(ph)),
        )
        throw_pose = (18.0, 70.0, 20.0, 70.0)
        e1, a1, e2, a2 = ((1 - s) * c + s * tp for c, tp in zip(circ, throw_pose))
        palm = (1 - s)[:, None] * np.array([-1.0, 0.0, 0.3]) + s[:, None] * np.array([0.0, -1.0, 0.0])
        put(dom, e1, a1, e2, a2, palm, 0.0, 0.5 - 0.4 * s)
        put(off, -75.0, 10.0, -70.0, 35.0, (-1.0, 0.0, 0.15), 0.0, 0.35)
        lean += 6.0 * s
        twist += (-4.0 if dom == _R else 4.0) * s
    elif name == "ReleaseSlingLoad":  # off arm forward, fist; dominant hand palm down slices below it
        put(off, 0.0, 88.0, 1.0, 90.0, (-0.5, -1.0, 0.0), 0.0, 1.0)
        w = _wave(tl.phase_T2[:, dom])
        put(dom, -45.0, 65.0 + 35.0 * amp * w, -5.0, 95.0 + 70.0 * amp * w, (0.0, -1.0, 0.0), 0.0, 0.0)
        lean += 3.0
    else:  # pragma: no cover - CLASSES and this table are edited together
        raise SyntheticError(f"no motion model for class {name!r}")
    return arms, {"lean": lean, "twist": twist}


# --------------------------------------------------------------------------- kinematics


def _direction(e_deg: np.ndarray, a_deg: np.ndarray) -> np.ndarray:
    """Unit vectors (..., 3) in the side-local frame (lateral, up, forward) from elevation / azimuth.

    Azimuth 0 points outwards, 90 forwards, beyond 90 across the front of the body.
    """
    e, a = np.radians(e_deg), np.radians(a_deg)
    return np.stack([np.cos(e) * np.cos(a), np.sin(e), np.cos(e) * np.sin(a)], axis=-1)


def _normalize(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-9)


# Canonical right hand, in hand lengths, coordinates (along fingers d, towards thumb t, out of palm n).
_FINGERS = (  # (MCP d, MCP t, fan angle in degrees, phalanx lengths)
    (0.42, 0.09, 5.0, (0.22, 0.13, 0.11)),  # index
    (0.44, 0.01, 0.0, (0.25, 0.16, 0.13)),  # middle: the tip is ~1 hand length out
    (0.42, -0.07, -5.0, (0.23, 0.14, 0.11)),  # ring
    (0.38, -0.14, -11.0, (0.18, 0.11, 0.10)),  # pinky
)
_THUMB_OPEN = np.array([(0.10, 0.12, 0.03), (0.20, 0.24, 0.06), (0.30, 0.32, 0.07), (0.40, 0.39, 0.07)])
_THUMB_FIST = np.array([(0.10, 0.11, 0.04), (0.20, 0.17, 0.11), (0.29, 0.11, 0.17), (0.37, 0.03, 0.19)])
_PALM_CENTRE = np.array([0.30, -0.01, 0.0])  # Kinect's Hand joint


_MCP = np.array([(md, mt, 0.0) for md, mt, _, _ in _FINGERS])  # (4, 3)
_FAN = np.radians([fan for _, _, fan, _ in _FINGERS])  # (4,)
_PHALANX = np.array([lengths for _, _, _, lengths in _FINGERS])  # (4 fingers, 3 segments)
_FLEX_OPEN = np.radians([5.0, 8.0, 5.0])  # MCP, PIP, DIP flexion of a relaxed open hand
_FLEX_FIST = np.radians([80.0, 95.0, 65.0])  # extra flexion of a fist


def _hand_coefficients(curl_T: np.ndarray) -> np.ndarray:
    """(T, 21, 3) hand-21 keypoints in (d, t, n) hand lengths for a finger curl in [0, 1] (1 = fist)."""
    T = len(curl_T)
    c = curl_T[:, None, None]
    out = np.zeros((T, 21, 3))
    out[:, 1:5] = (1 - c) * _THUMB_OPEN + c * _THUMB_FIST
    phi = np.cumsum(_FLEX_OPEN + curl_T[:, None] * _FLEX_FIST, axis=1)[:, None, :]  # (T, 1, 3 segments)
    spread = (_FAN[None, :] * (1.0 - 0.6 * curl_T[:, None]))[:, :, None]  # (T, 4, 1): fingers close up in a fist
    steps = _PHALANX[None, :, :, None] * np.stack(
        [np.cos(phi) * np.cos(spread), np.cos(phi) * np.sin(spread), np.sin(phi) + 0 * spread], axis=-1
    )  # (T, 4, 3, 3)
    joints = _MCP[None, :, None, :] + np.cumsum(steps, axis=2)  # (T, 4 fingers, 3 joints beyond the MCP, 3)
    fingers = np.concatenate([np.broadcast_to(_MCP[None, :, None, :], (T, 4, 1, 3)), joints], axis=2)
    out[:, 5:] = fingers.reshape(T, 16, 3)
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis (np.cross is slow on small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _arm_points(params_TP: np.ndarray, subj: Subject) -> dict[str, np.ndarray]:
    """Side-local arm keypoints relative to the shoulder: elbow, wrist, NTU hand joints, hand-21."""
    u = _direction(params_TP[:, _E1], params_TP[:, _A1])
    f = _direction(params_TP[:, _E2], params_TP[:, _A2])
    elbow = subj.upper_arm * u
    wrist = elbow + subj.forearm * f
    target = params_TP[:, _NX : _NZ + 1]
    n0 = target - (target * f).sum(-1, keepdims=True) * f
    # a palm target parallel to the forearm has no orthogonal part: fall back to "palm down"
    fallback = _cross(f, np.array([1.0, 0.0, 0.0]))
    degenerate = np.linalg.norm(n0, axis=-1, keepdims=True) < 1e-3
    n0 = _normalize(np.where(degenerate, fallback, n0))
    w = np.radians(params_TP[:, _W])[:, None]
    d = np.cos(w) * f + np.sin(w) * n0  # wrist flexion bends the fingers towards the palm side
    n = -np.sin(w) * f + np.cos(w) * n0
    t = _cross(n, d)  # thumb side of a right hand; the left arm is mirrored afterwards
    coef = _hand_coefficients(np.clip(params_TP[:, _C], 0.0, 1.0))
    basis = np.stack([d, t, n], axis=1)  # (T, 3 axes, 3 xyz)
    hand21 = wrist[:, None] + subj.hand * np.matmul(coef, basis)
    centre = wrist + subj.hand * (_PALM_CENTRE[None, :, None] * basis).sum(1)
    c = np.clip(params_TP[:, _C], 0.0, 1.0)[:, None]
    tip = (1 - c) * hand21[:, 12] + c * hand21[:, 10]  # Kinect's hand tip: middle fingertip, knuckle for a fist
    return {"elbow": elbow, "wrist": wrist, "hand": centre, "tip": tip, "thumb": hand21[:, 4], "hand21": hand21}


def _rotate_x(p: np.ndarray, deg_T: np.ndarray) -> np.ndarray:
    """Rotate (T, P, 3) points about the lateral axis: positive leans the top forwards (+z)."""
    a = np.radians(deg_T)[:, None]
    y, z = p[..., 1], p[..., 2]
    return np.stack([p[..., 0], y * np.cos(a) - z * np.sin(a), z * np.cos(a) + y * np.sin(a)], axis=-1)


def _rotate_y(p: np.ndarray, deg_T: np.ndarray) -> np.ndarray:
    """Rotate (T, P, 3) points about the vertical axis: positive brings +x towards +z."""
    a = np.radians(deg_T)[:, None]
    x, z = p[..., 0], p[..., 2]
    return np.stack([x * np.cos(a) - z * np.sin(a), p[..., 1], x * np.sin(a) + z * np.cos(a)], axis=-1)


def _body(
    arms_T2P: np.ndarray, torso: dict[str, np.ndarray], subj: Subject, t_T: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body-frame keypoints (x right, y up, z forward, origin on the floor below the pelvis).

    Returns NTU-25 (T, 25, 3), the OpenPose nose (T, 3) and hands (T, 2, 21, 3) as (left, right).
    """
    T = len(t_T)
    h = subj.height
    sway = _wobble(rng, t_T, 0.012, (3,), fmax=0.5) * np.array([1.0, 0.3, 0.6])  # weight shifts
    j = np.zeros((T, 25, 3))
    sh = subj.shoulder_half
    upper = {  # torso-local positions, before lean and twist
        "SpineBase": (0.0, 0.52 * h, 0.0),
        "SpineMid": (0.0, 0.655 * h, -0.01 * h),
        "SpineShoulder": (0.0, 0.805 * h, 0.0),
        "Neck": (0.0, 0.845 * h, 0.005 * h),
        "Head": (0.0, 0.915 * h, 0.015 * h),
        "ShoulderRight": (sh, 0.79 * h, -0.005 * h),
        "ShoulderLeft": (-sh, 0.79 * h, -0.005 * h),
    }
    for name, p in upper.items():
        j[:, _J[name]] = p
    nose = np.broadcast_to(np.array([0.0, 0.90 * h, 0.07 * h]), (T, 3)).copy()
    hands = np.zeros((T, 2, 21, 3))
    for side, suffix, mirror in ((_R, "Right", 1.0), (_L, "Left", -1.0)):
        pts = _arm_points(arms_T2P[:, side], subj)
        m = np.array([mirror, 1.0, 1.0])
        shoulder = j[:, _J[f"Shoulder{suffix}"]]
        j[:, _J[f"Elbow{suffix}"]] = shoulder + m * pts["elbow"]
        j[:, _J[f"Wrist{suffix}"]] = shoulder + m * pts["wrist"]
        j[:, _J[f"Hand{suffix}"]] = shoulder + m * pts["hand"]
        j[:, _J[f"HandTip{suffix}"]] = shoulder + m * pts["tip"]
        j[:, _J[f"Thumb{suffix}"]] = shoulder + m * pts["thumb"]
        hands[:, 1 - side] = shoulder[:, None] + m * pts["hand21"]  # stored (left, right)
    # lean and twist the upper body about the pelvis
    base = j[:, _J["SpineBase"]].copy()[:, None]
    upper_idx = [i for i in range(25) if i not in _LEG_JOINTS and i != _J["SpineBase"]]
    lean = subj.lean + torso["lean"] + _wobble(rng, t_T, 1.0, fmax=0.4)
    twist = torso["twist"] + _wobble(rng, t_T, 1.5, fmax=0.4)

    def pose(p: np.ndarray) -> np.ndarray:
        return _rotate_y(_rotate_x(p - base, lean), twist) + base

    j[:, upper_idx] = pose(j[:, upper_idx])
    nose = pose(nose[:, None])[:, 0]
    hands = pose(hands.reshape(T, 42, 3)).reshape(T, 2, 21, 3)
    legs = {  # (lateral, height, forward) in body heights, right side; the left mirrors it
        "Hip": (subj.hip_half / h, 0.50, 0.0),
        "Knee": (0.055, 0.285, 0.012),
        "Ankle": (0.058, 0.045, -0.01),
        "Foot": (0.065, 0.015, 0.06),
    }
    for name, (x, y, z) in legs.items():
        j[:, _J[f"{name}Right"]] = (x * h, y * h, z * h)
        j[:, _J[f"{name}Left"]] = (-x * h, y * h, z * h)
    # the pelvis carries the sway fully, the feet stay planted
    weight = np.ones(25)
    weight[[_J["KneeLeft"], _J["KneeRight"]]] = 0.5
    weight[[_J[n] for n in ("AnkleLeft", "AnkleRight", "FootLeft", "FootRight")]] = 0.0
    j += weight[None, :, None] * sway[:, None]
    nose += sway
    hands += sway[:, None, None]
    return j, nose, hands


_LEG_JOINTS = frozenset(
    _J[n] for n in ("HipLeft", "KneeLeft", "AnkleLeft", "FootLeft", "HipRight", "KneeRight", "AnkleRight", "FootRight")
)


# --------------------------------------------------------------------------- camera


@dataclasses.dataclass(frozen=True)
class Camera:
    """Where the Kinect stands relative to the performer."""

    yaw_deg: float  # rotation of the performer about the vertical, as seen by the camera
    distance: float  # metres from the camera to the performer
    lateral: float  # metres, performer's offset along the camera's x
    height: float  # camera height above the floor, metres
    tilt_deg: float  # camera pitched down by this much


def _camera(view: int, rng: np.random.Generator) -> Camera:
    distance = rng.uniform(2.4, 4.0)
    height = rng.uniform(0.6, 1.8)
    return Camera(
        yaw_deg=float(VIEW_YAWS_DEG[view] + rng.normal(0.0, 10.0)),  # the performer never faces exactly
        distance=float(distance),
        lateral=float(rng.uniform(-0.35, 0.35)),
        height=float(height),
        tilt_deg=float(np.degrees(np.arctan2(height - rng.uniform(1.0, 1.2), distance)) + rng.normal(0.0, 2.0)),
    )


def to_camera(p_body: np.ndarray, cam: Camera) -> np.ndarray:
    """Body-frame points (..., 3) -> Kinect camera frame (x to the camera's left, y up, z depth).

    As in NTU, a performer facing the camera has their right side at +x. Positive yaw brings
    the performer's right side nearer the camera (the camera stands ahead and to their right).
    """
    p = np.asarray(p_body, dtype=np.float64)
    x, y, z = p[..., 0], p[..., 1], -p[..., 2]  # facing the camera: forward is -z
    a = np.radians(cam.yaw_deg)
    x, z = x * np.cos(a) + z * np.sin(a), -x * np.sin(a) + z * np.cos(a)
    x, y, z = x + cam.lateral, y - cam.height, z + cam.distance
    b = np.radians(cam.tilt_deg)
    return np.stack([x, y * np.cos(b) + z * np.sin(b), -y * np.sin(b) + z * np.cos(b)], axis=-1)


def project(x_cam: np.ndarray) -> np.ndarray:
    """Camera-frame metres (..., 3) -> colour-image pixels (..., 2), as NTU's colorX / colorY."""
    x, y, z = x_cam[..., 0], x_cam[..., 1], np.maximum(x_cam[..., 2], 1e-3)
    u = PRINCIPAL_PX[0] + FOCAL_PX * (x + COLOR_BASELINE_M) / z
    v = PRINCIPAL_PX[1] - FOCAL_PX * y / z
    return np.stack([u, v], axis=-1)


# --------------------------------------------------------------------------- sensor models

# Kinect per-joint noise (metres): hands and especially hand tips / thumbs are the least stable
_KINECT_SIGMA = np.full(25, 0.007)
_KINECT_SIGMA[[_J["ElbowLeft"], _J["ElbowRight"]]] = 0.010
_KINECT_SIGMA[[_J["WristLeft"], _J["WristRight"]]] = 0.012
_KINECT_SIGMA[[_J["HandLeft"], _J["HandRight"]]] = 0.015
_KINECT_SIGMA[[_J[n] for n in ("HandTipLeft", "HandTipRight", "ThumbLeft", "ThumbRight")]] = 0.025
# only the arms can hide behind the trunk; the trunk's own joints are always seen
_OCCLUDABLE = np.zeros(25, bool)
_OCCLUDABLE[
    [_J[f"{n}{side}"] for n in ("Elbow", "Wrist", "Hand", "HandTip", "Thumb") for side in ("Left", "Right")]
] = True
_ARM_CHAINS = {
    side: [_J[f"{n}{side}"] for n in ("Elbow", "Wrist", "Hand", "HandTip", "Thumb")] for side in ("Left", "Right")
}


def _occluded(x_cam: np.ndarray, torso_cam: np.ndarray, half_width: float) -> np.ndarray:
    """(T, P) whether points lie behind the torso as the camera sees it (self-occlusion)."""
    top, mid, base = torso_cam[:, 0], torso_cam[:, 1], torso_cam[:, 2]  # SpineShoulder, SpineMid, SpineBase
    z = mid[:, None, 2]
    rx = x_cam[..., 0] / x_cam[..., 2] - mid[:, None, 0] / mid[:, None, 2]
    ry = x_cam[..., 1] / x_cam[..., 2]
    lo = base[:, None, 1] / base[:, None, 2] - 0.05 / z
    hi = top[:, None, 1] / top[:, None, 2] + 0.02 / z
    inside = (np.abs(rx) < half_width / z) & (ry > lo) & (ry < hi)
    return inside & (x_cam[..., 2] > z + 0.10)  # deeper than the trunk's back half


def _smooth_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Unit-variance noise correlated over ~3 frames along axis 0 (sensor smoothing)."""
    white = rng.standard_normal((shape[0] + 2, *shape[1:]))
    s = 0.25 * white[:-2] + 0.5 * white[1:-1] + 0.25 * white[2:]
    return s / np.sqrt(0.375)


def _knot_noise(rng: np.random.Generator, T: int, scale: float, shape: tuple[int, ...], every: int) -> np.ndarray:
    """(T, *shape) slow noise: random knots every ``every`` frames, linearly interpolated."""
    knots = scale * rng.standard_normal((T // every + 2, *shape))
    pos = np.arange(T) / every
    i0 = pos.astype(np.int64)
    frac = (pos - i0).reshape(-1, *([1] * len(shape)))
    return knots[i0] * (1 - frac) + knots[i0 + 1] * frac


def _episodes(rng: np.random.Generator, T: int, share: float, every: int = 10) -> np.ndarray:
    """(T,) bool: about ``share`` of the frames, in stretches of several frames."""
    if share < 0.02:
        return np.zeros(T, bool)
    field = _knot_noise(rng, T, 1.0, (), every=every)
    return field < np.quantile(field, share)


_TIP_THUMB = {side: (_J[f"Hand{side}"], _J[f"HandTip{side}"], _J[f"Thumb{side}"]) for side in ("Left", "Right")}


def _kinect_hand_tips(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Kinect v2's least reliable joints: hand tips and thumbs (a few depth pixels each).

    Per take they sit a few cm off; for stretches of frames the thumb is found on the wrong
    side of the hand (mirrored about the hand axis), the error that makes palm up and palm
    down hard to tell from Kinect data.
    """
    T = x.shape[0]
    for hand, tip, thumb in _TIP_THUMB.values():
        x[:, tip] += rng.normal(0.0, 0.035, 3)
        x[:, thumb] += rng.normal(0.0, 0.035, 3)
        flipped = _episodes(rng, T, rng.uniform(0.0, 0.3))
        collapsed = _episodes(rng, T, rng.uniform(0.0, 0.2))  # the tip found at the palm: hand "closed"
        x[:, tip] = np.where(collapsed[:, None], x[:, hand] + 0.35 * (x[:, tip] - x[:, hand]), x[:, tip])
        axis = _normalize(x[:, tip] - x[:, hand])
        rel = x[:, thumb] - x[:, hand]
        along = (rel * axis).sum(-1, keepdims=True) * axis
        x[:, thumb] = np.where(flipped[:, None], x[:, hand] + 2 * along - rel, x[:, thumb])
    return x


def _kinect(true_cam: np.ndarray, occluded_T25: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Kinect-like measurement of (T, 25, 3) camera-frame joints: noise, inferred joints, lost frames."""
    T = true_cam.shape[0]
    depth_gain = (true_cam[..., 2:3] / 3.0) ** 1.5  # depth noise grows with distance
    sigma = _KINECT_SIGMA[None, :, None] * np.concatenate([np.ones((T, 25, 2)), 1.5 * depth_gain], axis=-1)
    x = true_cam + sigma * _smooth_noise(rng, (T, 25, 3))
    x = _kinect_hand_tips(x, rng)
    inferred = occluded_T25.copy()
    # tracking glitches of one arm's distal joints (fast motion, clothing), independent of occlusion
    for _ in range(rng.poisson(0.8)):
        side = "Left" if rng.random() < 0.5 else "Right"
        start = rng.integers(0, T)
        stop = min(T, start + rng.integers(3, 16))
        chain = _ARM_CHAINS[side][int(rng.integers(0, 2)) :]
        inferred[start:stop, chain] = True
    if inferred.any():
        drift = _knot_noise(rng, T, 0.04, (25, 3), every=8) + 0.02 * rng.standard_normal((T, 25, 3))
        x = np.where(inferred[..., None], x + drift, x)
    tracking = np.where(inferred, 1, 2).astype(np.int8)
    if rng.random() < 0.04:  # the body is lost for a few frames: Kinect reports nothing
        start = rng.integers(0, T - 3)
        stop = start + rng.integers(1, 4)
        x[start:stop] = 0.0
        tracking[start:stop] = 0
    return x, tracking


# BODY_25 keypoints 1-7 from NTU joints (OpenPose's neck is the shoulder midpoint: Kinect's SpineShoulder)
_OP_BODY_FROM_NTU = [
    _J[n]
    for n in ("SpineShoulder", "ShoulderRight", "ElbowRight", "WristRight", "ShoulderLeft", "ElbowLeft", "WristLeft")
]


def _hand_detector_errors(
    hands_px: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Systematic errors of OpenPose's hand keypoints on (T, 2, 21, 2) true pixels (left, right).

    Per hand and take a detection quality (resolution, light, motion: 0.3..1); stretches
    of frames where the hand is read mirrored about its axis (palm and back of a hand look
    alike in 2D, so the thumb lands on the wrong side) and, more so for poor quality, where
    the fingers collapse into the palm; per-take offsets of the hand box and of each
    keypoint. Unlike white jitter these do not average out over a take.

    Returns the distorted pixels, the hand length in pixels (T, 2), the quality (2,) and
    (T, 2) whether a frame is mirrored or collapsed.
    """
    T = hands_px.shape[0]
    out = hands_px.copy()
    size = np.linalg.norm(hands_px[:, :, 9] - hands_px[:, :, 0], axis=-1) / 0.44  # wrist to middle MCP ~0.44 H
    quality = rng.uniform(0.3, 1.0, 2)
    unsure = np.zeros((T, 2), bool)
    for k in (0, 1):
        wrist = out[:, k, :1]
        axis = _normalize(out[:, k, 9:10] - wrist)
        rel = out[:, k] - wrist
        mirrored = wrist + 2 * (rel * axis).sum(-1, keepdims=True) * axis - rel
        flip = _episodes(rng, T, rng.uniform(0.0, 0.4))
        out[:, k] = np.where(flip[:, None, None], mirrored, out[:, k])
        centre = out[:, k, [0, 5, 9, 13, 17]].mean(1, keepdims=True)
        collapse = _episodes(rng, T, rng.uniform(0.0, 0.5) * (1.0 - quality[k]))
        out[:, k] = np.where(collapse[:, None, None], centre + 0.5 * (out[:, k] - centre), out[:, k])
        bias = rng.normal(0.0, 0.06, 2) + rng.normal(0.0, 0.04 + 0.06 * (1.0 - quality[k]), (21, 2))
        out[:, k] += bias * size[:, k, None, None]
        unsure[:, k] = flip | collapse
    return out, size, quality, unsure


def _openpose(
    body8_cam: np.ndarray,
    hands_cam: np.ndarray,
    body_occ: np.ndarray,
    hands_occ: np.ndarray,
    palm_n_cam: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """OpenPose-like (T, 50, 3) detections from true camera-frame points: jitter, confidences, misses.

    body8_cam (T, 8, 3) in BODY_25 order 0-7; hands_cam (T, 2, 21, 3) as (left, right);
    palm_n_cam (T, 2, 3) palm normals (edge-on hands are detected worse).
    """
    T = body8_cam.shape[0]
    body_px = project(body8_cam)
    hands_px = project(hands_cam)
    scale_px = FOCAL_PX * 0.5 / np.maximum(body8_cam[:, 1:2, 2], 0.5)  # pixels per half metre at the neck
    speed_b = np.linalg.norm(np.diff(body_px, axis=0, prepend=body_px[:1]), axis=-1)  # px / frame
    speed_h = np.linalg.norm(np.diff(hands_px[:, :, 0], axis=0, prepend=hands_px[:1, :, 0]), axis=-1)  # (T, 2)
    # detections: jitter grows with motion blur; occluded joints are displaced more
    sig_b = 0.012 * scale_px + 0.12 * speed_b + 6.0 * body_occ
    body = body_px + sig_b[..., None] * rng.standard_normal((T, 8, 2))
    hands_px, size_h, q_h, unsure = _hand_detector_errors(hands_px, rng)
    sig_h = (0.03 + 0.10 * (1.0 - q_h))[None, :, None] * size_h[:, :, None]
    sig_h = sig_h + 0.10 * speed_h[:, :, None] + 3.0 * hands_occ
    hands = hands_px + sig_h[..., None] * rng.standard_normal((T, 2, 21, 2))
    conf_b = np.clip(0.86 - 0.35 * body_occ - 0.008 * speed_b + 0.06 * rng.standard_normal((T, 8)), 0.05, 0.99)
    view_dir = _normalize(hands_cam[:, :, 0])
    edge_on = 1.0 - np.abs((palm_n_cam * view_dir).sum(-1))  # (T, 2): 1 when the palm is seen edge-on
    quality = 0.35 + 0.4 * q_h - 0.25 * edge_on - 0.006 * speed_h - 0.3 * hands_occ.mean(-1) - 0.15 * unsure
    conf_h = np.clip(quality[..., None] + 0.08 * rng.standard_normal((T, 2, 21)), 0.05, 0.95)
    # misses: occluded joints mostly; elbows and wrists in fast motion; random dropouts
    p_miss_b = 0.01 + 0.6 * body_occ + np.where(np.isin(np.arange(8), [3, 4, 6, 7]), 0.002 * speed_b, 0.0)
    miss_b = rng.random((T, 8)) < p_miss_b
    # whole-hand misses come in bursts (a two-state chain); no wrist, no hand box
    p_start = np.clip(0.01 + 0.06 * edge_on + 0.002 * speed_h + 0.3 * hands_occ.mean(-1), 0.0, 0.9)
    u = rng.random((T, 2)).tolist()
    p_list = p_start.tolist()
    states = []
    lost = [False, False]
    for t in range(T):  # python scalars: a numpy call per frame would cost more than the whole chain
        lost = [(u[t][k] > 0.3) if lost[k] else (u[t][k] < p_list[t][k]) for k in (0, 1)]
        states.append(lost)
    hand_lost = np.asarray(states, bool).reshape(T, 2)
    hand_lost |= miss_b[:, [7, 4]]  # (left, right) hands need their wrists (BODY_25 7 = LWrist, 4 = RWrist)
    miss_h = hand_lost[..., None] | (rng.random((T, 2, 21)) < 0.03 + 0.3 * (conf_h < 0.2))
    kp_body = np.concatenate([body, conf_b[..., None]], axis=-1)
    kp_hands = np.concatenate([hands, conf_h[..., None]], axis=-1)
    kp_body[miss_b] = 0.0
    kp_hands[miss_h] = 0.0
    kp = skeleton.assemble_openpose(kp_body, kp_hands[:, 0], kp_hands[:, 1])
    outside = (kp[..., 0] < 0) | (kp[..., 0] >= IMAGE_SIZE[0]) | (kp[..., 1] < 0) | (kp[..., 1] >= IMAGE_SIZE[1])
    kp[outside] = 0.0
    return kp


# --------------------------------------------------------------------------- one sample


@dataclasses.dataclass(frozen=True)
class Clean:
    """The noise-free performance of one sample (what the sensors measure), for plots and tests."""

    ntu_body: np.ndarray  # (T, 25, 3) body frame (x right, y up, z forward; metres)
    hands_body: np.ndarray  # (T, 2, 21, 3) body frame, (left, right)
    ntu_cam: np.ndarray  # (T, 25, 3) camera frame
    hands_cam: np.ndarray  # (T, 2, 21, 3) camera frame, (left, right)
    camera: Camera


def _check_args(index: int, seed: int, num_samples: int) -> None:
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SyntheticError(f"seed must be a non-negative integer, got {seed!r}")
    if not isinstance(num_samples, (int, np.integer)) or num_samples < 1:
        raise SyntheticError(f"num_samples must be a positive integer, got {num_samples!r}")
    if not 0 <= index < num_samples:
        raise SyntheticError(f"sample index {index} outside 0..{num_samples - 1}")


def generate(index: int, *, seed: int, num_samples: int) -> tuple[Sample, Clean]:
    """Sample ``index`` and its noise-free performance."""
    _check_args(index, seed, num_samples)
    subject, label, view, rep = sample_plan(index)
    subj = subject_params(seed, subject)
    rng = np.random.default_rng([int(seed), _SAMPLE_STREAM, int(index)])
    tl = _timeline(label, subj, rng)
    amp = subj.amplitude * rng.uniform(0.9, 1.1)
    rest = _rest_arms(tl, subj, rng)
    gesture, torso = _gesture_arms(label, tl, subj, amp, rng)
    a = tl.act_T[:, None, None]
    arms = rest + a * (gesture - rest)
    torso = {k: v * tl.act_T for k, v in torso.items()}
    ntu_body, nose_body, hands_body = _body(arms, torso, subj, tl.t_T, rng)
    cam = _camera(view, rng)
    ntu_cam = to_camera(ntu_body, cam)
    hands_cam = to_camera(hands_body, cam)
    nose_cam = to_camera(nose_body, cam)
    torso_cam = ntu_cam[:, [_J["SpineShoulder"], _J["SpineMid"], _J["SpineBase"]]]
    yaw = np.radians(cam.yaw_deg)
    torso_half = 0.9 * subj.shoulder_half * abs(np.cos(yaw)) + 0.11 * abs(np.sin(yaw))  # apparent trunk half-width
    occ_ntu = _occluded(ntu_cam, torso_cam, torso_half) & _OCCLUDABLE
    x3d, tracking = _kinect(ntu_cam, occ_ntu, rng)
    lost = tracking == 0
    x2d = np.where(lost[..., None], 0.0, project(x3d))
    body8_cam = np.concatenate([nose_cam[:, None], ntu_cam[:, _OP_BODY_FROM_NTU]], axis=1)
    occ_body8 = np.concatenate([np.zeros((len(tl.t_T), 1), bool), occ_ntu[:, _OP_BODY_FROM_NTU]], axis=1)
    occ_hands = _occluded(hands_cam.reshape(-1, 42, 3), torso_cam, torso_half).reshape(-1, 2, 21)
    palm_n = _normalize(_cross(hands_cam[:, :, 5] - hands_cam[:, :, 0], hands_cam[:, :, 17] - hands_cam[:, :, 0]))
    kp = _openpose(body8_cam, hands_cam, occ_body8, occ_hands, palm_n, rng)
    sample = Sample(
        id=sample_id(index),
        label=label,
        streams={
            "x3d": x3d[:, None].astype(np.float32),
            "x2d": x2d[:, None].astype(np.float32),
            "tracking": tracking[:, None],
            "openpose": kp.astype(np.float32),
        },
        meta={
            "subject": subject,
            "view": view,
            "yaw_deg": VIEW_YAWS_DEG[view],
            "seed": int(seed),
            "index": int(index),
            "repetition": rep,
            "left_handed": int(subj.left_handed),
        },
    )
    return sample, Clean(ntu_body, hands_body, ntu_cam, hands_cam, cam)


def make_sample(index: int, *, seed: int, num_samples: int) -> Sample:
    """Sample ``index`` of the synthetic dataset: a pure function of (index, seed)."""
    return generate(index, seed=seed, num_samples=num_samples)[0]


# --------------------------------------------------------------------------- dataset


def splits_for(records: Sequence[dict[str, Any]]) -> dict[str, list[str]]:
    """Protocol splits from the per-sample records (id, subject, view): xsub, xview and all."""
    ids = [r["id"] for r in records]
    xsub_test = [is_xsub_test(int(r["subject"])) for r in records]
    xview_test = [int(r["view"]) in XVIEW_TEST_VIEWS for r in records]
    return {
        "xsub_train": [i for i, te in zip(ids, xsub_test) if not te],
        "xsub_test": [i for i, te in zip(ids, xsub_test) if te],
        "xview_train": [i for i, r in zip(ids, records) if int(r["view"]) in XVIEW_TRAIN_VIEWS],
        "xview_test": [i for i, te in zip(ids, xview_test) if te],
        "all": ids,
    }


def fingerprint(num_samples: int, seed: int) -> dict[str, Any]:
    """What identifies a synthetic dataset: generator version, seed and size."""
    return {
        "source": "jaxgest.data.synthetic",
        "generator_version": GENERATOR_VERSION,
        "seed": int(seed),
        "num_samples": int(num_samples),
    }


def _info() -> dict[str, Any]:
    return {
        "generator": "jaxgest.data.synthetic",
        "generator_version": GENERATOR_VERSION,
        "fps": FPS,
        "frames": [MIN_FRAMES, MAX_FRAMES],
        "image_size": list(IMAGE_SIZE),
        "focal_px": FOCAL_PX,
        "principal_px": list(PRINCIPAL_PX),
        "color_baseline_m": COLOR_BASELINE_M,
        "view_yaws_deg": list(VIEW_YAWS_DEG),
        "subjects": NUM_SUBJECTS,
        "xsub_test_subjects": "subject % 3 == 2",
        "xview_train_views": list(XVIEW_TRAIN_VIEWS),
        "xview_test_views": list(XVIEW_TEST_VIEWS),
        "tracking": "2 tracked, 1 inferred, 0 lost (x3d and x2d are 0 there)",
    }


def write_dataset(
    out_dir: str | os.PathLike,
    *,
    num_samples: int = NUM_SAMPLES,
    seed: int = 0,
    workers: int = 1,
    progress: bool = True,
    command: Sequence[str] | None = None,
) -> dict[str, Any]:
    """Generate the dataset into ``out_dir`` in the shard format (resumable) and return its manifest."""
    _check_args(0, seed, num_samples)
    writer = DatasetWriter(
        out_dir,
        name=DATASET_NAME,
        classes=CLASSES,
        streams=STREAMS,
        fingerprint=fingerprint(num_samples, seed),
        command=command,
    )
    manifest = convert(
        list(range(num_samples)),
        functools.partial(make_sample, seed=seed, num_samples=num_samples),
        writer,
        splits=splits_for,
        item_id=sample_id,
        shard_size=SHARD_SIZE,
        workers=workers,
        info=_info(),
        progress=progress,
        desc="synthesizing",
    )
    if manifest["rejected"]:  # the generator never rejects: a rejected sample is a bug, not data
        rejected = manifest["rejected"]
        raise SyntheticError(f"{out_dir}: generator failed on {len(rejected)} samples, e.g. {rejected[0]}")
    return manifest


def default_cache_dir() -> Path:
    """``$JAXGEST_CACHE`` or ``~/.cache/jaxgest``."""
    env = os.environ.get("JAXGEST_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "jaxgest"


# what the fingerprint's "source" said before this module moved into jaxgest/data/ (the data are the same: the
# generator version decides them); a cache built then is read, never written with it
FORMER_SOURCES = ("jaxgest.synthetic",)


def _is_complete(path: Path, fp: dict[str, Any]) -> bool:
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError):
        return False
    found = manifest.get("fingerprint")
    if isinstance(found, dict) and found.get("source") in FORMER_SOURCES:
        found = {**found, "source": fp["source"]}
    return found == fp


@contextlib.contextmanager
def _build_lock(path: Path) -> Iterator[None]:
    """Exclusive lock across processes (released by the OS if the holder dies)."""
    try:
        import fcntl
    except ImportError:  # no flock (Windows): the atomic rename alone keeps the cache consistent
        yield
        return
    with open(path, "a+b") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def ensure_dataset(
    num_samples: int = NUM_SAMPLES, seed: int = 0, cache_dir: str | os.PathLike | None = None, progress: bool = True
) -> Path:
    """The cached dataset for (generator version, seed, size), built on first use.

    The build runs in a temporary sibling directory that is renamed into place when
    complete, under a lock file, so an interrupted or concurrent build never leaves a
    partial dataset under the final name.
    """
    _check_args(0, seed, num_samples)
    root = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"synthetic-v{GENERATOR_VERSION}-seed{seed}-n{num_samples}"
    fp = fingerprint(num_samples, seed)
    if _is_complete(final, fp):
        return final
    with _build_lock(root / f".{final.name}.lock"):
        if _is_complete(final, fp):  # another process built it while we waited
            return final
        if final.exists():
            raise SyntheticError(f"{final} exists but is not a complete synthetic dataset of this version; delete it")
        for stale in root.glob(f".{final.name}.tmp-*"):  # left by a killed build; we hold the lock
            shutil.rmtree(stale, ignore_errors=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.tmp-", dir=root))
        try:
            command = ["jaxgest.data.synthetic.ensure_dataset", f"num_samples={num_samples}", f"seed={seed}"]
            write_dataset(tmp, num_samples=num_samples, seed=seed, progress=progress, command=command)
            os.rename(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            if _is_complete(final, fp):  # lost a race without flock: the winner's copy is as good
                return final
            raise
    return final
