"""SIGTERM (a cluster's preemption or time limit) and Ctrl-C stop training between steps with a checkpoint."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from conftest import make_tiny_dataset

ROOT = Path(__file__).resolve().parents[1]


def _train(dataset, workdir, steps: int, **popen):
    argv = [
        sys.executable,
        "-m",
        "experiments.train",
        "--model",
        "lstm",
        "--hidden",
        "8",
        "--data",
        str(dataset),
        "--stream",
        "x3d",
        "--frames",
        "16",
        "--batch_size",
        "4",
        "--recipe",
        "thesis",
        "--steps",
        str(steps),
        "--eval_every",
        "100000",
        "--log_every",
        "1",
        "--no_progress",
        "--workdir",
        str(workdir),
    ]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **popen)


def _train_lines(workdir: Path) -> int:
    try:
        return sum('"event": "train"' in line for line in (workdir / "metrics.jsonl").read_text().splitlines())
    except FileNotFoundError:
        return 0


def test_sigterm_keeps_every_step_done_and_the_same_command_resumes_exactly(tmp_path):
    make_tiny_dataset(tmp_path / "d", n=24)
    run = _train(tmp_path / "d", tmp_path / "w", 10**6)
    deadline = time.monotonic() + 240
    while _train_lines(tmp_path / "w") < 3 and run.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    run.send_signal(signal.SIGTERM)
    out, err = run.communicate(timeout=120)
    assert run.returncode == 128 + signal.SIGTERM, err
    m = re.search(r"interrupted: SIGTERM at step (\d+) of 1000000: checkpoint saved in (\S+);", err)
    assert m, err
    step = int(m.group(1))
    assert step >= 3 and (tmp_path / "w" / "checkpoints" / str(step)).is_dir()
    events = [json.loads(line) for line in (tmp_path / "w" / "metrics.jsonl").read_text().splitlines()]
    assert events[-1] == {**events[-1], "event": "interrupted", "step": step, "signal": "SIGTERM"}
    assert not (tmp_path / "w" / "results.json").exists()

    resumed = _train(tmp_path / "d", tmp_path / "w", step + 3)
    assert resumed.wait(timeout=240) == 0, resumed.stderr.read()
    straight = _train(tmp_path / "d", tmp_path / "s", step + 3)
    assert straight.wait(timeout=240) == 0, straight.stderr.read()
    a = json.loads((tmp_path / "w" / "results.json").read_text())
    b = json.loads((tmp_path / "s" / "results.json").read_text())
    assert a["resumed_from"] == step and a["steps"] == b["steps"] == step + 3
    assert a["params_sha256"] == b["params_sha256"]  # as if never interrupted
