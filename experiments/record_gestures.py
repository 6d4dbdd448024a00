"""Record your own gestures from a webcam: clips saved per class as you perform them, ready for data_prep.videos.

    python -m experiments.record_gestures --camera 0 --classes wave,stop,come --takes 10 --seconds 3 --out videos/
    python -m data_prep.videos --src videos/ --out data/mine          # -> a dataset of your gestures
    python -m experiments.train --model lstm --data data/mine

For each class in turn and each take: a countdown (``--countdown`` seconds; on the overlay where a
display exists, and as a line on stderr), then ``--seconds`` of video saved to
``OUT/<class>/<class>_<n>.avi`` (MJPG; n continues after the takes already there, so re-running adds
takes). ``--video FILE`` reads a video file instead of a camera (e.g. to cut a long recording). The
motion-gesture version of the static hand-pose recorders of MediaPipe-based Tello projects.
Needs ``pip install -e '.[video]'``.
"""

from __future__ import annotations

import re
import sys
import time
from pathlib import Path

from experiments import cli
from jaxgest import argtypes
from jaxgest.errors import UserError


def next_take(folder: Path, name: str) -> int:
    """The first free take number of class ``name`` in ``folder``."""
    taken = [
        int(m.group(1))
        for p in folder.glob(f"{name}_*.avi")
        if (m := re.fullmatch(rf"{re.escape(name)}_(\d+)\.avi", p.name))
    ]
    return max(taken, default=-1) + 1


def main(argv: list[str] | None = None) -> list[Path]:
    p = cli.parser("experiments.record_gestures", __doc__, show_defaults=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--camera", type=argtypes.nonnegative_int, help="webcam index")
    src.add_argument("--video", help="a video file instead of a camera")
    p.add_argument("--classes", required=True, help="comma-separated class names (folder names)")
    p.add_argument("--takes", type=argtypes.positive_int, default=5, help="clips per class")
    p.add_argument("--seconds", type=argtypes.positive_float, default=3.0, help="length of each clip")
    p.add_argument(
        "--countdown", type=argtypes.nonnegative_float, default=3.0, help="seconds to get ready before each clip"
    )
    p.add_argument("--out", required=True, help="the folder of class folders (data_prep.videos --src)")
    p.add_argument("--overlay", action="store_true", help="show the camera and the countdown in a window")
    args = p.parse_args(argv)
    names = [c.strip() for c in args.classes.split(",") if c.strip()]
    bad = [c for c in names if not re.fullmatch(r"[\w.-]+", c) or c.startswith(".")]
    if not names or bad:
        sys.exit(f"error: --classes: class names must be letters, digits, '_', '-' or '.', got {bad or args.classes!r}")
    saved: list[Path] = []
    try:
        from jaxgest.pose import extra, render, sources

        cv2 = extra.require("cv2", "video", "recording gestures")
        frames = sources.open_source(args.video if args.video is not None else args.camera)
        first = next(frames, None)
        if first is None:
            raise UserError(f"{args.video if args.video is not None else f'camera {args.camera}'}: gives no frames")
        fps = first.fps if first.fps > 0 else 30.0
        per_clip = max(1, round(args.seconds * fps))
        live = args.video is None

        def show(image, text):
            if args.overlay:
                view = image.copy()
                cv2.putText(view, text, (16, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (0, 0, 255), 3, cv2.LINE_AA)
                cv2.imshow("record", view)
                cv2.waitKey(1)

        for name in names:
            folder = Path(args.out) / name
            folder.mkdir(parents=True, exist_ok=True)
            for _ in range(args.takes):
                take = next_take(folder, name)
                print(f"{name} take {take}: get ready ({args.countdown:g} s)", file=sys.stderr, flush=True)
                end = time.monotonic() + args.countdown
                while live and time.monotonic() < end:  # keep reading, so the clip starts on a fresh frame
                    f = next(frames, None)
                    if f is None:
                        break
                    show(f.image, f"{name}: {end - time.monotonic():.0f}")
                clip = []
                while len(clip) < per_clip and (f := next(frames, None)) is not None:
                    clip.append(f.image)
                    show(f.image, f"{name}: recording")
                if not clip:
                    raise UserError(f"the source ended before {name} take {take}")
                saved.append(render.write_video(folder / f"{name}_{take}.avi", clip, fps=fps))
                print(f"saved {saved[-1]} ({len(clip)} frames)", file=sys.stderr, flush=True)
    except UserError as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        print(f"stopped: {len(saved)} clips saved", file=sys.stderr)
    return saved


if __name__ == "__main__":
    main()
