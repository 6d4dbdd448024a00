"""Malformed inputs, flags, files and faults (issue 17): one representative per mechanism, tiny generated inputs.

Each test names the mechanism it guards: a bad file never ends a conversion (1), values outside
float32 or not numbers (2), the manifest is input (3), flags range-checked at parse time (4), work
directories (5), checkpoints (6), converter conveniences that hide mistakes (7), the online CLI (8).
"""

from __future__ import annotations

import json
import os
import subprocess
import warnings

import numpy as np
import pytest

from conftest import DATA
from data_prep import arrays, ntu, openpose
from jaxgest.data import shards
from jaxgest.errors import DatasetWarning

NTU_FILE = DATA / "ntu" / "S001C001P001R001A011.skeleton"


def _ntu_body(body_id: int) -> str:
    return f"{body_id} 0 1 1 1 1 0 0.1 0.2 2\n25\n" + "0.1 0.2 3.0 200 200 900 500 0.1 0.2 0.3 0.4 2\n" * 25


# --------------------------------------------------------------------------- 1. one bad file never ends a conversion


def test_bad_files_are_rejected_and_the_conversion_goes_on(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    os.symlink(NTU_FILE.resolve(), src / NTU_FILE.name)  # the one good file
    os.symlink("nowhere", src / "S001C001P001R001A002.skeleton")  # dangling
    os.symlink("S001C001P001R001A003.skeleton", src / "S001C001P001R001A003.skeleton")  # a loop
    (src / "S001C001P001R001A000.skeleton").write_text("1\n1\n" + _ntu_body(7))  # action 0: label -1
    (src / os.fsdecode(b"S001C001P001R001A\xff04.skeleton")).write_text("0\n")  # not UTF-8
    # 3,000 frames, 200 distinct bodies: a dense grid of 3000 x 200 x 25 x 12 float32 (720 MB) for a 0.5 MB file
    frames = ["1\n" + _ntu_body(10**15 + t) if t < 200 else "0\n" for t in range(3000)]
    dense = src / "S001C001P001R001A005.skeleton"
    dense.write_text("3000\n" + "".join(frames))
    assert 3000 * 200 * 1200 > max(ntu.DENSE_FLOOR_BYTES, ntu.DENSE_PER_FILE_BYTE * dense.stat().st_size)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        manifest = ntu.convert_ntu(src, tmp_path / "out", missing=None, progress=False)
    assert manifest["num_samples"] == 1
    reasons = {r["id"]: r["reason"] for r in manifest["rejected"]}
    assert "No such file" in reasons["S001C001P001R001A002"]
    assert "symbolic links" in reasons["S001C001P001R001A003"]
    assert "numbered from A001" in reasons["S001C001P001R001A000"]
    assert "S001C001P001R001A\\xff04" in reasons
    assert "3000 frames x 200 distinct bodies" in reasons["S001C001P001R001A005"]
    json.dumps(manifest, ensure_ascii=False).encode()  # every id and reason is text


def test_deep_nesting_and_memory_errors_are_rejections(tmp_path):
    (tmp_path / "deep_000000000000_keypoints.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(openpose.OpenPoseError, match="malformed JSON"):
        openpose.read_frame(tmp_path / "deep_000000000000_keypoints.json")

    def fn(i):  # whatever a per-item function does, a RecursionError / MemoryError / bad label is the item's
        if i == 2:
            return shards.Sample("2", 5, {"x": np.zeros((1, 1), np.float32)})
        raise (RecursionError if i else MemoryError)()

    writer = shards.DatasetWriter(
        tmp_path / "out", name="t", classes=["a"], streams={"x": shards.StreamSpec((1,))}, fingerprint={}
    )
    manifest = shards.convert([0, 1, 2], fn, writer, splits={}, progress=False)
    assert [r["reason"] for r in manifest["rejected"]] == [
        "MemoryError: ",
        "RecursionError: nested too deeply",
        "label 5 outside the classes 0..0",
    ]


# --------------------------------------------------------------------------- 2. values outside float32, non-numbers


@pytest.mark.parametrize(
    "value, message",
    [
        (1e39, "beyond float32"),
        (True, "holds true, not a number"),
        ("1.5", 'the string "1.5"'),
        ([1], "a list"),
    ],
)
def test_openpose_values_must_be_float32_numbers(tmp_path, value, message):
    path = tmp_path / "v_000000000000_keypoints.json"
    path.write_text(json.dumps({"people": [{"pose_keypoints_2d": [1.0] * 74 + [value]}]}))
    with pytest.raises(openpose.OpenPoseError, match=message) as e:
        openpose.read_frame(path)
    assert str(path) in str(e.value) and "pose_keypoints_2d" in str(e.value)


# --------------------------------------------------------------------------- 4. flags


@pytest.mark.parametrize(
    "argv, flag",
    [
        (["--batch_size", "0"], "--batch_size"),
        (["--eval_every", "0"], "--eval_every"),
        (["--lr", "-1"], "--learning_rate/--lr"),
        (["--model", "lstm", "--dropout", "1"], "--dropout"),
        (["--host_devices", "0"], "--host_devices"),
        (["--steps", "-5"], "--steps"),
        (["--synthetic_samples", "0"], "--synthetic_samples"),
        (["--seed", "-1"], "--seed"),
        (["--seed", str(2**63)], "--seed"),
        (["--decay_steps", "a,b"], "--decay_steps"),
        (["--decay_steps", "600,300"], "--decay_steps"),
        (["--label_smoothing", "2"], "--label_smoothing"),
    ],
)
def test_flags_are_range_checked_at_parse_time(argv, flag, capsys):
    from experiments import train

    with pytest.raises(SystemExit) as e:
        train.main(argv)
    assert e.value.code == 2
    assert f"argument {flag}: must be" in capsys.readouterr().err


def test_batch_that_cannot_fit_in_memory_is_refused_before_allocating():
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader
    from jaxgest.errors import UserError

    streams = {"x": reader.Ragged(np.zeros((4, 3), np.float32), np.array([0, 4]))}
    data.check_batch_memory(streams, batch_size=64, frames=300)
    with pytest.raises(UserError, match="--batch_size 10000 x --frames 1000000000 x 3 features needs about"):
        data.check_batch_memory(streams, batch_size=10_000, frames=10**9)


def test_converter_shard_size_is_checked(tmp_path, capsys):
    with pytest.raises(SystemExit):
        arrays.main(["--npz", "x.npz", "--out", str(tmp_path), "--shard_size", "0"])
    assert "argument --shard_size: must be an integer >= 1" in capsys.readouterr().err


# --------------------------------------------------------------------------- 7. conveniences that hide mistakes


def _npz(path, **arrays_):
    np.savez(path, **arrays_)
    return path


def test_arrays_inputs_that_hide_mistakes(tmp_path):
    x = np.zeros((4, 3, 2), np.float32)
    y = np.arange(4) % 2
    cases = [
        (tmp_path / "a.npy", "a single .npy array"),
        (tmp_path / "t.npz", "not a readable .npz: it starts with b'x,y"),
        (_npz(tmp_path / "big.npz", x=x, y=np.array([0, 1, 0, 10**7])), "10,000,001 classes"),
        (_npz(tmp_path / "w.npz", x=np.zeros((4, 3, 0)), y=y), "per-frame axis of size 0"),
        (_npz(tmp_path / "b.npz", x=x, y=y, ids=np.array([b"a", b"b", b"\xff", b"d"])), "not UTF-8"),
    ]
    np.save(cases[0][0], x)
    cases[1][0].write_text("x,y\n1,2\n")
    for path, message in cases:
        with pytest.raises(arrays.ArraysError, match=message.replace("(", r"\(").replace(")", r"\)")):
            arrays.load_arrays(path)
    ok = arrays.load_arrays(
        _npz(
            tmp_path / "ok.npz", x=x, y=y, ids=np.array([b"a", b"b", b"c", b"d"]), classes=np.array([b"left", b"right"])
        )
    )
    assert ok["ids"] == ["a", "b", "c", "d"] and ok["classes"] == ["left", "right"]


def test_split_that_looks_wrong_warns_and_oserror_rejections_are_retried(tmp_path):
    broken = {"s1"}

    def fn(i):
        if f"s{i}" in broken:
            raise PermissionError(13, "Permission denied", f"s{i}")
        return shards.Sample(f"s{i}", i % 2, {"x": np.zeros((2, 1), np.float32)})

    def run():
        writer = shards.DatasetWriter(
            tmp_path / "out", name="t", classes=["a", "b"], streams={"x": shards.StreamSpec((1,))}, fingerprint={}
        )
        return shards.convert(
            [0, 1, 2, 3],
            fn,
            writer,
            item_id=lambda i: f"s{i}",
            progress=False,
            splits=lambda recs: {"train": [r["id"] for r in recs if r["label"] == 0], "test": []},
        )

    with pytest.warns(DatasetWarning) as caught:
        first = run()
    messages = " ".join(str(w.message) for w in caught)
    assert "split 'test' is empty" in messages and "no sample of 1 class" in messages and "['b']" in messages
    assert [r["id"] for r in first["rejected"]] == ["s1"]
    broken.clear()  # the permissions are fixed: the re-run tries s1 again
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DatasetWarning)
        second = run()
    assert second["num_samples"] == 4 and second["rejected"] == []


# --------------------------------------------------------------------------- 3. the manifest is input


def _dataset(tmp_path, x=None):
    """A 4-sample, 1-shard dataset (train s0 s1, test s2 s3); ``x`` replaces the (8, 2) stream values."""
    out = tmp_path / "ds"
    writer = shards.DatasetWriter(
        out, name="t", classes=["a", "b"], streams={"x": shards.StreamSpec((2,))}, fingerprint={}
    )
    values = np.arange(16, dtype=np.float32).reshape(8, 2) if x is None else x
    shards.convert(
        range(4),
        lambda i: shards.Sample(f"s{i}", i % 2, {"x": values[2 * i : 2 * i + 2]}),
        writer,
        item_id=lambda i: f"s{i}",
        progress=False,
        splits={"train": ["s0", "s1"], "test": ["s2", "s3"]},
    )
    return out


def _tamper_manifest(ds, edit):
    m = json.loads((ds / "manifest.json").read_text())
    m = edit(m)
    (ds / "manifest.json").write_text(m if isinstance(m, str) else json.dumps(m))


def _tamper_shard(ds, **arrays_):
    from jaxgest.data.format import sha256_file

    path = ds / "shard-00000.npz"
    with np.load(path) as z:
        content = {k: z[k] for k in z.files}
    np.savez(path, **{**content, **arrays_})
    _tamper_manifest(ds, lambda m: {**m, "shards": [{**m["shards"][0], "sha256": sha256_file(path)}]})


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda m: "{", "unreadable manifest"),
        (lambda m: [m], "the manifest must be a JSON object"),
        (lambda m: {k: v for k, v in m.items() if k != "splits"}, "lacks 'splits'"),
        (lambda m: {**m, "splits": {"train": "s0"}}, "'splits.train' must be a list"),
        (lambda m: {**m, "splits": {"train": ["s0", "s0"]}}, "'splits.train' lists a sample more than once"),
        (lambda m: {**m, "streams": {"x": {"shape": 2, "dtype": "float32"}}}, "'streams.x.shape' must be"),
        (lambda m: {**m, "shards": [{k: v for k, v in m["shards"][0].items() if k != "sha256"}]}, "'shards[0].sha256'"),
        (lambda m: {**m, "shards": [{**m["shards"][0], "file": "/etc/passwd"}]}, "outside the dataset directory"),
        (lambda m: {**m, "shards": [{**m["shards"][0], "file": "../../x.npz"}]}, "outside the dataset directory"),
        (lambda m: {**m, "shards": [{**m["shards"][0], "file": "sub"}]}, "not a regular file"),
        # issue 26: a NUL byte, duplicate class names, info.frames the CLI would silently replace by 300
        (
            lambda m: {**m, "shards": [{**m["shards"][0], "file": "shard\0.npz"}]},
            "'shards[0].file' must be a file name (no NUL",
        ),
        (lambda m: {**m, "classes": ["a", "a"]}, "'classes' must be distinct names"),
        *[
            (
                lambda m, v=v: {**m, "info": {"frames": v}},
                f"'info.frames' must be a frame count >= 1 or [shortest, longest], got {v!r}",
            )
            for v in ("abc", [0, 0], -5, 7.5)
        ],
    ],
)
def test_manifest_is_validated(tmp_path, edit, message):
    from experiments import configs
    from jaxgest.data import reader

    ds = _dataset(tmp_path)
    (ds / "sub").mkdir()
    _tamper_manifest(ds, edit)
    with pytest.raises(reader.DatasetError, match=message.replace("[", r"\[").replace("(", r"\(")) as e:
        reader.open_dataset(ds)
    assert str(ds) in str(e.value)
    if "shards" not in message and "outside" not in message and "regular" not in message:
        with pytest.raises(reader.DatasetError):  # the training CLI reads the manifest through the same checks
            configs.build(configs_args(configs, ds))


