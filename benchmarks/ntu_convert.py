"""NTU conversion speed: the CLI (1 and 2 workers) against plain line-by-line Python readers.

Command::

    python -m benchmarks.ntu_convert --src tests/data/ntu --copies 100

copies every ``*.skeleton`` under ``--src`` ``--copies`` times under fresh, valid NTU names
(other subjects / replications, none on the missing-skeleton list) into a temporary
directory, then, interleaved over ``--repeats`` rounds in this one process:

- ``plain_reader``: line by line, one ``float()`` per token, nested lists (the lean core of
  the common public scripts, e.g. ST-GCN's ``read_skeleton`` without its dicts)
- ``public_reader``: the same with a dict per joint and the xyz copied into a numpy array,
  as ST-GCN / 2s-AGCN's ``read_skeleton`` + ``read_xyz`` do (skipped with ``--no_public``)
- ``jaxgest_reader``: ``data_prep.ntu.read_skeleton`` on every file (parsing only)
- ``jaxgest_sample``: ``data_prep.ntu.ntu_sample`` on every file (parse + body selection:
  the per-file job of a worker, without writing)
- ``jaxgest_cli``: ``python -m data_prep.ntu --src TMP --out NEW --workers W --shard_size S``
  as a subprocess (interpreter start included), W from ``--workers`` (default 1 and 2), S
  from ``--shard_size`` (default 200): parse, select bodies, write and hash shards

Every in-process reader drops each file's result before the next file (as a converter
does), so no variant pays for garbage collection over results it keeps. Prints one JSON
line per variant (median and best of the rounds) and a summary line with the ratios to the
plain reader and a projection for the 56,880 files of NTU-60.
"""

from __future__ import annotations

import json
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from data_prep import cli as prep_cli
from data_prep import ntu
from experiments import cli
from jaxgest import argtypes

NTU60_FILES = 56_880


def plain_read(path: str) -> list:
    """Line by line, one float() per token (body IDs kept as strings)."""
    with open(path) as f:
        frames = []
        for _ in range(int(f.readline())):
            bodies = []
            for _ in range(int(f.readline())):
                info = f.readline().split()
                info_values = [float(v) for v in info[1:]]
                joints = [[float(v) for v in f.readline().split()] for _ in range(int(f.readline()))]
                bodies.append((info[0], info_values, joints))
            frames.append(bodies)
    return frames


_BODY_KEYS = (
    "bodyID",
    "clipedEdges",
    "handLeftConfidence",
    "handLeftState",
    "handRightConfidence",
    "handRightState",
    "isResticted",
    "leanX",
    "leanY",
    "trackingState",
)
_JOINT_KEYS = (
    "x",
    "y",
    "z",
    "depthX",
    "depthY",
    "colorX",
    "colorY",
    "orientationW",
    "orientationX",
    "orientationY",
    "orientationZ",
    "trackingState",
)


def public_read(path: str, max_body: int = 2) -> np.ndarray:
    """The public-script style: a dict per body and per joint, then xyz into a (3, T, 25, M) array."""
    with open(path) as f:
        seq = {"numFrame": int(f.readline()), "frameInfo": []}
        for _ in range(seq["numFrame"]):
            frame = {"numBody": int(f.readline()), "bodyInfo": []}
            for _ in range(frame["numBody"]):
                vals = f.readline().split()
                body = {"bodyID": vals[0], **{k: float(v) for k, v in zip(_BODY_KEYS[1:], vals[1:])}}
                body["numJoint"] = int(f.readline())
                body["jointInfo"] = [
                    {k: float(v) for k, v in zip(_JOINT_KEYS, f.readline().split())} for _ in range(body["numJoint"])
                ]
                frame["bodyInfo"].append(body)
            seq["frameInfo"].append(frame)
    data = np.zeros((3, seq["numFrame"], 25, max_body))
    for n, frame in enumerate(seq["frameInfo"]):
        for m, body in enumerate(frame["bodyInfo"][:max_body]):
            for j, v in enumerate(body["jointInfo"]):
                data[:, n, j, m] = [v["x"], v["y"], v["z"]]
    return data


def make_copies(src: Path, dst: Path, copies: int) -> list[Path]:
    """``copies`` renamed copies of each ``*.skeleton`` under ``src``, under unused valid NTU names."""
    originals = sorted(src.rglob("*.skeleton"))
    if not originals:
        raise SystemExit(f"error: no *.skeleton files under {src}")
    out, used = [], set()
    for f in originals:
        name = ntu.NtuName.parse(f.stem)
        data = f.read_bytes()
        k = 0
        for _ in range(copies):
            while True:  # subjects 1-40 x replications 1-999, skipping taken and missing-list names
                subject, replication = 1 + k % 40, 1 + k // 40
                k += 1
                new = f"S{name.setup:03d}C{name.camera:03d}P{subject:03d}R{replication:03d}A{name.action:03d}"
                if new not in used and new not in ntu.MISSING_SKELETONS_120:
                    break
            used.add(new)
            path = dst / f"{new}.skeleton"
            path.write_bytes(data)
            out.append(path)
    return out


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the CLI's worker processes)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _timed(fn: Callable[[], object]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of one call."""
    c0, t0 = _cpu(), time.perf_counter()
    fn()
    return time.perf_counter() - t0, _cpu() - c0


