"""Write the built-in synthetic helicopter-marshalling dataset, or check how hard it is.

    python -m data_prep.synthetic --out data/synthetic                 # 1800 samples, seed 0
    python -m data_prep.synthetic --out DIR --samples 900 --seed 3 --workers 2
    python -m data_prep.synthetic --baseline DIR                       # linear baselines (difficulty check)
    python -m data_prep.synthetic --figure docs/synthetic_classes.png  # one stick figure per class

``--out`` writes a dataset in the shard format (docs/FORMAT.md): ``manifest.json`` plus
``shard-*.npz`` files with the paired streams ``x3d`` (T, 1, 25, 3) metres, ``x2d``
(T, 1, 25, 2) colour pixels, ``tracking`` (T, 1, 25) and ``openpose`` (T, 50, 3), labels
over the 9 classes of ``jaxgest.data.synthetic.CLASSES``, per-sample metadata (subject, view,
yaw_deg, seed, ...) and the splits ``xsub_train/xsub_test`` (by subject),
``xview_train/xview_test`` (by camera) and ``all``. Re-running the same command resumes
(finished shards are kept). The training CLI builds the same data itself on first use
(``--data synthetic``, cached under $JAXGEST_CACHE or ~/.cache/jaxgest). See docs/SYNTHETIC.md.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from jaxgest import argtypes
from jaxgest.data import pipeline as data_lib
from jaxgest.data import reader, synthetic
from jaxgest.errors import UserError

# --------------------------------------------------------------------------- difficulty checks


def _sequence_features(seq_TF: np.ndarray, kind: str, bins: int = 4) -> np.ndarray:
    """Per-sample features: 'mean' pose, or 'temporal' (mean, std, bin means, mean |velocity|)."""
    if kind == "mean":
        return seq_TF.mean(0)
    if kind != "temporal":
        raise synthetic.SyntheticError(f"features must be 'mean' or 'temporal', got {kind!r}")
    parts = [seq_TF.mean(0), seq_TF.std(0)]
    parts += [chunk.mean(0) for chunk in np.array_split(seq_TF, bins)]
    parts.append(np.abs(np.diff(seq_TF, axis=0)).mean(0))
    return np.concatenate(parts)


def _softmax_regression(
    x_NF: np.ndarray, y_N: np.ndarray, k: int, l2: float, steps: int = 500
) -> tuple[np.ndarray, np.ndarray]:
    """Multinomial logistic regression by full-batch Nesterov gradient descent (convex, deterministic)."""
    n, f = x_NF.shape
    w, b = np.zeros((f, k)), np.zeros(k)
    vw, vb = np.zeros_like(w), np.zeros_like(b)
    onehot = np.eye(k)[y_N]
    lr = 0.5 / (1.0 + np.mean((x_NF**2).sum(1)) / f)
    for _ in range(steps):
        wl, bl = w + 0.9 * vw, b + 0.9 * vb
        z = x_NF @ wl + bl
        z -= z.max(1, keepdims=True)
        p = np.exp(z)
        p /= p.sum(1, keepdims=True)
        g = (p - onehot) / n
        vw = 0.9 * vw - lr * (x_NF.T @ g + l2 * wl)
        vb = 0.9 * vb - lr * g.sum(0)
        w, b = w + vw, b + vb
    return w, b


def linear_baseline(
    dataset_dir: str | Path,
    stream: str = "x3d",
    train_split: str = "xsub_train",
    test_split: str = "xsub_test",
    *,
    features: str = "mean",
    method: str = "logistic",
    l2: float = 1e-3,
) -> float:
    """Test accuracy of a linear classifier on per-sample pooled features of one stream.

    ``features='mean'`` is the mean pose over all frames (the difficulty baseline of
    docs/SYNTHETIC.md); ``'temporal'`` adds the std, 4 temporal-bin means and the mean
    absolute velocity (a cheap learnability check). ``method`` is 'logistic' (softmax
    regression) or 'lstsq' (ridge least squares on one-hot targets). Features are
    standardised with training statistics.
    """
    ds = reader.open_dataset(dataset_dir, verify=False)
    sets = []
    for split in (train_split, test_split):
        ragged, labels, _ = data_lib.load_split(ds, split, [stream])
        r = ragged[stream]
        sets.append((np.stack([_sequence_features(r[i].astype(np.float64), features) for i in range(len(r))]), labels))
    (xtr, ytr), (xte, yte) = sets
    mu, sd = xtr.mean(0), xtr.std(0) + 1e-8
    xtr, xte = (xtr - mu) / sd, (xte - mu) / sd
    k = len(ds.classes)
    if method == "logistic":
        w, b = _softmax_regression(xtr, ytr, k, l2)
    elif method == "lstsq":
        a = np.concatenate([xtr, np.ones((len(xtr), 1))], axis=1)
        reg = l2 * len(xtr) * np.eye(a.shape[1])
        reg[-1, -1] = 0.0
        coef = np.linalg.solve(a.T @ a + reg, a.T @ np.eye(k)[ytr])
        w, b = coef[:-1], coef[-1]
    else:
        raise synthetic.SyntheticError(f"method must be 'logistic' or 'lstsq', got {method!r}")
    pred = np.argmax(xte @ w + b, axis=1)
    return float(np.mean(pred == yte))


BASELINE_PROTOCOLS = {"xsub": ("xsub_train", "xsub_test"), "xview": ("xview_train", "xview_test")}
BASELINE_MODELS = (("mean", "logistic"), ("mean", "lstsq"), ("temporal", "logistic"))


def baseline_report(
    dataset_dir: str | Path, streams: Sequence[str] = ("x3d", "x2d", "openpose")
) -> list[dict[str, Any]]:
    """Linear accuracies for each stream x protocol x (features, method) in BASELINE_MODELS."""
    rows = []
    for stream in streams:
        for proto, (tr, te) in BASELINE_PROTOCOLS.items():
            for feats, method in BASELINE_MODELS:
                acc = linear_baseline(dataset_dir, stream, tr, te, features=feats, method=method)
                rows.append({"stream": stream, "protocol": proto, "features": feats, "method": method, "accuracy": acc})
    return rows


def print_baseline(dataset_dir: Path, streams: list[str], as_json: bool) -> list[dict]:
    """Print the linear mean-pose / temporal-feature accuracies of each stream and protocol."""
    rows = baseline_report(dataset_dir, streams)
    if as_json:
        for r in rows:
            print(json.dumps(r))
        return rows
    print(f"linear classifiers, test accuracy on {dataset_dir}")
    cols = [f"{f} ({'softmax' if m == 'logistic' else 'ridge'})" for f, m in BASELINE_MODELS]
    print(f"{'stream':10s} {'protocol':8s} " + " ".join(f"{c:>18s}" for c in cols))
    for stream in streams:
        for proto in BASELINE_PROTOCOLS:
            acc = {
                (r["features"], r["method"]): r["accuracy"]
                for r in rows
                if r["stream"] == stream and r["protocol"] == proto
            }
            print(f"{stream:10s} {proto:8s} " + " ".join(f"{acc[k]:18.3f}" for k in BASELINE_MODELS))
    return rows


def plot_classes(path: Path, seed: int = 0, frames: int = 7) -> None:
    """A PNG with one sample per class: front and side views of the noise-free skeleton over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from jaxgest.skeleton import layouts as skeleton

    k = len(synthetic.CLASSES)
    fig, axes = plt.subplots(3, 6, figsize=(12, 7.2), dpi=80)
    hand_bones = skeleton.HAND21.bones
    for label in range(k):
        _, clean = synthetic.generate(label, seed=seed, num_samples=k)
        body = clean.ntu_body - clean.ntu_body[:1, :1] * np.array([1.0, 0.0, 1.0])  # pelvis over the origin
        hands = clean.hands_body - clean.ntu_body[:1, :1, None] * np.array([1.0, 0.0, 1.0])
        motion = np.linalg.norm(np.diff(body, axis=0), axis=(1, 2))
        active = np.nonzero(motion > 0.2 * motion.max())[0]
        ts = np.linspace(active[0], active[-1], frames).round().astype(int) if len(active) else [0]
        row, col = divmod(label, 3)
        for view, (ax, (a, b), sign) in enumerate(zip(axes[row, 2 * col : 2 * col + 2], ((0, 1), (2, 1)), (-1.0, 1.0))):
            for n, t in enumerate(ts):
                colour = plt.cm.viridis(n / max(len(ts) - 1, 1))
                alpha = 0.35 + 0.65 * n / max(len(ts) - 1, 1)
                for j, p in skeleton.NTU25.bones:
                    ax.plot(sign * body[t, [j, p], a], body[t, [j, p], b], color=colour, alpha=alpha, lw=1.2)
                for h in range(2):
                    for j, p in hand_bones:
                        ax.plot(
                            sign * hands[t, h, [j, p], a], hands[t, h, [j, p], b], color=colour, alpha=alpha, lw=0.5
                        )
            if view == 0:  # the performer faces us: their right arm is on the image's left
                r = body[ts[0], synthetic._J["ShoulderRight"]]
                ax.text(sign * r[0] - 0.12, r[1] + 0.12, "R", fontsize=7, color="0.4")
            ax.set_aspect("equal")
            ax.set_xlim(-1.0, 1.0)
            ax.set_ylim(0.0, 2.3)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{synthetic.CLASSES[label]} ({'front' if view == 0 else 'side'})", fontsize=8)
    fig.suptitle(
        "jaxgest.data.synthetic: one sample per class, noise-free skeleton over the gesture (light -> dark = time)",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m data_prep.synthetic", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    task = p.add_mutually_exclusive_group(required=True)
    task.add_argument("--out", type=Path, help="write the dataset into this directory (resumes if it is unfinished)")
    task.add_argument(
        "--baseline", type=Path, metavar="DIR", help="report linear-classifier accuracies on the dataset in DIR"
    )
    task.add_argument("--figure", type=Path, metavar="PNG", help="draw one sample per class into this PNG")
    p.add_argument(
        "--samples",
        type=argtypes.positive_int,
        default=synthetic.NUM_SAMPLES,
        help="number of samples (default 1800: 40 subjects x 9 classes x 5)",
    )
    p.add_argument("--seed", type=argtypes.seed, default=0, help="generator seed (default 0)")
    p.add_argument("--workers", type=argtypes.positive_int, default=1, help="worker processes (default 1)")
    p.add_argument(
        "--streams", default="x3d,x2d,openpose", help="--baseline: comma-separated streams (default x3d,x2d,openpose)"
    )
    p.add_argument("--json", action="store_true", help="--baseline: one JSON line per result")
    p.add_argument("--no_progress", action="store_true", help="no progress bar")
    args = p.parse_args(argv)
    try:
        if args.figure:
            plot_classes(args.figure, seed=args.seed)
            print(f"wrote {args.figure}")
        elif args.baseline:
            print_baseline(args.baseline, [s for s in args.streams.split(",") if s], args.json)
        else:
            t0 = time.perf_counter()
            manifest = synthetic.write_dataset(
                args.out, num_samples=args.samples, seed=args.seed, workers=args.workers,
                progress=not args.no_progress,
                command=["python", "-m", "data_prep.synthetic", *(argv if argv is not None else sys.argv[1:])],
            )  # fmt: skip
            sizes = ", ".join(f"{k} {len(v)}" for k, v in manifest["splits"].items())
            print(f"wrote {manifest['num_samples']} samples ({manifest['num_frames']} frames) to {args.out} "
                  f"in {time.perf_counter() - t0:.1f} s; splits: {sizes}")  # fmt: skip
    except (UserError, reader.DatasetError) as e:  # a bad --out / --baseline DIR; anything else is a bug
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