def configs_args(configs, ds):
    import argparse

    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return p.parse_args(["--data", str(ds), "--stream", "x"])


@pytest.mark.parametrize(
    "arrays_, message",
    [
        ({"offsets": np.array([0, 4, 2, 6, 8])}, "'offsets' must be integers from 0, never decreasing"),
        ({"labels": np.array([0.0, 1.5, 0.0, 1.0])}, "'labels' must be \\(n,\\) integers"),
        (
            {"stream/x": np.arange(16).astype(str).reshape(8, 2)},
            "stream 'x' holds <U21 values, the manifest says float32",
        ),
    ],
)
def test_shard_index_is_validated(tmp_path, arrays_, message):
    from jaxgest.data import reader

    ds = _dataset(tmp_path)
    _tamper_shard(ds, **arrays_)
    with pytest.raises(reader.DatasetError, match=message):
        reader.open_dataset(ds)


def test_reader_refuses_non_finite_values_and_warns_on_shared_samples(tmp_path):
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader

    x = np.zeros((8, 2), np.float32)
    x[5, 1] = np.inf  # sample s2, a valid frame
    ds = _dataset(tmp_path, x)
    with pytest.raises(reader.DatasetError, match="stream 'x' of sample 's2' holds NaN or inf"):
        data.load_split(reader.open_dataset(ds), "test", ["x"])
    ok = _dataset(tmp_path / "ok")
    _tamper_manifest(ok, lambda m: {**m, "splits": {"train": ["s0", "s1", "s2"], "test": ["s2", "s3"]}})
    with pytest.warns(DatasetWarning, match="share 1 samples"):
        data.prepare_data(data.DataConfig(str(ok), ("x",), "train", "test"))