def build_parser():
    p = cli.parser("benchmarks.ntu_convert", __doc__, show_defaults=True)
    p.add_argument(
        "--src", required=True, help="directory with a few real NTU RGB+D .skeleton files (copied under new names)"
    )
    p.add_argument("--copies", type=argtypes.positive_int, default=100, help="renamed copies of each file")
    p.add_argument(
        "--repeats", type=argtypes.positive_int, default=3, help="interleaved rounds; median and best reported"
    )
    p.add_argument(
        "--workers",
        type=argtypes.positive_int,
        nargs="*",
        default=[1, 2],
        help="CLI worker counts, each timed as its own subprocess run (default: 1 2; none: skip the CLI)",
    )
    prep_cli.add_flag(p, "--no_public", action="store_true", help="skip the slower public-script reader")
    prep_cli.add_flag(
        p,
        "--shard_size",
        type=argtypes.positive_int,
        default=200,
        help="the CLI's --shard_size (200: with 2 x 400 copies, 4 shards, so 2 workers take "
        "whole shards as they do on NTU-60's 57 shards of 1000)",
    )
    return p


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    ntu._tune_malloc()  # what the CLI does, so the in-process reader runs as it does there
    ntu.load_scanner()  # before timing (the CLI rows count it in cli_startup)

    tmp = Path(tempfile.mkdtemp(prefix="ntu_bench_"))
    try:
        src = tmp / "src"
        src.mkdir()
        files = [str(f) for f in make_copies(Path(args.src), src, args.copies)]
        mb = sum(os.path.getsize(f) for f in files) / 1e6
        for f in files:  # warm the page cache for everyone
            Path(f).read_bytes()

        def each(read: Callable[[str], object]) -> Callable[[], None]:
            def run() -> None:
                for f in files:
                    read(f)  # the result is dropped, as in a converter

            return run

        variants: dict[str, Callable[[], object]] = {"plain_reader": each(plain_read)}
        if not args.no_public:
            variants["public_reader"] = each(public_read)
        variants["jaxgest_reader"] = each(ntu.read_skeleton)
        variants["jaxgest_sample"] = each(ntu.ntu_sample)
        runs = iter(range(10**6))
        for w in args.workers:

            def run_cli(w: int = w) -> None:
                out = tmp / f"out{next(runs)}"
                cmd = [
                    sys.executable,
                    "-m",
                    "data_prep.ntu",
                    "--src",
                    str(src),
                    "--out",
                    str(out),
                    "--workers",
                    str(w),
                    "--shard_size",
                    str(args.shard_size),
                    "--no_progress",
                ]
                subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
                shutil.rmtree(out)

            variants[f"jaxgest_cli_w{w}"] = run_cli
        if args.workers:  # what a CLI run pays before its first file: interpreter start, imports, the
            # compiled scanner loaded from numba's cache
            variants["cli_startup"] = lambda: subprocess.run(
                [sys.executable, "-c", "import data_prep.ntu as n; n.load_scanner()"], check=True
            )
        times: dict[str, list[tuple[float, float]]] = {k: [] for k in variants}
        for _ in range(args.repeats):
            for k, fn in variants.items():
                times[k].append(_timed(fn))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)

    startup = times.pop("cli_startup", [(0.0, 0.0)])
    startup_s, startup_cpu = statistics.median(t for t, _ in startup), statistics.median(c for _, c in startup)
    rows = {}
    for k, ts in times.items():
        wall = [t for t, _ in ts]
        med, best, cpu = statistics.median(wall), min(wall), statistics.median(c for _, c in ts)
        impl, _, w = k.partition("_cli_w")
        row = {
            "bench": "ntu_convert",
            "impl": impl + ("_cli" if w else ""),
            "workers": int(w) if w else 1,
            "files": len(files),
            "mb": round(mb, 2),
            "seconds": round(med, 4),
            "seconds_best": round(best, 4),
            "files_per_s": round(len(files) / med, 1),
            "mb_per_s": round(mb / med, 2),
            "cpu_ms_per_file": round(1e3 * cpu / len(files), 2),
        }
        if w:  # the same without the one-off start, as it amortises over the 56,880 files of NTU-60
            row["files_per_s_after_startup"] = round(len(files) / max(med - startup_s, 1e-9), 1)
            row["cpu_ms_per_file_after_startup"] = round(1e3 * (cpu - startup_cpu) / len(files), 2)
        rows[k] = row
        print(json.dumps(row))
    base = rows["plain_reader"]["files_per_s"]
    summary = {
        "bench": "ntu_convert",
        "summary": True,
        "ratio_to_plain_reader": {k: round(r["files_per_s"] / base, 2) for k, r in rows.items() if k != "plain_reader"},
        "ratio_to_plain_reader_after_startup": {
            k: round(r["files_per_s_after_startup"] / base, 2) for k, r in rows.items() if "cli" in k
        },
        "cpu_ratio_to_plain_reader": {  # CPU per file: less sensitive to other jobs taking the cores
            k: round(rows["plain_reader"]["cpu_ms_per_file"] / r["cpu_ms_per_file"], 2)
            for k, r in rows.items()
            if k != "plain_reader"
        },
        "cpu_ratio_to_plain_reader_after_startup": {
            k: round(rows["plain_reader"]["cpu_ms_per_file"] / max(r["cpu_ms_per_file_after_startup"], 1e-9), 2)
            for k, r in rows.items()
            if "cli" in k
        },
        "projection_ntu60_minutes": {
            k: round(NTU60_FILES / r["files_per_s_after_startup"] / 60, 1) for k, r in rows.items() if "cli" in k
        },
        "cli_startup_s": round(startup_s, 3),
        "projection_basis": f"{NTU60_FILES} files at this run's files/s (mean file {1e3 * mb / len(files):.0f} kB)",
        "cpus": os.cpu_count(),
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
    if "public_reader" in rows:
        summary["ratio_to_public_reader"] = {
            k: round(r["files_per_s"] / rows["public_reader"]["files_per_s"], 2)
            for k, r in rows.items()
            if k not in ("plain_reader", "public_reader")
        }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
