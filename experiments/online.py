"""Run a trained LSTM live on OpenPose keypoints, a video, a webcam or a stream, and optionally fly a drone with it.

    python -m experiments.online --workdir runs/lstm --keypoints /data/op/video1       # OpenPose JSON frames
    python -m experiments.online --model deploy/lstm.onnx --keypoints /data/op/video1  # no JAX: onnxruntime
    openpose.bin --write_json /tmp/live ... &                 # OpenPose writing frames live
    python -m experiments.online --workdir runs/lstm --keypoints /tmp/live --follow --idle 5
    python -m experiments.online --workdir runs/lstm --video clip.mp4 --sink sim --arm   # MediaPipe -> simulator
    python -m experiments.online --workdir runs/lstm --camera 0 --overlay --actions actions.txt --sink tello --arm

Keypoint frames (``*_<12-digit frame>_keypoints.json``) are read in numeric order. A missing frame
number carries the state over (the line reports the gap); a frame without a person feeds
undetected keypoints (confidence 0), as training saw it. With ``--follow`` new files are
picked up as OpenPose writes them (a file still being written is retried; hidden and temporary
files, ``.tmp_*``, are left alone; a frame that arrives after a later one is still processed,
marked "late"; a directory not yet created is waited for) until Ctrl-C or ``--idle`` seconds
without a new file; ``--fps`` paces the frames like a live camera.

``--video FILE|DIR``, ``--camera N`` and ``--url URL`` run the pose estimator (MediaPipe holistic,
``pip install -e '.[video]'``, see docs/CAMERA.md) on every frame and feed its OpenPose-layout
keypoints to the same recogniser; ``--overlay`` shows the skeleton, class and command where a
display exists (keys: l land, q quit).

Each line: {"frame", "label", "probability", "command" (a class or "none"), "people",
"gap" (missing frames just before), "step_ms"} (+ "pose_ms" for video); the last line:
{"summary": {...}} with p50/p99 of the per-frame step, of the whole per-frame processing and of
the pose estimator. ``--model`` runs the exported step (experiments.export; FILE.onnx or
FILE.step.onnx with FILE.json beside it) with numpy and onnxruntime only: this process then never
imports JAX, and prints the same lines.

Drone (docs/DRONE.md): ``--sink stdout|udp://HOST:PORT|tello|sim`` receives the actions that the
commands map to (``--actions FILE``, lines "class: action"; the helicopter-marshalling classes have
a built-in map). Nothing is sent unless ``--arm``; every action sent or refused is a {"drone": ...}
line with its reason; the drone hovers when nobody is seen for ``--no_person_s`` and lands on
Ctrl-C, the land key, an error, a lost link and the end of the input.
"""

from __future__ import annotations

import os
import re
import stat
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_prep import openpose
from experiments import cli
from jaxgest import argtypes, serving
from jaxgest.errors import UserError
from jaxgest.serving import command_filter as commands
from jaxgest.serving import live
from jaxgest.serving.recogniser import Recogniser
from jaxgest.skeleton import layouts as skeleton

# OpenPose's frame-file name (as data_prep.openpose.frame_files reads it)
_FRAME_NAME = re.compile(r"(?:^|_)(\d{12})_keypoints\.json$")


def load(args) -> Recogniser:
    """The recogniser of ``--model`` (onnxruntime, no JAX import) or ``--workdir`` (JAX, synchronous dispatch);
    with ``--window`` any model's classifier on a sliding window (``live.WindowRecogniser``)."""
    backend = "onnx" if args.model else "jax"  # the flag names the backend, whatever the path looks like
    if backend == "jax":
        from jaxgest.devices import cpu

        cpu.synchronous_dispatch()  # before the first JAX computation: the step runs on this thread
    path = args.model or args.workdir
    if args.window:
        threads = 1 if backend == "onnx" else None
        return live.WindowRecogniser(
            serving.load_classifier(path, threads=threads, backend=backend), args.window, args.stride
        )
    return serving.load_recogniser(path, backend=backend)


def live_frame_files(directory: Path, reported: set[str], emit) -> list[tuple[int, Path]]:
    """The frame files of a directory being written: hidden / temporary names (``.tmp_*``) left out silently,
    a name that is not a frame or not a regular file (a FIFO would block the reader) reported once and left out."""
    found: dict[int, Path] = {}

    def odd(msg: str) -> None:
        if msg not in reported:
            reported.add(msg)
            emit({"error": msg})

    try:
        entries = sorted(os.scandir(directory), key=lambda e: e.name)
    except FileNotFoundError:
        return []  # not created yet: OpenPose has not started
    except NotADirectoryError as e:
        raise openpose.OpenPoseError(f"{directory}: not a directory") from e
    except OSError as e:
        raise openpose.OpenPoseError(f"{directory}: cannot list: {e.strerror}") from e
    for entry in entries:
        name = entry.name
        if name.startswith(".") or not name.endswith(openpose.SUFFIX):
            continue
        path = Path(entry.path)
        m = _FRAME_NAME.search(name)
        if m is None:
            odd(f"{openpose.display_name(str(path))}: no 12-digit frame number before {openpose.SUFFIX}")
            continue
        if not path.exists():  # removed between the listing and now
            continue
        if not _regular(path):
            odd(f"{openpose.display_name(str(path))}: not a regular file (a FIFO or device?); left out")
            continue
        n = int(m.group(1))
        if n in found:
            odd(
                f"{openpose.display_name(str(path))}: frame {n} also in {openpose.display_name(found[n].name)} "
                "(two videos in one directory?)"
            )
            continue
        found[n] = path
    return sorted(found.items())


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.stat(path).st_mode)
    except OSError:  # gone since the listing: read_frame reports it
        return True


