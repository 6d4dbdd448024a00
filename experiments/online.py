"""Run a trained LSTM live on an OpenPose output directory: one JSON line per frame, then a latency summary.

    python -m experiments.online --workdir runs/lstm --keypoints /data/op/video1
    python -m experiments.online --model deploy/lstm.onnx --keypoints /data/op/video1   # no JAX: onnxruntime
    openpose.bin --write_json /tmp/live ... &                 # OpenPose writing frames live
    python -m experiments.online --workdir runs/lstm --keypoints /tmp/live --follow --idle 5

Frames (``*_<12-digit frame>_keypoints.json``) are read in numeric order. A missing frame
number carries the state over (the line reports the gap); a frame without a person feeds
undetected keypoints (confidence 0), as training saw it. With ``--follow`` new files are
picked up as OpenPose writes them (a file still being written is retried) until Ctrl-C or
``--idle`` seconds without a new file; ``--fps`` paces the frames like a live camera.

Each line: {"frame", "label", "probability", "command" (a class or "none"), "people",
"gap" (missing frames just before), "step_ms"}; the last line: {"summary": {...}} with
p50/p99 of the per-frame step and of the whole per-frame processing. ``--model`` runs the
exported step (experiments.export; FILE.onnx or FILE.step.onnx with FILE.json beside it) with
numpy and onnxruntime only: this process then never imports JAX, and prints the same lines.
Exit status: 0 done, 1 a user error (one "error:" line), anything else a bug.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_prep import openpose
from experiments import cli
from jaxgest import argtypes, commands, skeleton
from jaxgest.errors import UserError


def load(args) -> object:
    """The recogniser of ``--model`` (onnxruntime, no JAX import) or ``--workdir`` (JAX, synchronous dispatch)."""
    if args.model:
        from jaxgest import runtime

        return runtime.load_recogniser(args.model)
    from jaxgest import cpu, online

    cpu.synchronous_dispatch()  # before the first JAX computation: the step runs on this thread
    return online.load_recogniser(args.workdir)


def frame_source(directory: Path, *, follow: bool, idle: float | None, poll: float) -> Iterator[tuple[int, Path]]:
    """(frame number, path) in numeric order; with ``follow`` keep polling for new files."""
    last, quiet_since, reported = -1, time.monotonic(), set()
    while True:
        odd: list[openpose.OpenPoseError] = []
        try:
            files = [(n, p) for n, p in openpose.frame_files(directory, odd=odd if follow else None) if n > last]
        except openpose.OpenPoseError:
            if not follow or not directory.is_dir():
                raise
            files = []  # OpenPose has not written its first frame yet
        for e in odd:  # an odd name is reported once and left out; the frames around it go on
            if str(e) not in reported:
                reported.add(str(e))
                print(json.dumps({"error": str(e)}), flush=True)
        for n, p in files:
            yield n, p
            last = n
        if not follow:
            return
        if files:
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
        return np.zeros((skeleton.NUM_ONLINE_KEYPOINTS, 3), np.float32)
    return skeleton.assemble_openpose(frame.body[person : person + 1], frame.left_hand[person : person + 1],
                                      frame.right_hand[person : person + 1])[0]


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.online", __doc__, show_defaults=True)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--workdir", help="a finished LSTM run (experiments.train --model lstm)")
    source.add_argument("--model", help="an exported LSTM (experiments.export): runs with onnxruntime, without JAX")
    p.add_argument("--keypoints", required=True, help="OpenPose --write_json directory")
    p.add_argument("--follow", action="store_true", help="keep watching the directory for new frames")
    p.add_argument("--idle", type=argtypes.nonnegative_float, default=None, help="with --follow: stop after this many seconds without a new file")
    p.add_argument("--fps", type=argtypes.positive_float, default=None, help="pace frames at this rate (default: as fast as they come)")
    p.add_argument("--threshold", type=argtypes.probability, default=0.8, help="command when a class holds probability >= this ...")
    p.add_argument("--hold", type=argtypes.positive_int, default=5, help="... for this many consecutive frames")
    p.add_argument("--release", type=argtypes.probability, default=0.5, help="a command re-arms once its probability drops below this")
    p.add_argument("--refractory", type=argtypes.nonnegative_int, default=15, help="frames after a command in which no other fires")
    p.add_argument("--ignore", default="", help="comma-separated classes that never become commands")
    p.add_argument("--quiet", action="store_true", help="print only frames with a command, and the summary")
    args = p.parse_args(argv)
    directory = Path(args.keypoints)
    poll = 1.0 / args.fps if args.fps else 0.02

    try:
        rec = load(args)
        if rec.stream != "openpose":
            raise UserError(f"{args.model or args.workdir}: trained on stream {rec.stream!r}; OpenPose JSON feeds the 'openpose' stream")
        filt = commands.CommandFilter(rec.classes, commands.FilterConfig(
            args.threshold, args.hold, args.release, args.refractory, tuple(c for c in args.ignore.split(",") if c)))
    except UserError as e:
        sys.exit(f"error: {e}")
    rec.warm_up()
    tracker, state = commands.PersonTracker(), rec.init_state()
    step_s, frame_s, fired = [], [], []
    counts = {"frames": 0, "missing": 0, "no_person": 0, "unreadable": 0}
    last, t_start = None, time.perf_counter()
    try:
        for k, (n, path) in enumerate(frame_source(directory, follow=args.follow, idle=args.idle, poll=poll)):
            if args.fps:
                time.sleep(max(0.0, t_start + k / args.fps - time.perf_counter()))
            t0 = time.perf_counter()
            gap = 0 if last is None else n - last - 1
            counts["missing"] += gap
            last = n
            try:
                frame = read_live_frame(path, follow=args.follow, retries=10, poll=poll)
                person = tracker.select(frame.body)
                x_F = rec.features(keypoints_of(frame, person))  # refuses non-finite features: the state stays finite
            except UserError as e:  # a broken file is a missing frame, never a crash
                counts["unreadable"] += 1
                print(json.dumps({"frame": n, "error": str(e), "gap": gap}), flush=True)
                continue
            counts["no_person"] += person is None
            t1 = time.perf_counter()
            state, probs = rec.step(state, x_F)
            probs = np.asarray(probs)
            t2 = time.perf_counter()
            command = filt.update(probs)
            step_s.append(t2 - t1)
            frame_s.append(time.perf_counter() - t0)
            counts["frames"] += 1
            top = int(probs.argmax())
            if command:
                fired.append({"frame": n, "command": command})
            if not args.quiet or command:
                line = {"frame": n, "label": rec.classes[top], "probability": round(float(probs[top]), 5),
                        "command": command or "none", "people": frame.num_people, "gap": gap,
                        "step_ms": round(1e3 * (t2 - t1), 4)}
                print(json.dumps(line), flush=True)
    except KeyboardInterrupt:
        pass
    except openpose.OpenPoseError as e:
        sys.exit(f"error: {e}")
    summary = {**counts, "commands": fired, "step": commands.latency_summary(step_s),
               "per_frame": commands.latency_summary(frame_s)}
    print(json.dumps({"summary": summary}), flush=True)
    return summary


if __name__ == "__main__":
    main()
