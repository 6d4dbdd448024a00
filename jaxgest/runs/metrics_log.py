"""What a run leaves for the person reading it: metrics.jsonl, TensorBoard events, provenance.

``MetricsLog`` appends one JSON object per event to WORKDIR/metrics.jsonl (with the wall-clock
``time`` it was written) and the same scalars to TensorBoard event files in WORKDIR/tensorboard/
(tensorboardX, no TensorFlow), so ``tensorboard --logdir runs/`` compares runs. On resume both
read as one uninterrupted run: metrics lines after the resume step are dropped, and the event
file starts with TensorBoard's purge marker at that step.

``provenance()`` is what run.json records about how a run was made (command line, git commit,
package versions, host); ``record_diff`` names the fields two run records differ in.
"""

from __future__ import annotations

import datetime
import importlib.metadata
import json
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from jaxgest import serialize as record_lib
from jaxgest.data import shards
from jaxgest.runs import plots as report

TENSORBOARD_DIR = "tensorboard"
PACKAGES = ("jaxgest", "jax", "jaxlib", "flax", "optax", "orbax-checkpoint", "numpy")


def _git_commit(path: Path) -> dict[str, Any] | None:
    """The commit (and whether the tree has changes) of the git checkout holding ``path``, if any."""

    def git(*args: str) -> str | None:
        try:
            out = subprocess.run(["git", "-C", str(path), *args], capture_output=True, text=True, timeout=5)
        except (OSError, subprocess.SubprocessError):
            return None
        return out.stdout.strip() if out.returncode == 0 else None

    commit = git("rev-parse", "HEAD")
    if not commit:
        return None
    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": commit, "dirty": bool(status)}


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def provenance(argv: list[str] | None = None) -> dict[str, Any]:
    """How this run was made: argv, the jaxgest checkout's git commit, package versions, host, time (UTC)."""
    return {
        "argv": list(sys.argv if argv is None else argv),
        "git": _git_commit(Path(__file__).resolve().parent),
        "versions": {"python": platform.python_version(), **{p: _version(p) for p in PACKAGES}},
        "host": socket.gethostname(),
        "started": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }


def record_diff(old: Any, new: Any, prefix: str = "") -> list[str]:
    """'train_config.learning_rate: 0.01 -> 0.1' for every leaf field in which two records differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in list(old) + [k for k in new if k not in old]:
            out += record_diff(old.get(k), new.get(k), f"{prefix}{k}.")
        return out
    if old == new:
        return []

    def short(v: Any) -> str:
        s = json.dumps(v)
        return s if len(s) <= 60 else s[:57] + "..."

    return [f"{prefix.rstrip('.')}: {short(old)} -> {short(new)}"]


def _scalars(record: dict[str, Any]) -> tuple[str, dict[str, float]]:
    """TensorBoard's tag prefix and scalar values of one metrics record."""
    event = record.get("event", "log")
    group = record.get("split", event) if event == "eval" else event
    if "setting" in record:
        group = f"setting{record['setting']}/{group}"
    skip = {"event", "step", "setting", "split", "time"}
    values = {
        k: float(v)
        for k, v in record.items()
        if k not in skip and isinstance(v, (int, float)) and not isinstance(v, bool)
    }
    return group, values


class MetricsLog:
    """Appends JSON lines to ``path`` (metrics.jsonl) and the same scalars to TensorBoard events beside it.

    ``resume_step``: the step the run goes on from; lines the killed run wrote after it (they are
    written again) and a torn last line are dropped first, so the log reads as one uninterrupted run.
    ``tensorboard=False`` writes only the JSON lines. Call ``close()`` (or use it as a context manager).
    """

    def __init__(self, path: Path, resume_step: int = 0, *, tensorboard: bool = True):
        self.path = Path(path)
        if self.path.exists():
            kept = [
                r
                for r in report.read_metrics(self.path)
                if not (isinstance(r.get("step"), int) and r["step"] > resume_step)
            ]
            if len(kept) != len(self.path.read_text().splitlines()):
                shards.atomic_write_bytes(self.path, "".join(json.dumps(r) + "\n" for r in kept).encode())
        self._writer = None
        if tensorboard:
            from tensorboardX import SummaryWriter  # the import takes a second: only for a run that logs

            # purge_step: TensorBoard drops the earlier events from that step on (a killed run's tail)
            self._writer = SummaryWriter(
                str(self.path.parent / TENSORBOARD_DIR),
                purge_step=resume_step + 1 if resume_step else None,
                flush_secs=30,
            )

    def write(self, record: dict[str, Any]) -> None:
        record = {**record_lib.jsonable(record), "time": round(time.time(), 3)}
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")
        if self._writer is not None and isinstance(record.get("step"), int):
            group, values = _scalars(record)
            for name, value in values.items():
                self._writer.add_scalar(f"{group}/{name}", value, record["step"], walltime=record["time"])

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self) -> MetricsLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