def frame_source(
    directory: Path, *, follow: bool, idle: float | None, poll: float, emit=live.print_json
) -> Iterator[tuple[int, Path]]:
    """(frame number, path) in numeric order; with ``follow`` keep polling for new files (and late ones)."""
    if not follow:
        yield from openpose.frame_files(directory)
        return
    if directory.exists() and not directory.is_dir():
        raise openpose.OpenPoseError(f"{directory}: not a directory")
    done: set[int] = set()
    reported: set[str] = set()
    quiet_since, waiting_said = time.monotonic(), False
    while True:
        new = [(n, p) for n, p in live_frame_files(directory, reported, emit) if n not in done]
        if not directory.exists() and not waiting_said:
            waiting_said = True
            emit({"waiting": f"{directory} does not exist yet"})
        for n, p in new:
            done.add(n)
            yield n, p
        if new:
            quiet_since = time.monotonic()
        elif idle is not None and time.monotonic() - quiet_since >= idle:
            return
        time.sleep(poll)


def read_live_frame(path: Path, *, follow: bool, retries: int, poll: float) -> openpose.Frame:
    """``read_frame``, retrying a file that OpenPose may still be writing (follow mode)."""
    for attempt in range(retries + 1):
        try:
            return openpose.read_frame(path)
        except openpose.OpenPoseError:
            if not follow or attempt == retries:
                raise
            time.sleep(poll)
    raise AssertionError("unreachable")


def keypoints_of(frame: openpose.Frame, person: int | None) -> np.ndarray:
    """The (50, 3) online keypoints of one person of a frame; all zero (undetected) for None."""
    if person is None:
        return live.no_person()
    return skeleton.assemble_openpose(
        frame.body[person : person + 1], frame.left_hand[person : person + 1], frame.right_hand[person : person + 1]
    )[0]


def openpose_frames(directory: Path, *, follow: bool, idle: float | None, poll: float) -> Iterator[live.LiveFrame]:
    """LiveFrames of an OpenPose JSON directory (the main person by ``commands.PersonTracker``)."""
    tracker = commands.PersonTracker()
    for n, path in frame_source(directory, follow=follow, idle=idle, poll=poll):
        t0 = time.perf_counter()
        if not _regular(path):  # opening a FIFO named like a frame would block for good
            yield live.LiveFrame(
                n, None, 0, error=f"{openpose.display_name(str(path))}: not a regular file (a FIFO or device?)"
            )
            continue
        try:
            frame = read_live_frame(path, follow=follow, retries=10, poll=poll)
        except UserError as e:  # a broken file is a missing frame, never a crash
            yield live.LiveFrame(n, None, 0, error=str(e))
            continue
        person = tracker.select(frame.body)
        yield live.LiveFrame(n, keypoints_of(frame, person), frame.num_people, 1e3 * (time.perf_counter() - t0))


def video_source(args) -> tuple[str | int, object]:
    """The pose estimator and the source spec of --video / --camera / --url."""
    from jaxgest.pose import holistic

    spec = args.video if args.video is not None else args.camera if args.camera is not None else args.url
    if args.video is not None and not Path(args.video).exists():
        raise UserError(f"--video {args.video}: no such file or folder")
    return spec, holistic.Estimator(complexity=args.pose_complexity, mirror=args.mirror)


def add_drone_args(p) -> None:
    g = p.add_argument_group("drone (docs/DRONE.md)")
    g.add_argument(
        "--sink",
        default=None,
        help="where actions go: stdout, udp://HOST:PORT, tello, sim (default: none, "
        "commands only; stdout with --actions or --arm)",
    )
    g.add_argument(
        "--actions",
        default=None,
        metavar="FILE",
        help="class -> action map, lines 'class: action' "
        "(takeoff, land, hover, none, up|down|left|right|forward|back CM, cw|ccw DEG); default: the built-in "
        "map of the helicopter-marshalling classes",
    )
    g.add_argument("--arm", action="store_true", help="really send actions to the sink (without it: a dry run, logged)")
    g.add_argument("--max_rate", type=argtypes.positive_float, default=1.0, help="at most this many actions per second")
    g.add_argument(
        "--no_person_s",
        type=argtypes.positive_float,
        default=2.0,
        help="hover after this many seconds without a person",
    )
    g.add_argument(
        "--max_height", type=argtypes.positive_int, default=200, help="refuse an 'up' above this height (cm)"
    )
    g.add_argument("--sim_window", action="store_true", help="with --sink sim: show the simulator's window")


