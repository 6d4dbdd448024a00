"""metrics.jsonl timestamps, TensorBoard events beside it, provenance and record diffs."""

import json
import struct
import subprocess
import sys

import pytest

from jaxgest.runs import metrics_log as runlog


def read_events(logdir):
    """(tag, step, value) of every scalar in the TFRecord event files under ``logdir``, in file order."""
    from tensorboardX.proto import event_pb2

    out = []
    for path in sorted(logdir.glob("events.out.tfevents.*")):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos : pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12 : pos + 12 + n])
            pos += 12 + n + 4
            if event.HasField("session_log"):
                out.append(("purge", event.step, None))
            for v in event.summary.value:
                out.append((v.tag, event.step, v.simple_value))
    return out


def test_lines_carry_time_and_tensorboard_gets_the_scalars(tmp_path):
    with runlog.MetricsLog(tmp_path / "metrics.jsonl") as log:
        log.write({"event": "train", "step": 10, "loss": 1.5, "accuracy": 0.25})
        log.write({"event": "eval", "step": 20, "split": "val", "loss": 1.25})
        log.write({"event": "train", "step": 20, "setting": 3, "loss": 0.5})
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in lines] == [10, 20, 20]
    assert all(isinstance(r["time"], float) for r in lines) and lines[0]["time"] <= lines[-1]["time"]
    events = read_events(tmp_path / runlog.TENSORBOARD_DIR)
    assert ("train/loss", 10, 1.5) in events and ("train/accuracy", 10, 0.25) in events
    assert ("val/loss", 20, 1.25) in events  # an evaluation is grouped by its split
    assert ("setting3/train/loss", 20, 0.5) in events  # a sweep's settings apart
    assert not any(tag.endswith(("/time", "/step", "/setting")) for tag, _, _ in events)


def test_resume_drops_the_killed_runs_tail_in_both_logs(tmp_path):
    log = runlog.MetricsLog(tmp_path / "metrics.jsonl")
    for step in (10, 20, 30):
        log.write({"event": "train", "step": step, "loss": float(step)})
    log.close()
    log = runlog.MetricsLog(tmp_path / "metrics.jsonl", resume_step=20)
    log.write({"event": "train", "step": 30, "loss": -1.0})
    log.close()
    lines = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [(r["step"], r["loss"]) for r in lines] == [(10, 10.0), (20, 20.0), (30, -1.0)]
    events = read_events(tmp_path / runlog.TENSORBOARD_DIR)
    # the resumed writer's file opens with TensorBoard's purge marker at the first step it rewrites
    assert ("purge", 21, None) in events
    assert events.index(("purge", 21, None)) < events.index(("train/loss", 30, -1.0))


def test_without_tensorboard_no_event_files(tmp_path):
    with runlog.MetricsLog(tmp_path / "metrics.jsonl", tensorboard=False) as log:
        log.write({"event": "train", "step": 1, "loss": 1.0})
    assert not (tmp_path / runlog.TENSORBOARD_DIR).exists()


def test_provenance_names_command_commit_and_versions(tmp_path):
    p = runlog.provenance(["jaxgest-train", "--steps", "5"])
    assert p["argv"] == ["jaxgest-train", "--steps", "5"]
    assert p["versions"]["jax"] and p["versions"]["numpy"] and p["versions"]["python"] == sys.version.split()[0]
    inside_git = subprocess.run(
        ["git", "-C", str(runlog.Path(runlog.__file__).parent), "rev-parse", "HEAD"], capture_output=True, text=True
    )
    if inside_git.returncode == 0:
        assert p["git"]["commit"] == inside_git.stdout.strip() and isinstance(p["git"]["dirty"], bool)
    else:
        assert p["git"] is None
    json.dumps(p)  # run.json holds it as is


@pytest.mark.parametrize(
    "old,new,expected",
    [
        ({"a": {"lr": 0.01, "b": 1}}, {"a": {"lr": 0.1, "b": 1}}, ["a.lr: 0.01 -> 0.1"]),
        ({"a": 1}, {"a": 1, "c": [1, 2]}, ["c: null -> [1, 2]"]),
        ({"x": {"y": {"z": "p"}}}, {"x": {"y": {"z": "q"}}}, ['x.y.z: "p" -> "q"']),
        ({"a": 1}, {"a": 1}, []),
    ],
)
def test_record_diff_names_leaf_fields(old, new, expected):
    assert runlog.record_diff(old, new) == expected