# --------------------------------------------------------------------------- 5. work directories


def test_workdir_lock_file_and_record_errors(tmp_path):
    from jaxgest.runs import checkpoint

    with checkpoint.workdir_lock(tmp_path / "w"):
        with pytest.raises(checkpoint.RunDirectoryError, match=f"in use by another run \\(pid {os.getpid()}\\)"):
            with checkpoint.workdir_lock(tmp_path / "w"):
                pass
    with checkpoint.workdir_lock(tmp_path / "w"):  # released when the first run ends
        pass
    (tmp_path / "f").write_text("")
    with pytest.raises(checkpoint.RunDirectoryError, match="is a file, not a directory"):
        with checkpoint.workdir_lock(tmp_path / "f"):
            pass
    for content in ("", '{"task": "restcn", "train_c', "{}"):
        (tmp_path / "w" / "run.json").write_text(content)
        with pytest.raises(checkpoint.RunDirectoryError, match=str(tmp_path / "w" / "run.json")):
            checkpoint.read_run(tmp_path / "w")


def test_torn_metrics_line_is_tolerated_and_repaired(tmp_path):
    from jaxgest.runs import plots as report
    from jaxgest.training import loop as train

    path = tmp_path / "metrics.jsonl"
    lines = [{"event": "train", "step": s, "loss": 1.0} for s in (2, 4, 6)]
    path.write_text("".join(json.dumps(r) + "\n" for r in lines) + '{"event": "train", "st')
    assert report.read_metrics(path) == lines  # the torn last line is left out
    train.MetricsLog(path, resume_step=4)  # resuming from step 4: step 6 and the torn line go
    assert report.read_metrics(path) == lines[:2] and path.read_text().endswith("}\n")
    path.write_text('{"a": 1}\n{broken\n{"b": 2}\n')
    with pytest.raises(report.MetricsLogError, match="metrics.jsonl:2"):
        report.read_metrics(path)


