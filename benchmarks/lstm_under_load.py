"""The LSTM's default training beside CPU-bound processes: does it finish, and how fast; one JSON line per run.

    python -m benchmarks.lstm_under_load                                  # 3,000 steps beside 4 busy processes
    python -m benchmarks.lstm_under_load --steps 20000 --burners 6 --repeats 3
    python -m benchmarks.lstm_under_load --host_devices 1 --host_devices_b 0   # one device vs the default

Each run is ``python -m experiments.train --model lstm`` in its own process, with the layout the
CLI picks unless --host_devices is given (one XLA host device per core for the LSTM), on a small
random dataset written once into a temporary directory (or --data DIR), while --burners processes
spin on the CPU. A run that the process does not finish (XLA's collective rendezvous abort, a
signal, a hang past --timeout) is recorded with completed false, its exit status and the last line
it printed. --host_devices_b N adds a second layout, interleaved with the first in every repeat
(0: the CLI's default).

Fields: completed, returncode, host_devices (asked; "default" where the CLI chose), devices (what
the run used), steps, wall_s, samples_per_s (the training loop's own, from results.json),
burners, loadavg_1m (before the run), repeat, last_line (of a run that failed).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from experiments import cli
from jaxgest import argtypes
from jaxgest.data import shards

ROOT = Path(__file__).resolve().parents[1]
BURN = "while True: pass"


def write_dataset(path: Path, n: int = 96, classes: int = 4, length: tuple[int, int] = (20, 60), seed: int = 0) -> None:
    """A random ragged 3-D skeleton dataset (2 x 5 joints) whose class shows in its motion."""
    rng = np.random.default_rng(seed)
    writer = shards.DatasetWriter(
        path,
        name="lstm_under_load",
        classes=[f"c{i}" for i in range(classes)],
        streams={"x3d": shards.StreamSpec((1, 10, 3))},
        fingerprint={"seed": seed, "n": n},
    )

    def sample(i: int) -> shards.Sample:
        t = np.linspace(0, 1, int(rng.integers(*length)))[:, None, None, None]
        x = rng.normal(scale=0.3, size=(len(t), 1, 10, 3)) + np.sin(2 * np.pi * (i % classes + 1) * t)
        return shards.Sample(f"s{i:04d}", i % classes, {"x3d": x.astype(np.float32)}, {"subject": (i // classes) % 4})

    shards.convert(
        list(range(n)),
        sample,
        writer,
        item_id=lambda i: f"s{i:04d}",
        progress=False,
        splits=lambda records: {
            "train": [r["id"] for r in records if r["subject"] < 3],
            "test": [r["id"] for r in records if r["subject"] == 3],
        },
    )


def run_once(
    data: Path, workdir: Path, steps: int, batch: int, host_devices: int, timeout: float, env: dict[str, str]
) -> dict:
    """One default LSTM training in its own process; what it finished or how it ended."""
    cmd = [
        sys.executable,
        "-m",
        "experiments.train",
        "--model",
        "lstm",
        "--data",
        str(data),
        "--stream",
        "x3d",
        "--workdir",
        str(workdir),
        "--steps",
        str(steps),
        "--batch_size",
        str(batch),
        "--frames",
        "32",
        "--eval_every",
        str(steps),
        "--log_every",
        str(max(1, steps // 10)),
        "--no_progress",
    ]
    cmd += ["--host_devices", str(host_devices)] if host_devices else []
    t0 = time.perf_counter()
    try:
        out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)
        rc, text = out.returncode, out.stdout + out.stderr
    except subprocess.TimeoutExpired as e:
        rc, text = None, (e.stdout or b"").decode(errors="replace") + (e.stderr or b"").decode(errors="replace")
    wall = time.perf_counter() - t0
    results = workdir / "results.json"
    done = rc == 0 and results.exists()
    record = json.loads(results.read_text()) if done else {}
    lines = [line for line in text.splitlines() if line.strip()]
    return {
        "completed": done,
        "returncode": rc,
        "wall_s": wall,
        "samples_per_s": record.get("train_samples_per_s"),
        "devices": len(record.get("devices", [])) or None,
        **({} if done else {"last_line": (lines[-1] if lines else "")[:300]}),
    }


def main(argv: list[str] | None = None) -> list[dict]:
    p = cli.parser("benchmarks.lstm_under_load", __doc__, show_defaults=True)
    p.add_argument("--steps", type=argtypes.positive_int, default=3000, help="training steps per run")
    p.add_argument("--batch_size", type=argtypes.positive_int, default=16, help="batch size (divides over the cores)")
    p.add_argument("--burners", type=argtypes.nonnegative_int, default=4, help="CPU-bound processes beside each run")
    p.add_argument("--repeats", type=argtypes.positive_int, default=1, help="runs of each layout")
    p.add_argument("--host_devices", type=argtypes.nonnegative_int, default=0, help="the layout (0: the CLI's default)")
    p.add_argument(
        "--host_devices_b",
        type=argtypes.nonnegative_int,
        default=None,
        help="a second layout, interleaved with the first (0: the CLI's default)",
    )
    p.add_argument(
        "--timeout", type=argtypes.positive_float, default=1800.0, help="seconds before a run counts as hung"
    )
    p.add_argument(
        "--data", type=Path, default=None, help="a converted dataset with an x3d stream (default: a random one)"
    )
    p.add_argument("--out", type=Path, default=None, help="append the JSON lines to this file too")
    args = p.parse_args(argv)
    layouts = [args.host_devices] + ([] if args.host_devices_b is None else [args.host_devices_b])
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH", "")]))}
    rows: list[dict] = []
    with tempfile.TemporaryDirectory(prefix="lstm_under_load_") as tmp:
        data = args.data or Path(tmp) / "data"
        if args.data is None:
            write_dataset(data)
        for repeat in range(args.repeats):
            for layout in layouts:
                burners = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(args.burners)]
                try:
                    load = (
                        float(Path("/proc/loadavg").read_text().split()[0]) if Path("/proc/loadavg").exists() else None
                    )
                    row = run_once(
                        data, Path(tmp) / f"w{repeat}_{layout}", args.steps, args.batch_size, layout, args.timeout, env
                    )
                finally:
                    for b in burners:
                        b.kill()
                        b.wait()
                row = {
                    "host_devices": layout or "default",
                    "steps": args.steps,
                    "batch": args.batch_size,
                    "burners": args.burners,
                    "loadavg_1m": load,
                    "repeat": repeat,
                    **row,
                }
                print(json.dumps(row), flush=True)
                if args.out is not None:
                    with args.out.open("a") as f:
                        f.write(json.dumps(row) + "\n")
                rows.append(row)
    return rows


if __name__ == "__main__":
    main()
