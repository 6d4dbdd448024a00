"""The whole camera loop on a 1280x720 video: pose estimator, recogniser, command filter, drone simulator.

    python -m experiments.demo_video --out /tmp/bench.avi --per_class 2 --views 0,1,2 --classes ALL
    python -m benchmarks.camera_loop --workdir runs/lstm --video /tmp/bench.avi [--mirror]

The video's ground truth (FILE.json beside it, written by experiments.demo_video) gives each clip's
class and frames. One JSON line: the pose estimator's time per frame and the whole loop's (reading and
decoding the frame, MediaPipe, features, the LSTM step, the filter, the pilot; p50 / p99 ms); the
share of frames with a body and with both hands; every command with its clip and its latency (frames
from the clip's first frame, and ms at the video's 30 fps) and the simulator's time to carry it out
(djitellopy-sim, armed, its 0.1-0.5 s simulated command latency on); loadavg_1m. Target (docs/TARGETS.md):
the loop >= 15 frames/s at 1280x720 on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

from jaxgest import serving
from jaxgest.devices import cpu
from jaxgest.pose import holistic
from jaxgest.serving import command_filter as commands
from jaxgest.serving import drone, live


class TimedSink:
    """A sink that records how long each action took the simulator."""

    def __init__(self, sink):
        self.sink, self.name, self.times = sink, sink.name, []

    def send(self, action):
        t0 = time.perf_counter()
        self.sink.send(action)
        self.times.append((str(action), 1e3 * (time.perf_counter() - t0)))

    def __getattr__(self, name):
        return getattr(self.sink, name)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.camera_loop",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--workdir", required=True)
    p.add_argument("--video", required=True)
    p.add_argument("--mirror", action="store_true", help="the run was trained on the synthetic set (docs/CAMERA.md)")
    p.add_argument("--complexity", type=int, default=1, choices=(0, 1, 2))
    args = p.parse_args(argv)
    truth = json.loads(Path(args.video).with_suffix(".json").read_text())
    cpu.synchronous_dispatch()
    rec = serving.load_recogniser(args.workdir, backend="jax")
    ignore = tuple(c for c in rec.classes if c == "Idle")
    filt = commands.CommandFilter(rec.classes, commands.FilterConfig(ignore=ignore))
    sink = TimedSink(drone.open_sink("sim"))
    pilot = drone.Pilot(sink, drone.read_actions(None, rec.classes), drone.Safety(armed=True), log=lambda r: None)
    est = holistic.Estimator(complexity=args.complexity, mirror=args.mirror)
    rec.warm_up()
    summary = live.run(rec, live.video_frames(args.video, est), filt, pilot=pilot, emit=lambda line: None)
    clip_of = lambda f: next(c for c in truth["clips"] if c["first"] <= f <= c["last"])  # noqa: E731
    cmds = []
    for c in summary["commands"]:
        clip = clip_of(c["frame"])
        cmds.append(
            {
                "frame": c["frame"],
                "command": c["command"],
                "clip": clip["class"],
                "correct": c["command"] == clip["class"],
                "latency_frames": c["frame"] - clip["first"],
                "latency_ms_at_fps": round(1e3 * (c["frame"] - clip["first"]) / truth["fps"], 1),
            }
        )
    first_hits = {}
    for c in cmds:
        first_hits.setdefault((c["clip"], clip_of(c["frame"])["first"]), c if c["correct"] else None)
    hits = [c for c in first_hits.values() if c]
    out = {
        "benchmark": "camera_loop",
        "video": args.video,
        "frames": summary["frames"],
        "size": "1280x720",
        "pose_complexity": args.complexity,
        "pose": summary.get("pose"),
        "per_frame": summary["per_frame"],
        "step": summary["step"],
        "loop_fps_p50": 1e3 / summary["per_frame"]["p50_ms"],
        "body_share": summary["body"] / summary["frames"],
        "both_hands_share": summary["both_hands"] / summary["frames"],
        "clips": len(truth["clips"]),
        "commands": cmds,
        "correct_commands": sum(c["correct"] for c in cmds),
        "clips_commanded_correctly": len(hits),
        "latency_frames_p50": float(np.median([c["latency_frames"] for c in hits])) if hits else None,
        "sim_action_ms": sink.times,
        "loadavg_1m": os.getloadavg()[0],
    }
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()
