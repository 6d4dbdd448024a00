"""Write a demo video without a camera: held-out synthetic gestures performed one after another by a drawn person.

    python -m experiments.demo_video --out demo.avi          # LiftOff, MoveUpward, MoveLeft, HoldOver, MoveRight, Land
    python -m experiments.online --workdir runs/lstm --video demo.avi --mirror --sink sim --arm   # -> the simulator

The clips are test-split samples (cross-subject test subjects) of the built-in synthetic set
(``--seed``, ``--num_samples``: the dataset the LSTM was trained on), drawn at 1280x720 and 30 fps
by ``jaxgest.pose.render`` as a camera sees a person facing it. ``--views`` picks the camera yaws
(0 = -45, 1 = facing, 2 = +45 degrees). Beside the video, FILE.json lists each clip's class and
frame range (the ground truth for command latency). Needs ``pip install -e '.[video]'``.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from experiments import cli
from jaxgest import argtypes
from jaxgest.data import synthetic
from jaxgest.errors import UserError

DEMO = ("LiftOff", "MoveUpward", "MoveLeft", "HoldOver", "MoveRight", "Land")


def pick_clips(classes: list[str], *, num_samples: int, views: tuple[int, ...], per_class: int = 1) -> list[int]:
    """Sample indices of test-subject clips, ``per_class`` of each class in order, seen from ``views``."""
    out = []
    for name in classes:
        if name not in synthetic.CLASSES:
            raise UserError(f"--classes: {name!r} is not a synthetic class; known: {', '.join(synthetic.CLASSES)}")
        found = [
            i
            for i in range(num_samples)
            if synthetic.sample_plan(i)[1] == synthetic.CLASSES.index(name)
            and synthetic.is_xsub_test(synthetic.sample_plan(i)[0])
            and synthetic.sample_plan(i)[2] in views
        ]
        if len(found) < per_class:
            raise UserError(
                f"only {len(found)} test clips of {name} seen from views {views} among {num_samples} samples"
            )
        out += found[:per_class]
    return out


def main(argv: list[str] | None = None) -> dict:
    p = cli.parser("experiments.demo_video", __doc__, show_defaults=True)
    p.add_argument("--out", required=True, help="the video file to write (.avi: MJPG, else mp4v)")
    p.add_argument("--classes", default=",".join(DEMO), help="the gestures, in order (ALL: the nine)")
    p.add_argument("--per_class", type=argtypes.positive_int, default=1, help="clips of each class")
    p.add_argument("--views", default="1", help="comma-separated camera views to draw clips from (0, 1, 2)")
    p.add_argument("--seed", type=argtypes.nonnegative_int, default=0, help="the synthetic set's seed")
    p.add_argument(
        "--num_samples", type=argtypes.positive_int, default=synthetic.NUM_SAMPLES, help="the synthetic set's size"
    )
    args = p.parse_args(argv)
    try:
        views = tuple(int(v) for v in args.views.split(","))
        if not set(views) <= {0, 1, 2}:
            raise ValueError
    except ValueError:
        sys.exit(f"error: --views {args.views!r}: expected comma-separated 0, 1, 2")
    try:
        from jaxgest.pose import render

        names = list(synthetic.CLASSES) if args.classes == "ALL" else [c for c in args.classes.split(",") if c]
        indices = pick_clips(names, num_samples=args.num_samples, views=views, per_class=args.per_class)
        spans = render.synthetic_video(args.out, indices, seed=args.seed, num_samples=args.num_samples)
    except UserError as e:
        sys.exit(f"error: {e}")
    truth = {
        "video": str(args.out),
        "fps": synthetic.FPS,
        "clips": [
            {"index": i, "class": synthetic.CLASSES[label], "first": first, "last": last}
            for i, (label, first, last) in zip(indices, spans)
        ],
    }
    Path(args.out).with_suffix(".json").write_text(json.dumps(truth, indent=1) + "\n")
    print(
        f"{args.out}: {spans[-1][2] + 1} frames, {len(spans)} clips ({', '.join(c['class'] for c in truth['clips'])})"
    )
    return truth


if __name__ == "__main__":
    main()
