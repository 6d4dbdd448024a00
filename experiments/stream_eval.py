"""Score an online LSTM on continuous streams: per-frame accuracy, and command precision, recall and latency.

    python -m data_prep.streams --src DATASET --out data/streams              # test streams from held-out clips
    python -m experiments.stream_eval --workdir runs/lstm --data data/streams --split test

Each stream of the split runs frame by frame through the recogniser (``jaxgest.serving.streaming``, the live
path) and the command filter (``--threshold``, ``--hold``, ``--release``, ``--refractory`` as
``experiments.online``; the ``Idle`` class never commands). Per-frame accuracy counts every frame
(a model without an Idle class is wrong on every rest frame) and, apart, the gesture frames alone.
A command is a hit when it is the first of its class during a gesture of that class (or within
``--grace`` frames of its end); precision = hits / commands, recall = hits / gestures, latency =
frames from the gesture's first active frame to its hit. One JSON line.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from experiments import cli
from jaxgest import argtypes
from jaxgest.data import streams
from jaxgest.errors import UserError
from jaxgest.serving import command_filter as commands


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.stream_eval", __doc__, show_defaults=True)
    p.add_argument("--workdir", required=True, help="a finished LSTM run")
    p.add_argument("--data", required=True, help="a stream dataset (data_prep.streams)")
    p.add_argument("--split", default="test", help="its split to score")
    p.add_argument("--threshold", type=argtypes.probability, default=0.8)
    p.add_argument("--hold", type=argtypes.positive_int, default=5)
    p.add_argument("--release", type=argtypes.probability, default=0.5)
    p.add_argument("--refractory", type=argtypes.nonnegative_int, default=15)
    p.add_argument(
        "--grace", type=argtypes.nonnegative_int, default=30, help="frames after a gesture's end a command still counts"
    )
    args = p.parse_args(argv)
    from jaxgest import serving
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader
    from jaxgest.devices import cpu

    cpu.synchronous_dispatch()
    try:
        rec = serving.load_recogniser(args.workdir, backend="jax")
        ds = reader.open_dataset(args.data)
        if streams.FRAME_LABELS not in ds.streams or streams.IDLE not in ds.classes:
            raise UserError(
                f"{args.data}: not a stream dataset (no {streams.FRAME_LABELS!r} stream or {streams.IDLE!r} class)"
            )
        unknown = [c for c in rec.classes if c not in ds.classes]
        if unknown:
            raise UserError(f"{args.workdir}: classes {unknown} are not in {args.data}'s {ds.classes}")
        flat = {"openpose": lambda x: x.reshape(len(x), -1), streams.FRAME_LABELS: lambda x: x}
        raw, _, _ = data.load_split(ds, args.split, ("openpose", streams.FRAME_LABELS), features=flat)
    except UserError as e:
        sys.exit(f"error: {e}")
    idle = ds.classes.index(streams.IDLE)
    to_ds = np.asarray([ds.classes.index(c) for c in rec.classes])  # the model's class k is the dataset's to_ds[k]
    cfg = commands.FilterConfig(
        args.threshold, args.hold, args.release, args.refractory, (streams.IDLE,) if streams.IDLE in rec.classes else ()
    )
    kp, fl = raw["openpose"], raw[streams.FRAME_LABELS]
    hit_all = hit_gesture = n_all = n_gesture = 0
    fired, segments, offset = [], [], 0
    for i in range(len(kp)):
        x = kp.values[kp.offsets[i] : kp.offsets[i + 1]].reshape(-1, 50, 3)
        y = fl.values[fl.offsets[i] : fl.offsets[i + 1]].argmax(1)
        probs = rec.run(np.stack([rec.features(f) for f in x]))
        pred = to_ds[probs.argmax(1)]
        gesture = y != idle
        hit_all, n_all = hit_all + int((pred == y).sum()), n_all + len(y)
        hit_gesture, n_gesture = hit_gesture + int((pred == y)[gesture].sum()), n_gesture + int(gesture.sum())
        cmds = commands.filter_stream(probs, rec.classes, cfg)
        # one long stream of the split's streams back to back, each scored on its own frames
        fired += [(offset + t, int(to_ds[rec.classes.index(c)])) for t, c in enumerate(cmds) if c]
        segments += [streams.Segment(s.label, offset + s.start, offset + s.end) for s in streams.segments_of(y, idle)]
        offset += len(y) + 10 * args.grace + 1  # no command reaches another stream's gesture
    result = {
        "workdir": args.workdir,
        "data": args.data,
        "split": args.split,
        "streams": len(kp),
        "frames": n_all,
        "frame_accuracy": hit_all / n_all,
        "gesture_frame_accuracy": hit_gesture / n_gesture,
        "model_classes": len(rec.classes),
        **streams.command_metrics(fired, segments, grace=args.grace),
        "filter": {
            "threshold": args.threshold,
            "hold": args.hold,
            "release": args.release,
            "refractory": args.refractory,
        },
    }
    print(json.dumps(result), flush=True)
    return result


if __name__ == "__main__":
    main()