# --------------------------------------------------------------------------- 6. checkpoints


def test_corrupt_latest_checkpoint_falls_back_to_the_newest_good_one(tmp_path, capsys):
    from jaxgest.runs import checkpoint

    mgr = checkpoint.manager(tmp_path, keep=3)
    for step in (2, 4):
        checkpoint.save(mgr, {"w": np.full(64, float(step), np.float32)}, step)
    blob = max((tmp_path / "checkpoints" / "4").rglob("d/*"), key=lambda p: p.stat().st_size)
    raw = bytearray(blob.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # two flipped bytes
    raw[len(raw) // 2 + 1] ^= 0xFF
    blob.write_bytes(bytes(raw))
    target = {"w": np.zeros(64, np.float32)}
    restored = checkpoint.restore(mgr, target, set_aside=True)
    err = capsys.readouterr().err
    assert "checkpoints/4: checkpoint files differ from their digest" in err and "restored checkpoint 2" in err
    assert float(restored["w"][0]) == 2.0
    assert (tmp_path / checkpoint.SET_ASIDE / "4").is_dir() and mgr.all_steps() == [2]
    checkpoint.save(mgr, {"w": np.full(64, 4.0, np.float32)}, 4)  # the resumed run saves step 4 again
    assert float(checkpoint.restore(mgr, target)["w"][0]) == 4.0
    with pytest.raises(checkpoint.CheckpointMismatchError, match="cannot restore into this model"):
        checkpoint.restore(mgr, {"w": np.zeros(64, np.float32), "b": np.zeros(1, np.float32)})  # intact: no fallback
    assert "trying checkpoint" not in capsys.readouterr().err
    mgr.close()


# --------------------------------------------------------------------------- 8. the online CLI under --follow


def test_follow_reports_odd_names_once_and_goes_on(tmp_path, capsys):
    from experiments import online as online_cli

    frame = json.dumps({"people": []})
    for name in (
        "v_000000000000_keypoints.json",
        "v_keypoints.json",
        "w_000000000001_keypoints.json",
        "v_000000000001_keypoints.json",
        "v_000000000002_keypoints.json",
    ):
        (tmp_path / name).write_text(frame)
    (tmp_path / "v_000000000003_keypoints.json").write_text("[" * 100_000)  # deeply nested: an error line
    got = [n for n, _ in online_cli.frame_source(tmp_path, follow=True, idle=0.1, poll=0.02)]
    assert got == [0, 1, 2, 3]  # the odd names stop nothing
    errors = [json.loads(line)["error"] for line in capsys.readouterr().out.splitlines()]
    assert len(errors) == 2 and "no 12-digit frame number" in errors[0] and "frame 1 also in" in errors[1]
    with pytest.raises(openpose.OpenPoseError, match="malformed JSON"):
        online_cli.read_live_frame(tmp_path / "v_000000000003_keypoints.json", follow=True, retries=1, poll=0.0)


def test_recogniser_never_takes_a_non_finite_frame():
    from jaxgest.errors import UserError
    from jaxgest.models import lstm
    from jaxgest.serving import streaming as online

    rec = online.JaxRecogniser(lstm.LSTMConfig(num_classes=2), ("a", "b"), "x", 3, step=None, feature_fn=lambda f: f)
    with pytest.raises(UserError, match="NaN or inf"):
        rec.features(np.array([1.0, np.inf, 0.0], np.float32))


def test_garbage_orbax_metadata_is_one_line_and_set_aside_on_resume(tmp_path, capsys):
    from jaxgest.runs import checkpoint

    mgr = checkpoint.manager(tmp_path, keep=3)
    for step in (2, 4):
        checkpoint.save(mgr, {"w": np.full(8, float(step), np.float32)}, step)
    mgr.close()
    (tmp_path / "checkpoints" / "4" / "_CHECKPOINT_METADATA").write_text("[]")
    with pytest.raises(
        checkpoint.CheckpointCorruptError, match="orbax cannot open the checkpoints .*checkpoint 4 fails"
    ):
        checkpoint.manager(tmp_path, keep=3)
    mgr = checkpoint.manager(tmp_path, keep=3, set_aside=True)  # what a resuming run does
    assert "checkpoint 4 failed its digest and was moved" in capsys.readouterr().err
    assert float(checkpoint.restore(mgr, {"w": np.zeros(8, np.float32)})["w"][0]) == 2.0
    mgr.close()


# --------------------------------------------------------------------------- 9. a sharded step under load (issue 26)

ROOT = DATA.parents[1]
# a collective that waits this long aborts the process: a deadlock fails the test in seconds, not XLA's 40
SHORT_RENDEZVOUS = (
    "--xla_cpu_collective_call_terminate_timeout_seconds=10 --xla_cpu_collective_call_warn_stuck_timeout_seconds=5"
)


def _beside_spinning_processes(cmd: list[str], n: int = 3) -> subprocess.CompletedProcess:
    import sys

    env = {**os.environ, "XLA_FLAGS": SHORT_RENDEZVOUS, "PYTHONPATH": str(ROOT)}
    burners = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]
    try:
        return subprocess.run([sys.executable, *cmd], cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    finally:
        for b in burners:
            b.kill()
            b.wait()


def test_the_default_lstm_training_is_one_device_and_finishes_beside_cpu_bound_processes(tiny_dataset, tmp_path):
    from jaxgest import models

    assert models.default_host_devices("lstm", 64) == 1  # no collective, nothing to deadlock
    out = _beside_spinning_processes(
        [
            "-m",
            "experiments.train",
            "--model",
            "lstm",
            "--data",
            str(tiny_dataset),
            "--stream",
            "x3d",
            "--hidden",
            "8",
            "--frames",
            "16",
            "--batch_size",
            "4",
            "--steps",
            "300",
            "--eval_every",
            "300",
            "--log_every",
            "100",
            "--workdir",
            str(tmp_path / "w"),
            "--no_progress",
        ]
    )
    assert out.returncode == 0, (out.stdout + out.stderr)[-2000:]
    assert len(json.loads((tmp_path / "w" / "results.json").read_text())["devices"]) == 1


# a sharded LSTM step dispatched as the training loop dispatches it (jaxgest.devices.cpu.InFlight); without the bound
# this loop aborts with XLA's rendezvous timeout within a few hundred steps beside three spinning processes
SHARDED_LOOP = """
import jax, jax.numpy as jnp
from jaxgest.devices import cpu
cpu.configure(host_devices=2)
from benchmarks.train_step import random_batch
from jaxgest import models
from jaxgest.data import pipeline as data_lib
from jaxgest.devices import mesh as mesh_lib
from jaxgest.training import steps
module = models.get("lstm")
config = module.Config(num_classes=5)
task = module.task(config, ("openpose",))
cfg = steps.TrainConfig(batch_size=8, frames=16, **module.train_defaults(config))
host = random_batch({"openpose": (16, 100)}, 8, 5)
mesh = mesh_lib.data_mesh()
variables = steps.init_variables(task, {k: jnp.asarray(v) for k, v in host.items()}, 0)
tx = steps.make_optimizer(cfg)
state = mesh_lib.replicate(steps.create_state(task, variables, cfg, tx), mesh)
weights = mesh_lib.replicate(jax.tree_util.tree_map(jnp.asarray, task.weights), mesh)
step = cpu.jit(steps.make_train_step(task, tx, cfg.freeze), donate_argnums=0)
in_flight = cpu.InFlight(2)
for i in range(3000):
    state, metrics = step(state, mesh_lib.shard_batch(host, mesh), weights)
    in_flight.admit(metrics["loss"])
jax.block_until_ready(state)
print("done", len(mesh.devices.flat))
"""


def test_a_sharded_lstm_step_kept_two_steps_ahead_never_deadlocks_beside_cpu_bound_processes():
    out = _beside_spinning_processes(["-c", SHARDED_LOOP])
    assert out.returncode == 0 and out.stdout.split()[-2:] == ["done", "2"], (out.stdout + out.stderr)[-2000:]


# --------------------------------------------------------------------------- 10. converters, second pass (issue 26)


def _op_frame(path, bodies):
    """An OpenPose frame file with one person per (25, 3) body."""
    path.write_text(
        json.dumps(
            {"version": 1.3, "people": [{"pose_keypoints_2d": np.asarray(b, float).ravel().tolist()} for b in bodies]}
        )
    )


def _op_body(x, y, conf=0.9):
    b = np.zeros((25, 3))
    b[:, 0], b[:, 1], b[:, 2] = x + np.linspace(-20, 20, 25), y + np.linspace(-10, 80, 25), conf
    return b


def _op_folders(root, lengths=(3, 5)):
    """root/<class>/<recording>/ of len frames each, one person."""
    for c, n in enumerate(lengths):
        rec = root / f"class{c}" / "r0"
        rec.mkdir(parents=True)
        for t in range(n):
            _op_frame(rec / f"v_{t:012d}_keypoints.json", [_op_body(100 + t, 100)])
    return root


def test_a_fifo_named_like_a_source_file_is_rejected_not_read(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    os.symlink(NTU_FILE.resolve(), src / NTU_FILE.name)
    os.mkfifo(src / "S001C001P001R001A012.skeleton")  # reading it would wait for a writer forever
    manifest = ntu.convert_ntu(src, tmp_path / "out", missing=None, progress=False)
    assert manifest["num_samples"] == 1
    assert "not a regular file" in {r["id"]: r["reason"] for r in manifest["rejected"]}["S001C001P001R001A012"]
    rec = _op_folders(tmp_path / "op")
    os.mkfifo(rec / "class0" / "r0" / "v_000000000009_keypoints.json")
    manifest = openpose.convert_folders(rec, tmp_path / "op_out", test_fraction=0.0, progress=False)
    assert manifest["num_samples"] == 1 and "a FIFO, not a regular file" in manifest["rejected"][0]["reason"]


def test_ntu_names_and_missing_lists_hold_ascii_digits_only(tmp_path):
    with pytest.raises(ntu.NtuNameError):
        ntu.NtuName.parse("S001C001P001R001A\u0661\u0662\u0663")  # Arabic-Indic digits
    junk = tmp_path / "missing.bin"
    junk.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ntu.NtuSourceError, match=r"--missing .*missing.bin: no NTU sample name"):
        ntu.plan_conversion(NTU_FILE.parent, missing=junk)


def test_a_crowded_openpose_frame_is_tracked_in_bounded_work(tmp_path):
    rng = np.random.default_rng(0)
    bodies = [[_op_body(*rng.uniform(0, 5000, 2), conf=0.1) for _ in range(1500)] for _ in range(4)]
    for t, frame in enumerate(bodies):
        frame[700 + t] = _op_body(50, 50, conf=1.0)  # the main person, never at the same index
        _op_frame(tmp_path / f"v_{t:012d}_keypoints.json", frame)
    seq = openpose.read_sequence(tmp_path)
    np.testing.assert_allclose(seq.body[:, 1, :2], np.tile(_op_body(50, 50)[1, :2], (4, 1)), rtol=1e-5)


def test_a_recording_of_all_zero_people_is_rejected(tmp_path):
    for t in range(3):
        _op_frame(tmp_path / f"v_{t:012d}_keypoints.json", [np.zeros((25, 3))] * 2)
    with pytest.raises(openpose.OpenPoseError, match="every person listed has all keypoints zero"):
        openpose.read_sequence(tmp_path)


def test_openpose_records_its_frame_range_and_bounds_interpolation(tmp_path):
    manifest = openpose.convert_folders(
        _op_folders(tmp_path / "op", (3, 5)), tmp_path / "out", test_fraction=0.0, progress=False
    )
    assert manifest["info"]["frames"] == [3, 5]  # the training CLI's default T is 5, not 300
    rec = tmp_path / "gap" / "c" / "r0"
    rec.mkdir(parents=True)
    for n in (1, 300_001):
        _op_frame(rec / f"v_{n:012d}_keypoints.json", [_op_body(100, 100)])
    manifest = openpose.convert_folders(
        tmp_path / "gap", tmp_path / "gap_out", test_fraction=0.0, interpolate=True, progress=False
    )
    assert manifest["num_samples"] == 0 and "would make 300,001 frames" in manifest["rejected"][0]["reason"]


def test_an_ntu_file_of_empty_frames_is_refused_before_its_grid(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    (src / "S001C001P001R001A001.skeleton").write_text("53000\n1\n" + _ntu_body(7) + "0\n" * 52999)
    manifest = ntu.convert_ntu(src, tmp_path / "out", missing=None, progress=False)
    assert manifest["num_samples"] == 0 and "53000 frames x 1 distinct bodies" in manifest["rejected"][0]["reason"]


def test_arrays_that_would_not_fit_are_refused_from_their_headers(tmp_path):
    zeros = tmp_path / "zeros.npz"
    np.savez_compressed(zeros, x=np.zeros((1200, 300, 25, 30), np.float32), y=np.zeros(1200, np.int64))
    with pytest.raises(arrays.ArraysError, match=r"zeros.npz: its arrays declare 1,030 MB \('x'"):
        arrays.load_arrays(zeros)
    import io
    import zipfile

    header = b"{'descr': '<f4', 'fortran_order': False, 'shape': (1000000000000, 100), }"
    header += b" " * (117 - len(header)) + b"\n"
    with zipfile.ZipFile(tmp_path / "forged.npz", "w") as z:
        z.writestr("x.npy", b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header)
        buf = io.BytesIO()
        np.save(buf, np.zeros(2, np.int64))
        z.writestr("y.npy", buf.getvalue())
    with pytest.raises(arrays.ArraysError, match=r"'x' \(1000000000000, 100\) float32"):
        arrays.load_arrays(tmp_path / "forged.npz")


def test_many_duplicate_array_ids_are_reported_in_linear_time(tmp_path):
    n = 100_000  # the former count-per-id check took minutes here
    np.savez(tmp_path / "d.npz", x=np.zeros((n, 2, 1), np.float32), y=np.zeros(n, np.int64), ids=np.array(["a"] * n))
    with pytest.raises(arrays.ArraysError, match=r"'ids' not unique, e.g. \['a'\]"):
        arrays.load_arrays(tmp_path / "d.npz")


def _tiny_sample(i: int) -> shards.Sample:
    return shards.Sample(f"s{i}", 0, {"x": np.zeros((2, 1), np.float32)})


def test_more_workers_than_items_start_no_more_processes(tmp_path, monkeypatch):
    import multiprocessing

    started = []
    real = multiprocessing.get_context

    def spy(method=None):
        ctx = real(method)

        class Ctx:
            def __getattr__(self, name):
                return getattr(ctx, name)

            def Pool(self, n, *a, **kw):  # noqa: N802
                started.append(n)
                return ctx.Pool(n, *a, **kw)

        return Ctx()

    monkeypatch.setattr(multiprocessing, "get_context", spy)
    writer = shards.DatasetWriter(
        tmp_path / "out", name="w", classes=["a"], streams={"x": shards.StreamSpec((1,))}, fingerprint={"w": 1}
    )
    shards.convert(
        [0, 1],
        _tiny_sample,
        writer,
        splits={"train": ["s0", "s1"]},
        item_id=lambda i: f"s{i}",
        workers=100_000,
        progress=False,
    )
    assert started == [2]


def test_a_list_path_outside_keypoints_is_rejected(tmp_path):
    from data_prep import chalearn

    lists = tmp_path / "lists"
    lists.mkdir()
    (lists / "train_list.txt").write_text("../../elsewhere.avi ../../e.avi 1\n/abs/M_1.avi /abs/K_1.avi 1\n")
    _, items, rejected, _ = chalearn.plan(lists, tmp_path / "kp")
    assert items == [] and all("not a path inside --keypoints" in r["reason"] for r in rejected) and len(rejected) == 2


def test_an_output_inside_its_source_is_refused(tmp_path):
    src = _op_folders(tmp_path / "op")
    with pytest.raises(shards.ShardError, match=r"--out .*op/out lies inside --src"):
        openpose.convert_folders(src, src / "out", test_fraction=0.0, progress=False)
    assert not (src / "out").exists()
    with pytest.raises(shards.ShardError, match="lies inside --out"):
        ntu.convert_ntu(tmp_path / "w" / "src", tmp_path / "w", missing=None, progress=False)
    np.savez(tmp_path / "a.npz", x=np.zeros((2, 2, 1), np.float32), y=np.zeros(2, np.int64))
    with pytest.raises(shards.ShardError, match="--npz .*a.npz lies inside --out"):
        arrays.convert_arrays(tmp_path / "a.npz", tmp_path, progress=False)


# --------------------------------------------------------------------------- 11. runs, exports, predictions (issue 26)


def test_an_empty_split_is_an_error_and_testing_on_the_training_split_warns(tmp_path):
    from jaxgest.data import pipeline as data
    from jaxgest.data import reader

    ds = _dataset(tmp_path)
    _tamper_manifest(ds, lambda m: {**m, "splits": {"train": ["s0", "s1"], "test": []}})
    with pytest.raises(reader.DatasetError, match="split 'test' is empty: nothing to train or evaluate on"):
        data.prepare_data(data.DataConfig(str(ds), ("x",), "train", "test"))
    with pytest.warns(DatasetWarning, match="the test split is the training split 'train'"):
        data.prepare_data(data.DataConfig(str(_dataset(tmp_path / "ok")), ("x",), "train", "train"))


def test_a_nan_in_the_run_records_normaliser_is_refused(tmp_path):
    from jaxgest.runs import checkpoint

    record = {
        "task": "lstm",
        "train_config": {},
        "data_config": {},
        "normalizers": {"x": {"mean": [0.0, float("nan")], "std": [1.0, 1.0]}},
    }
    (tmp_path / "run.json").write_text(json.dumps(record))
    with pytest.raises(checkpoint.RunDirectoryError, match=r"run.json: normalizers.x: .* finite numbers, std > 0"):
        checkpoint.read_run(tmp_path)


def test_a_checkpoint_that_cannot_be_written_is_one_error_keeping_the_earlier_ones(tmp_path):
    from jaxgest.runs import checkpoint

    class Full:
        directory = tmp_path / "checkpoints"

        def save(self, *a, **kw):
            raise ValueError('OUT_OF_RANGE: Error writing "params" ...: Failed writing: "x": No space left on device')

        def all_steps(self):
            return [200]

    with pytest.raises(
        checkpoint.CheckpointWriteError,
        match=r"cannot write checkpoint 400: No space left on device; "
        "checkpoint 200 is kept",
    ):
        checkpoint.save(Full(), {"w": np.zeros(2)}, 400)


def test_evaluate_names_an_unwritable_output_before_evaluating(tmp_path):
    from experiments import evaluate

    (tmp_path / "file").write_text("")
    with pytest.raises(evaluate.UserError, match=r"--out .*file/eval: cannot write the results there"):
        evaluate._writable_dir(tmp_path / "file" / "eval", "--out")


def test_fuse_refuses_weights_that_are_not_a_weighting_and_an_out_that_is_not_a_file(tmp_path, capsys):
    from experiments import fuse

    for weights in ("nan,1", "0,0", "-1,1"):
        with pytest.raises(SystemExit):
            fuse.main([str(tmp_path), str(tmp_path), f"--weights={weights}"])
        assert "--weights: finite weights >= 0, not all 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        fuse.main([str(tmp_path), str(tmp_path), "--out", str(tmp_path)])
    assert "expected a FILE.npz" in capsys.readouterr().err


def test_predict_refuses_top_0_and_nan_frames(tmp_path, capsys):
    from experiments import predict

    for top in ("0", "-1"):
        with pytest.raises(SystemExit):
            predict.main(["--model", "m.onnx", "x.npz", f"--top={top}"])
        assert "argument --top: must be an integer >= 1" in capsys.readouterr().err
    x = np.zeros((5, 50, 3), np.float32)
    x[3, 7, 0] = np.nan
    np.savez(tmp_path / "r.npz", openpose=x)
    with pytest.raises(predict.InputError, match=r"r.npz: 'openpose' frame 3 holds NaN or inf"):
        list(predict.recordings(tmp_path / "r.npz", "openpose"))


def _sidecar(tmp_path, **edits):
    from jaxgest.data.format import sha256_file
    from jaxgest.serving import onnx_runtime as runtime

    model = tmp_path / "m.onnx"
    model.write_bytes(b"graph bytes")
    meta = {
        "format": runtime.SIDECAR_FORMAT,
        "version": runtime.SIDECAR_VERSION,
        "task": "restcn",
        "classes": ["a", "b", "c"],
        "stream": "x3d",
        "num_features": 6,
        "features": "flatten",
        "align_3d": False,
        "spatial": None,
        "modality": None,
        "frames": 16,
        "crop": "start",
        "graphs": {"sequence": "m.onnx"},
        "sha256": {"m.onnx": sha256_file(model)},
    }
    meta["sidecar_sha256"] = runtime.sidecar_digest(meta)
    meta.update(edits)
    (tmp_path / "m.json").write_text(json.dumps(meta))
    return model


@pytest.mark.parametrize(
    "edits, message",
    [
        ({"version": 4, "sidecar_sha256": None, "classes": ["a"]}, "'classes' must be a list of at least 2 distinct"),
        ({"version": 4, "frames": "abc"}, "'frames' must be a frame count >= 1, got 'abc'"),
        ({"version": 4, "frames": 0}, "'frames' must be a frame count >= 1, got 0"),
        ({"version": 4, "graphs": {"sequence": "../m.onnx"}}, "'graphs' must be {kind: file name beside the sidecar}"),
        (
            {"version": 4, "graphs": {"sequence": "m.onnx", "step": "m.onnx"}, "state_shape": [1, 2, 3]},
            "'state_shape' must be",
        ),
        ({"classes": ["c", "b", "a"]}, "the sidecar was edited since experiments.export"),
    ],
)
def test_export_sidecars_are_checked_and_carry_digests(tmp_path, edits, message):
    from jaxgest.serving import onnx_runtime as runtime

    runtime.read_sidecar(_sidecar(tmp_path))  # as exported
    with pytest.raises(runtime.ModelFileError, match=message.replace("[", r"\[").replace("{", r"\{")):
        runtime.read_sidecar(_sidecar(tmp_path, **edits))


def test_an_edited_exported_graph_is_refused(tmp_path):
    from jaxgest.serving import onnx_runtime as runtime

    model = _sidecar(tmp_path)
    model.write_bytes(b"graph bytes, edited")
    with pytest.raises(
        runtime.ModelFileError, match=r"m.onnx: sha256 differs from the one its sidecar m.json recorded"
    ):
        runtime.read_sidecar(model)


def test_the_one_sidecar_reader_reads_a_fused_export_and_the_recogniser_refuses_it(tmp_path):
    from jaxgest import serving
    from jaxgest.evaluation import fusion
    from jaxgest.serving import onnx_runtime as runtime

    members = [
        {"modality": "joint", "model": "m.joint.onnx", "weight": 2},
        {"modality": "bone", "model": "m.bone.onnx", "weight": 1.0},
    ]
    fusion.write_fused_sidecar(
        tmp_path / "m.json", [tmp_path / m["model"] for m in members], [2, 1.0], ["joint", "bone"]
    )
    for name in ("m.json", "m.onnx"):  # the fused JSON, or the .onnx that no single graph holds
        meta = runtime.read_sidecar(tmp_path / name)
        assert meta["format"] == fusion.FUSED_FORMAT and meta["members"] == [
            {"modality": m["modality"], "model": tmp_path / m["model"], "weight": float(m["weight"])} for m in members
        ]
        with pytest.raises(runtime.ModelFileError, match=f"{name}: a multi-stream export has no streaming step"):
            serving.load_recogniser(tmp_path / name)
    (tmp_path / "m.json").write_text(
        json.dumps({"format": fusion.FUSED_FORMAT, "version": 1, "members": [{"model": "m.joint.onnx", "weight": 0}]})
    )
    with pytest.raises(fusion.MultiStreamError, match="every member's weight is 0"):
        runtime.read_sidecar(tmp_path / "m.json")


def test_a_sidecar_state_shape_that_is_not_the_step_graphs_is_refused(tmp_path):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    import onnx
    from test_export import F, K, _lstm, _normalizer

    from jaxgest import serving
    from jaxgest.serving import export
    from jaxgest.serving import onnx_runtime as runtime

    cfg, v = _lstm()
    onnx.save_model(export.lstm_step_graph(cfg, v, _normalizer()), str(tmp_path / "m.step.onnx"))
    (tmp_path / "m.onnx").write_bytes(b"")
    meta = {
        "format": runtime.SIDECAR_FORMAT,
        "version": 4,
        "task": "lstm",
        "classes": [str(k) for k in range(K)],
        "stream": "x",
        "num_features": F,
        "features": "flatten",
        "frames": 16,
        "crop": "start",
        "graphs": {"sequence": "m.onnx", "step": "m.step.onnx"},
        "state_shape": [2, 2, 1, 64],
    }
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(runtime.ModelFileError, match=r"state_shape \[2, 2, 1, 64\] does not match the step graph"):
        serving.load_recogniser(tmp_path / "m.onnx")
    (tmp_path / "m.json").write_text(json.dumps({**meta, "state_shape": [2, 2, 1, 8]}))
    assert serving.load_recogniser(tmp_path / "m.onnx").init_state().shape == (2, 2, 1, 8)
