"""Classify recordings that are in no dataset: the top-k classes with probabilities per input.

    python -m experiments.predict --workdir runs/restcn  S001C001P001R001A011.skeleton
    python -m experiments.predict --model deploy/lstm.onnx /data/op/video1 /data/op/video2 --json
    python -m experiments.predict --workdir runs/hal --top 3 recording.npz

An INPUT is
  - an OpenPose --write_json folder (data_prep.openpose.read_sequence: the main person; streams
    ``openpose`` and, for a body-layout run, ``body``),
  - an NTU ``.skeleton`` file (data_prep.ntu: the 2 most active bodies, streams ``x3d`` and ``x2d``),
  - an ``.npz``: the arrays converter's layout (``x`` (N, T, ...), ``y``, optional ``lengths``, ``ids``:
    one result per sample, data_prep.arrays.load_arrays) or one recording as ``{stream: (T, ...)}``.
The model reads its run's stream (the first: the 2D one for the hallucination net), with the run's
feature function, per-sample spatial normalisation (--center / --body_rotate / --body_scale, over
the whole recording) and normaliser, over its evaluation window (the first ``frames`` frames).
``--model`` runs an export (experiments.export) with onnxruntime, without importing JAX.

Each result: "INPUT[id]: class p, class p, ..." or, with --json, one line
{"input", "id", "frames" (of the recording), "window" (frames classified), "top": [{"class", "probability"}, ...]}.
Exit status: 0 every input classified; 1 the run or model cannot be loaded (nothing classified), or some inputs
were unreadable (each named on stderr in one "error:" line; the others are classified); 2 bad arguments.
"""

from __future__ import annotations

import json
import sys
import zipfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from data_prep import arrays, ntu, openpose
from experiments import cli
from jaxgest import argtypes, errors, serving
from jaxgest.data.shards import RejectSample
from jaxgest.errors import UserError

NEUTRAL_NTU_NAME = "S000C000P000R000A000"  # skeleton_to_sample parses the name; a recording may have any


class InputError(UserError):
    """An input that cannot be read as a recording of the model's stream (names the file)."""


def _openpose(path: Path, stream: str) -> Iterator[tuple[str, np.ndarray]]:
    seq = openpose.read_sequence(path)
    streams = {"openpose": seq.openpose, "body": lambda: seq.body}
    if stream not in streams:
        raise InputError(f"{path}: an OpenPose folder gives the streams {sorted(streams)}; the model reads {stream!r}")
    yield path.name, streams[stream]()


def _skeleton(path: Path, stream: str) -> Iterator[tuple[str, np.ndarray]]:
    name = path.stem
    try:
        ntu.NtuName.parse(name)
    except ntu.NtuNameError:
        name = NEUTRAL_NTU_NAME
    try:
        sample = ntu.skeleton_to_sample(ntu.read_skeleton(path), name)
    except (RejectSample, OSError) as e:  # the converter's reasons for skipping a file; an unreadable file
        raise InputError(f"{path}: {e}") from e
    if stream not in sample.streams:
        raise InputError(
            f"{path}: an NTU .skeleton file gives the streams {sorted(sample.streams)}; the model reads {stream!r}"
        )
    yield path.stem, sample.streams[stream]


def _npz(path: Path, stream: str) -> Iterator[tuple[str, np.ndarray]]:
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = set(z.files)
            single = z[stream] if "x" not in keys and stream in keys else None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, AttributeError) as e:
        raise InputError(f"{path}: not a readable .npz archive: {e}") from e
    if "x" in keys:
        a = arrays.load_arrays(path)
        for i, sample_id in enumerate(a["ids"]):
            yield sample_id, a["x"][i, : a["lengths"][i]]
    elif single is not None:
        if single.ndim < 2 or single.shape[0] == 0 or single.dtype.kind not in "fiu":
            raise InputError(
                f"{path}: {stream!r} must be a numeric (T, ...) array with T >= 1, got {single.dtype} {single.shape}"
            )
        with np.errstate(over="ignore"):
            bad = np.flatnonzero(~np.isfinite(single.astype(np.float32).reshape(len(single), -1)).all(1))
        if bad.size:
            raise InputError(
                f"{path}: {stream!r} frame {bad[0]} holds NaN or inf (as float32), and {bad.size - 1} more "
                "frames; an undetected joint is 0"
            )
        yield path.stem, single
    else:
        raise InputError(f"{path}: holds {sorted(keys)}; expected 'x' (the arrays converter's layout) or {stream!r}")


def recordings(path: Path, stream: str) -> Iterator[tuple[str, np.ndarray]]:
    """(id, raw (T, ...) array of ``stream``) of every recording in one input."""
    if not path.exists():
        raise InputError(f"{path}: no such file or folder")
    if path.is_dir():
        return _openpose(path, stream)
    if path.suffix == ".skeleton":
        return _skeleton(path, stream)
    if path.suffix == ".npz":
        return _npz(path, stream)
    raise InputError(f"{path}: not an OpenPose folder, an NTU .skeleton file or an .npz")


def load(args):
    """The classifier of ``--model`` (onnxruntime, no JAX import) or ``--workdir`` (JAX)."""
    if args.model:  # the flag names the backend, whatever the path looks like
        return serving.load_classifier(args.model, backend="onnx")
    return serving.load_classifier(args.workdir, data=args.data, backend="jax")


def top_k(probs_K: np.ndarray, classes: tuple[str, ...], k: int) -> list[dict]:
    order = np.argsort(-probs_K, kind="stable")[:k]
    return [{"class": classes[i], "probability": round(float(probs_K[i]), 6)} for i in order]


def main(argv: list[str] | None = None) -> list[dict]:
    p = cli.parser("experiments.predict", __doc__, show_defaults=True)
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--workdir", help="a finished run (experiments.train)")
    source.add_argument("--model", help="an exported model (experiments.export): onnxruntime, without JAX")
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="OpenPose folder, NTU .skeleton file or .npz")
    p.add_argument(
        "--data",
        default=None,
        metavar="DIR",
        help="with --workdir: the run's dataset, when it has moved (a spatially normalised run reads its "
        "manifest.json; default: the path in WORKDIR/run.json)",
    )
    p.add_argument("--top", type=argtypes.positive_int, default=5, help="classes to print per input (at most all)")
    p.add_argument("--json", action="store_true", help="one JSON line per result")
    args = p.parse_args(argv)
    try:
        clf = load(args)
    except UserError as e:
        sys.exit(f"error: {e}")
    results, failed = [], 0
    for name in args.inputs:
        path = Path(name)
        try:
            found = list(recordings(path, clf.stream))
            probs_NK = clf.probabilities([raw for _, raw in found])
        except UserError as e:
            print(f"error: {e}" if name in str(e) else f"error: {name}: {e}", file=sys.stderr, flush=True)
            failed += 1
            continue
        for (rid, raw), probs_K in zip(found, probs_NK):
            result = {
                "input": name,
                "id": rid,
                "frames": int(len(raw)),
                "window": min(int(len(raw)), clf.meta["frames"]),
                "top": top_k(probs_K, clf.classes, args.top),
            }
            results.append(result)
            if args.json:
                print(json.dumps(result), flush=True)
            else:
                print(
                    f"{name}[{rid}]: " + ", ".join(f"{t['class']} {t['probability']:.4f}" for t in result["top"]),
                    flush=True,
                )
    if failed:
        sys.exit(errors.EXIT_USER_ERROR)
    return results


if __name__ == "__main__":
    cli.entry(main)
