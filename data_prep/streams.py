"""Isolated clips -> continuous streams with a label on every frame, for training and testing an online LSTM.

    python -m data_prep.streams --src DATASET --out DIR [--clips 3] [--rest 10,40] [--seed 0]
    python -m data_prep.streams --src ~/.cache/jaxgest/synthetic-v3-seed0-n1800 --out data/streams \\
        --splits xsub_train:train,xsub_test:test

    -> DIR/manifest.json + shards: streams ``openpose`` (T, 50, 3) (the clips' raw keypoints, joined by rest
       and transition frames) and ``frame_label`` (T, K + 1) one-hot; classes: the source's plus ``Idle``;
       one split per source split named in --splits, each built only from that split's clips.

A stream's sample label is its last frame's (usually Idle), so the "last" accuracy of a run scores what a
stream reports at its end. Each source clip is used once; a stream holds ``--clips`` clips in a seeded
random order. A frame is labelled with its clip's class where the arms are away from the clip's rest pose
(``streams.active_span``), ``Idle`` elsewhere: the opening rest, the transitions, the clips' own rest
frames. Train with ``experiments.train --model lstm --data DIR --stream openpose,frame_label``
(docs/ONLINE.md). JAX-free.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import numpy as np

from data_prep import cli
from jaxgest import argtypes
from jaxgest.data import pipeline as data
from jaxgest.data import reader, streams
from jaxgest.data.shards import DatasetWriter, Sample, StreamSpec, convert
from jaxgest.errors import UserError

CONVERTER_VERSION = 1


class StreamsError(UserError):
    """A source dataset or a flag that cannot build streams (names it)."""


def _raw_clips(ds: reader.Dataset, split: str) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    flat = {"openpose": lambda x: x.reshape(len(x), -1)}
    raw, labels, idx = data.load_split(ds, split, ("openpose",), features=flat)
    r = raw["openpose"]
    clips = [r.values[r.offsets[i] : r.offsets[i + 1]].reshape(-1, 50, 3) for i in range(len(r))]
    return clips, labels, idx


def parse_splits(text: str) -> list[tuple[str, str]]:
    out = []
    for part in (p for p in text.split(",") if p):
        src, _, dst = part.partition(":")
        if not src:
            raise StreamsError(f"--splits {text!r}: expected SRC[:NAME],...")
        out.append((src, dst or src))
    if not out:
        raise StreamsError("--splits names no split")
    return out


def drop_hands(clip: np.ndarray, p: float, rng: np.random.Generator) -> np.ndarray:
    """The clip with each hand undetected throughout with probability ``p`` (a pose estimator that misses hands)."""
    out = clip.copy()
    for lo in (8, 29):  # the left and the right hand's 21 points of the online keypoints
        if rng.random() < p:
            out[:, lo : lo + 21] = 0.0
    return out


def build_streams(
    src: str | Path,
    out: str | Path,
    *,
    splits: list[tuple[str, str]],
    clips: int = 3,
    rest: tuple[int, int] = (10, 40),
    seed: int = 0,
    hands_dropped: float = 0.0,
    progress: bool = True,
    command: list[str] | None = None,
) -> dict[str, Any]:
    """Write the stream dataset of ``src`` to ``out``; returns the manifest."""
    ds = reader.open_dataset(src)
    if "openpose" not in ds.streams:
        raise StreamsError(f"{Path(src) / 'manifest.json'}: no 'openpose' stream (streams: {', '.join(ds.streams)})")
    if streams.IDLE in ds.classes:
        raise StreamsError(f"{Path(src) / 'manifest.json'}: already has a class {streams.IDLE!r}")
    if clips < 1 or not 1 <= rest[0] <= rest[1]:
        raise StreamsError(f"need --clips >= 1 and 1 <= rest min <= rest max, got {clips}, {rest}")
    classes = [*ds.classes, streams.IDLE]
    idle = len(classes) - 1
    items: list[tuple[str, str, int, list[np.ndarray], list[int]]] = []
    for s, (src_split, name) in enumerate(splits):
        raws, labels, _ = _raw_clips(ds, src_split)
        order = np.random.default_rng([seed, s]).permutation(len(raws))
        for k in range(0, len(order), clips):
            pick = order[k : k + clips]
            items.append((f"{name}/{k // clips:05d}", name, s, [raws[i] for i in pick], [int(labels[i]) for i in pick]))

    def make(item) -> Sample:
        sid, name, s, group, labs = item
        rng = np.random.default_rng([seed, 1 << 16, s, int(sid.rsplit("/", 1)[1])])
        if hands_dropped > 0:
            group = [drop_hands(c, hands_dropped, rng) for c in group]
        x, y, segs = streams.join(group, labs, idle=idle, rng=rng, rest=rest)
        return Sample(
            id=sid,
            label=int(y[-1]),
            streams={"openpose": x, streams.FRAME_LABELS: streams.frame_label_stream(y, len(classes))},
            meta={"split": name, "clips": len(group), "gestures": len(segs)},
        )

    writer = DatasetWriter(
        out,
        name=f"{ds.manifest.get('name', Path(src).name)}-streams",
        classes=classes,
        streams={"openpose": StreamSpec((50, 3)), streams.FRAME_LABELS: StreamSpec((len(classes),))},
        command=command,
        fingerprint={
            "converter": "streams",
            "src": str(Path(src).resolve()),
            "version": CONVERTER_VERSION,
            "splits": splits,
            "clips": clips,
            "rest": list(rest),
            "seed": seed,
            **({"hands_dropped": hands_dropped} if hands_dropped else {}),
        },
    )
    split_names = [n for _, n in splits]
    longest = max(sum(len(c) for c in it[3]) + len(it[3]) * rest[1] for it in items)  # at most: every rest its longest
    shortest = min(sum(len(c) for c in it[3]) + len(it[3]) * rest[0] for it in items)
    return convert(
        items,
        make,
        writer,
        item_id=lambda it: it[0],
        progress=progress,
        desc="streams",
        splits=lambda recs: {n: [r["id"] for r in recs if r["id"].startswith(n + "/")] for n in split_names},
        info={
            "source": str(Path(src).resolve()),
            "frames": [shortest, longest],
            "idle_class": streams.IDLE,
            "clips_per_stream": clips,
            "rest_frames": list(rest),
            "frame_labels": streams.FRAME_LABELS,
        },
    )


def main(argv: list[str] | None = None) -> int:
    ap = cli.parser("data_prep.streams", __doc__.split("\n\n")[0])
    ap.add_argument("--src", required=True, metavar="DATASET", help="a shard dataset with an 'openpose' stream")
    ap.add_argument("--out", required=True, metavar="DIR", help="output dataset directory")
    ap.add_argument(
        "--splits",
        default="xsub_train:train,xsub_test:test",
        help="SRC[:NAME],... source splits and the names of their stream splits (default %(default)s)",
    )
    ap.add_argument("--clips", type=argtypes.positive_int, default=3, help="clips per stream (default %(default)s)")
    ap.add_argument(
        "--rest", default="10,40", help="min,max rest / transition frames before each clip (default %(default)s)"
    )
    ap.add_argument(
        "--seed", type=argtypes.nonnegative_int, default=0, help="order and rest lengths (default %(default)s)"
    )
    ap.add_argument(
        "--hands_dropped",
        type=argtypes.fraction,
        default=0.0,
        metavar="P",
        help="each hand of each clip undetected throughout with probability P, for a pose estimator that "
        "often misses hands (default %(default)s)",
    )
    ap.add_argument("--no_progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    try:
        lo, hi = (int(v) for v in args.rest.split(","))
    except ValueError:
        ap.error(f"--rest {args.rest!r}: expected MIN,MAX frames")
    return cli.run_converter(
        lambda: build_streams(
            args.src,
            args.out,
            splits=parse_splits(args.splits),
            clips=args.clips,
            rest=(lo, hi),
            seed=args.seed,
            hands_dropped=args.hands_dropped,
            progress=not args.no_progress,
            command=cli.command("data_prep.streams", argv),
        ),
        args.out,
    )


if __name__ == "__main__":
    sys.exit(main())