def make_pilot(args, classes):
    """The drone pilot of the flags, or None when no sink, mapping or arming was asked for."""
    if args.sink is None and args.actions is None and not args.arm:
        return None
    from jaxgest.serving import drone

    actions = drone.read_actions(args.actions, classes)
    sink = drone.open_sink(args.sink or "stdout", visual=args.sim_window)
    return drone.Pilot(
        sink,
        actions,
        drone.Safety(
            armed=args.arm, max_rate=args.max_rate, no_person_s=args.no_person_s, max_height_cm=args.max_height
        ),
    )


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.online", __doc__, show_defaults=True)
    model = p.add_mutually_exclusive_group(required=True)
    model.add_argument("--workdir", help="a finished LSTM run (experiments.train --model lstm)")
    model.add_argument("--model", help="an exported LSTM (experiments.export): runs with onnxruntime, without JAX")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--keypoints", help="OpenPose --write_json directory")
    source.add_argument("--video", help="a video file, or a folder of videos played one after another")
    source.add_argument("--camera", type=argtypes.nonnegative_int, help="a webcam index (0 is the first)")
    source.add_argument("--url", help="a stream URL OpenCV opens (rtsp://, http://, ...)")
    p.add_argument("--follow", action="store_true", help="with --keypoints: keep watching the directory for new frames")
    p.add_argument(
        "--idle",
        type=argtypes.nonnegative_float,
        default=None,
        help="with --follow: stop after this many seconds without a new file",
    )
    p.add_argument(
        "--fps",
        type=argtypes.positive_float,
        default=None,
        help="pace frames at this rate (default: as fast as they come)",
    )
    p.add_argument(
        "--max_frames",
        type=argtypes.positive_int,
        default=None,
        help="video: stop after this many frames of each video",
    )
    p.add_argument(
        "--pose_complexity", type=int, choices=(0, 1, 2), default=1, help="MediaPipe's pose model: 0 fast, 2 accurate"
    )
    p.add_argument(
        "--mirror",
        action="store_true",
        help="video: x -> width - x, for a model trained on the synthetic set "
        "(its 2D streams are the mirror image of a camera's view; docs/CAMERA.md)",
    )
    p.add_argument(
        "--overlay", action="store_true", help="video: show skeleton, class and command in a window (needs a display)"
    )
    p.add_argument(
        "--window",
        type=argtypes.positive_int,
        default=None,
        help="run a window model (Res-TCN, ST-GCN++; any "
        "run) on the last WINDOW frames, every --stride frames, instead of the LSTM's step",
    )
    p.add_argument(
        "--stride", type=argtypes.positive_int, default=5, help="with --window: frames between two classifications"
    )
    p.add_argument(
        "--threshold", type=argtypes.probability, default=0.8, help="command when a class holds probability >= this ..."
    )
    p.add_argument("--hold", type=argtypes.positive_int, default=5, help="... for this many consecutive frames")
    p.add_argument(
        "--release",
        type=argtypes.probability,
        default=0.5,
        help="a command re-arms once its probability drops below this",
    )
    p.add_argument(
        "--refractory", type=argtypes.nonnegative_int, default=15, help="frames after a command in which no other fires"
    )
    p.add_argument("--ignore", default="", help="comma-separated classes that never become commands")
    p.add_argument("--quiet", action="store_true", help="print only frames with a command, drone lines and the summary")
    add_drone_args(p)
    args = p.parse_args(argv)
    poll = 1.0 / args.fps if args.fps else 0.02
    if args.follow and args.keypoints is None:
        p.error("--follow reads a --keypoints directory")

    pilot = view = None
    try:
        rec = load(args)
        if rec.stream != "openpose":
            raise UserError(
                f"{args.model or args.workdir}: trained on stream {rec.stream!r}; keypoints feed the 'openpose' stream"
            )
        ignore = tuple(c for c in args.ignore.split(",") if c)
        if "Idle" in rec.classes and "Idle" not in ignore:  # a stream-trained model's rest class (data_prep.streams)
            ignore += ("Idle",)
        filt = commands.CommandFilter(
            rec.classes, commands.FilterConfig(args.threshold, args.hold, args.release, args.refractory, ignore)
        )
        if args.keypoints is not None:
            frames = openpose_frames(Path(args.keypoints), follow=args.follow, idle=args.idle, poll=poll)
        else:
            spec, estimator = video_source(args)
            if args.overlay:
                from jaxgest.pose import overlay

                if not overlay.has_display():
                    raise UserError("--overlay: no display here (DISPLAY is not set); run without --overlay")
                view = overlay.Overlay()
            frames = live.video_frames(spec, estimator, max_frames=args.max_frames, keep_image=view is not None)
        pilot = make_pilot(args, rec.classes)
        rec.warm_up()
        return live.run(
            rec, frames, filt, pilot=pilot, quiet=args.quiet, fps=args.fps, keys=view.show if view is not None else None
        )
    except UserError as e:
        if pilot is not None:
            pilot.land(f"error: {e}")
        sys.exit(f"error: {e}")
    finally:
        if pilot is not None:
            pilot.close()
        if view is not None:
            view.close()


if __name__ == "__main__":
    main()
