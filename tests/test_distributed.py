"""Process groups (jaxgest.devices.distributed, experiments.launch): 2 local processes x 1 CPU device each.

The multi-process tests start real processes through the launcher (gloo collectives on CPU) and
compare with one process of 2 forced host devices, run beside them: the same global batches, so
the same parameters bit for bit (params_sha256), the same predictions and metrics.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jaxgest.data import pipeline as data
from jaxgest.data import reader
from jaxgest.devices import distributed
from jaxgest.devices.distributed import GroupConfig

ROOT = Path(__file__).resolve().parents[1]
TESTS = Path(__file__).resolve().parent
GRACE_S = 3

# --------------------------------------------------------------------------- the process group's settings


def test_group_settings_come_from_flags_over_the_environment():
    import argparse

    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "4", "JAX_PROCESS_ID": "3"}
    cfg = distributed.config_from_env(env)
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id, cfg.mode) == ("10.0.0.1:1234", 4, 3, "auto")
    assert distributed.wanted(cfg, env)
    p = argparse.ArgumentParser()
    distributed.add_flags(p)
    args = p.parse_args(["--process_id", "1", "--distributed_timeout", "7"])
    cfg = distributed.config_from_args(args, env)
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id, cfg.timeout_s) == ("10.0.0.1:1234", 4, 1, 7)
    with pytest.raises(SystemExit):
        p.parse_args(["--num_processes", "0"])  # refused at parse time


def test_a_single_process_asks_for_no_group():
    assert not distributed.wanted(distributed.config_from_env({}), {})
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "node[01-02]", "SLURM_PROCID": "0", "SLURM_LOCALID": "0"}
    assert not distributed.wanted(GroupConfig(), {**slurm, "SLURM_NTASKS": "1"})  # one task: unchanged
    assert distributed.wanted(GroupConfig(), {**slurm, "SLURM_NTASKS": "8"})  # JAX's SLURM detection fills in the rest
    assert not distributed.wanted(GroupConfig(mode="off"), {**slurm, "SLURM_NTASKS": "8"})
    assert distributed.wanted(GroupConfig(mode="on"), {})
    assert not distributed.initialize(GroupConfig(mode="off")) and distributed.process_count() == 1
    assert distributed.is_primary() and distributed.describe() == {}


@pytest.mark.parametrize(
    "cfg, match",
    [
        (GroupConfig(num_processes=2, process_id=2, coordinator="h:1"), "--process_id 2 must lie in 0 .. 1"),
        (GroupConfig(num_processes=2, process_id=0, coordinator="no-port"), "expected HOST:PORT"),
        (GroupConfig(num_processes=2, process_id=1, coordinator="h:1", timeout_s=0), "must be >= 1 second"),
    ],
)
def test_bad_group_settings_are_user_errors(cfg, match):
    with pytest.raises(distributed.DistributedError, match=match):
        distributed.initialize(cfg)
    with pytest.raises(distributed.DistributedError, match="JAX_NUM_PROCESSES='two'"):
        distributed.config_from_env({"JAX_NUM_PROCESSES": "two"})


# --------------------------------------------------------------------------- each process's share of a batch


def test_rows_of_a_batch_built_apart_are_the_whole_batch():
    rng = np.random.default_rng(0)
    lengths = rng.integers(3, 30, 12)
    values = rng.standard_normal((lengths.sum(), 5)).astype(np.float32)
    streams = {"x": reader.Ragged(values, np.concatenate([[0], np.cumsum(lengths)]))}
    labels = rng.integers(0, 3, 12).astype(np.int32)
    halves = (np.arange(0, 3), np.arange(3, 6))  # 2 processes, a global batch of 6
    kw = dict(batch_size=6, frames=10, seed=3, num_steps=4, crop="random")  # random crops: drawn for the whole batch
    whole = list(data.train_batches(streams, labels, **kw))
    parts = [list(data.train_batches(streams, labels, rows=r, **kw)) for r in halves]
    for w, a, b in zip(whole, *parts):
        for k in w:
            np.testing.assert_array_equal(w[k], np.concatenate([a[k], b[k]]))
    # evaluation: the last batch padded; the processes' valid rows cover every sample once
    seen = []
    for r in halves:
        for b in data.eval_batches(streams, labels, batch_size=6, frames=10, rows=r):
            seen.extend(b["index"][b["weight"] > 0].tolist())
    whole = [b for b in data.eval_batches(streams, labels, batch_size=6, frames=10)]
    assert sorted(seen) == list(range(12)) and len(whole) == 2


# --------------------------------------------------------------------------- the launcher


def _launch(
    args: list[str], env: dict | None = None, timeout: float = 120
) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    out = subprocess.run(
        [sys.executable, "-m", "experiments.launch", "--grace", str(GRACE_S), *args],
        cwd=ROOT,
        env={**_env(), **(env or {})},
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    return out, time.monotonic() - t0


def _env() -> dict[str, str]:
    """One CPU device per process (conftest forces 4 in this one), the worktree's jaxgest, a bounded join."""
    return {
        **os.environ,
        "XLA_FLAGS": "",
        "JAX_PLATFORMS": "cpu",
        "PYTHONPATH": str(ROOT),
        "JAXGEST_DISTRIBUTED_TIMEOUT": "60",
    }


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


SLEEPER = "import os, sys, time; print('pid', os.getpid(), flush=True); time.sleep(120)"


def test_a_process_that_dies_stops_the_others():
    # process 1 fails at once; process 0 would run for two minutes
    code = f"import os, sys\nif os.environ['JAX_PROCESS_ID'] == '1': sys.exit(3)\n{SLEEPER}"
    out, took = _launch(["--processes", "2", "--", sys.executable, "-c", code])
    assert out.returncode == 3, out.stderr
    assert "error: process 1 of 2" in out.stderr and "exited with status 3" in out.stderr
    assert took < GRACE_S + 30
    pid = int(out.stdout.split("[0] pid ")[1].split()[0])
    assert not _alive(pid)  # nothing left running


def test_a_process_that_cannot_reach_the_coordinator_stops_the_group():
    # process 0 never starts the coordinator; process 1 gives up after its timeout, in one error line
    code = (
        "import os, sys\nfrom jaxgest.devices import distributed\n"
        f"if os.environ['JAX_PROCESS_ID'] == '0':\n    {SLEEPER}\n"
        "try:\n    distributed.initialize()\nexcept distributed.DistributedError as e:\n    sys.exit(f'error: {e}')\n"
    )
    out, took = _launch(
        ["--processes", "2", "--", sys.executable, "-c", code], env={"JAXGEST_DISTRIBUTED_TIMEOUT": "3"}
    )
    assert out.returncode == 1, out.stderr
    assert "[1] error: process 1 of 2 could not reach the coordinator at 127.0.0.1:" in out.stdout
    assert "error: process 1 of 2" in out.stderr and took < 3 + GRACE_S + 30
    assert not _alive(int(out.stdout.split("[0] pid ")[1].split()[0]))


# --------------------------------------------------------------------------- training in 2 processes


def tiny_experiment(dataset: str, steps: int):
    """(task, DataConfig, TrainConfig) of the multi-process runs: a two-unit Res-TCN, global batch 4."""
    from jaxgest.models import res_tcn
    from jaxgest.training import steps as steps_lib

    task = res_tcn.task(res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2))), "x3d")
    cfg = steps_lib.TrainConfig(
        steps=steps, batch_size=4, eval_batch_size=6, frames=16, eval_every=2, log_every=2, data_parallel=True
    )
    return task, data.DataConfig(dataset, ("x3d",), "train", "test"), cfg


SETTINGS = [{"l1": 0.0}, {"l1": 1e-3}, {"l1": 1e-2}, {"l1": 3e-2}]


def run_tiny(kind: str, dataset: str, workdir: str, steps: int) -> dict:
    """One run ("train") or a sweep of S settings ("sweepS", the first S of SETTINGS) of ``tiny_experiment``:
    what the driver runs in each process."""
    from jaxgest.training import loop as train
    from jaxgest.training import sweep

    task, dc, cfg = tiny_experiment(dataset, steps)
    if kind.startswith("sweep"):
        return sweep.sweep_and_evaluate(task, dc, cfg, workdir, SETTINGS[: int(kind[5:])], progress=False)
    return train.train_and_evaluate(task, dc, cfg, workdir, progress=False)


# what experiments.train does before building anything: the CPU settings (D host devices), then the group
# and ends as the training CLIs do (an interruption: its "interrupted: ..." line and the signal's status)
DRIVER = f"""
import sys
sys.path.insert(0, {str(TESTS)!r})
from experiments import cli
from jaxgest.devices import cpu
from jaxgest.devices import distributed
cpu.configure(host_devices=int(sys.argv[5]))
distributed.initialize()  # from the launcher's environment; none without it
import test_distributed
with cli.training_exits():
    test_distributed.run_tiny(*sys.argv[1:4], int(sys.argv[4]))
"""


def _start(
    tmp: Path,
    kind: str,
    dataset: Path,
    workdir: Path,
    steps: int,
    processes: int = 2,
    devices: int = 2,
    grace: float = GRACE_S,
) -> subprocess.Popen:
    """``run_tiny`` in ``processes`` x 1 device (through the launcher), or in 1 process x ``devices`` host devices
    (``processes`` 1)."""
    driver = tmp / "driver.py"
    driver.write_text(DRIVER)
    run = [
        sys.executable,
        str(driver),
        kind,
        str(dataset),
        str(workdir),
        str(steps),
        "1" if processes > 1 else str(devices),
    ]
    launch = [sys.executable, "-m", "experiments.launch", "--processes", str(processes), "--grace", str(grace), "--"]
    return subprocess.Popen(
        launch + run if processes > 1 else run,
        cwd=ROOT,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _finish(proc: subprocess.Popen, timeout: float = 240) -> str:
    out, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, out[-3000:]
    return out


STEPS = 4


@pytest.fixture(scope="module")
def two_process_run(tiny_dataset, tmp_path_factory) -> tuple[Path, Path]:
    """(an uninterrupted 2-process run of STEPS steps (checkpoints at 2 and 4), the same in 1 process x 2 devices)."""
    tmp = tmp_path_factory.mktemp("two")
    runs = [
        _start(tmp, "train", tiny_dataset, tmp / name, STEPS, processes) for name, processes in (("run", 2), ("ref", 1))
    ]
    for r in runs:
        _finish(r)
    return tmp / "run", tmp / "ref"


def _read(workdir: Path) -> tuple[dict, list[dict], dict[str, np.ndarray]]:
    results = json.loads((workdir / "results.json").read_text())
    # every line but its wall-clock time
    metrics = [
        {k: v for k, v in json.loads(line).items() if k != "time"}
        for line in (workdir / "metrics.jsonl").read_text().splitlines()
    ]
    with np.load(workdir / "predictions.npz") as z:
        return results, metrics, {k: z[k] for k in z.files}


def test_two_processes_equal_one_process_with_two_devices(two_process_run, tiny_dataset):
    results, metrics, preds = _read(two_process_run[0])
    ref, ref_metrics, ref_preds = _read(two_process_run[1])
    assert results["processes"] == 2 and len(results["devices"]) == 2 and results["steps"] == STEPS
    assert "processes" not in ref and len(ref["devices"]) == 2
    # the same global batches in the same order: the same parameters bit for bit
    assert results["params_sha256"] == ref["params_sha256"]
    assert metrics == ref_metrics  # one file, written once (process 0): every train, eval and test line equal
    # every test sample exactly once (16, in eval batches of 6: the last one padded)
    assert results["test_samples"] == len(reader.open_dataset(tiny_dataset).splits["test"]) == len(preds["ids"])
    for k in ref_preds:
        np.testing.assert_array_equal(preds[k], ref_preds[k])


def test_a_killed_process_group_resumes_to_the_uninterrupted_run(two_process_run, tiny_dataset, tmp_path):
    workdir = tmp_path / "run"
    launcher = _start(tmp_path, "train", tiny_dataset, workdir, STEPS)
    digests = workdir / "checkpoint_digests.json"
    deadline = time.monotonic() + 180
    while not (digests.exists() and json.loads(digests.read_text() or "{}")) and launcher.poll() is None:
        assert time.monotonic() < deadline, "no checkpoint written"
        time.sleep(0.02)
    victim = _process_of_group(launcher.pid, 1)
    os.kill(victim, signal.SIGKILL)  # right after the first checkpoint
    t0 = time.monotonic()
    out, _ = launcher.communicate(timeout=120)
    assert launcher.returncode == 128 + signal.SIGKILL, out[-3000:]
    assert f"process 1 of 2 (pid {victim}) was killed by SIGKILL" in out and time.monotonic() - t0 < GRACE_S + 30
    assert not (workdir / "results.json").exists()

    out = _finish(_start(tmp_path, "train", tiny_dataset, workdir, STEPS))
    resumed, _, _ = _read(workdir)
    assert resumed["resumed_from"] == 2, out[-2000:]  # killed right after the first checkpoint: 2 steps to go
    assert resumed["params_sha256"] == _read(two_process_run[0])[0]["params_sha256"]


def test_a_preempted_process_group_stops_with_a_checkpoint_and_resumes(tiny_dataset, tmp_path):
    # SIGTERM to the launcher, which passes it to every process (as a cluster's preemption does): JAX's
    # preemption service has them agree on one step; there every process saves it and exits 143. Steps enough that
    # the agreement lands before the end on a quiet machine (with 8, a run of fast steps could finish first)
    steps = 40
    ref = _start(tmp_path, "train", tiny_dataset, tmp_path / "ref", steps, processes=1)  # = 2 processes x 1 device
    workdir = tmp_path / "run"
    launcher = _start(tmp_path, "train", tiny_dataset, workdir, steps, grace=60)
    digests = workdir / "checkpoint_digests.json"
    deadline = time.monotonic() + 180
    while not (digests.exists() and json.loads(digests.read_text() or "{}")) and launcher.poll() is None:
        assert time.monotonic() < deadline, "no checkpoint written"
        time.sleep(0.02)
    launcher.send_signal(signal.SIGTERM)  # right after the first checkpoint (step 2)
    out, _ = launcher.communicate(timeout=120)
    assert launcher.returncode == 128 + signal.SIGTERM, out[-3000:]
    stops = {
        line.split("interrupted: SIGTERM at step ")[1].split()[0] for line in out.splitlines() if "interrupted:" in line
    }
    assert len(stops) == 1 and "[0] interrupted" in out and "[1] interrupted" in out, out[-3000:]  # one step, both
    stop = int(stops.pop())
    assert 2 <= stop < steps and not (workdir / "results.json").exists()
    assert json.loads(digests.read_text()).keys() >= {str(stop)}  # the step it stopped at, checkpointed
    logged = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines()]
    assert logged[-1]["event"] == "interrupted" and logged[-1]["step"] == stop

    out = _finish(_start(tmp_path, "train", tiny_dataset, workdir, steps))
    resumed, _, _ = _read(workdir)
    assert resumed["resumed_from"] == stop, out[-2000:]
    _finish(ref)
    assert resumed["params_sha256"] == _read(tmp_path / "ref")[0]["params_sha256"]


def _process_of_group(launcher_pid: int, index: int) -> int:
    """The pid of the launcher's child with JAX_PROCESS_ID=index."""
    for d in os.listdir("/proc"):
        try:
            ppid = int(Path(f"/proc/{d}/stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == launcher_pid and f"JAX_PROCESS_ID={index}\0".encode() in Path(f"/proc/{d}/environ").read_bytes():
                return int(d)
        except (OSError, ValueError, IndexError):
            continue
    raise AssertionError(f"no process {index} under the launcher {launcher_pid}")


def _sweeps(tmp_path: Path, dataset: Path, settings: int, ref_devices: int) -> tuple[dict, dict, str]:
    """(results of a 2-step sweep of ``settings`` in 2 processes,
    of the same in 1 process x ``ref_devices``, output)."""
    runs = [
        _start(tmp_path, f"sweep{settings}", dataset, tmp_path / name, 2, processes, ref_devices)
        for name, processes in (("sweep", 2), ("ref", 1))
    ]
    out = [_finish(r) for r in runs][0]
    results, ref = (json.loads((tmp_path / name / "results.json").read_text()) for name in ("sweep", "ref"))
    assert results["processes"] == 2 and results["settings"] == settings == ref["settings"]
    assert [r["setting"] for r in results["rows"]] == [r["setting"] for r in ref["rows"]]
    assert [r["test_accuracy"] for r in results["rows"]] == [r["test_accuracy"] for r in ref["rows"]]
    assert (tmp_path / "sweep" / "best" / "run.json").exists()  # the best setting exported, by every process's save
    return results, ref, out


def test_a_sweep_in_two_processes_equals_one_process_with_two_devices(tiny_dataset, tmp_path):
    # 3 settings do not divide over 2 processes: every process trains all 3 on its half of each batch, as before
    results, ref, out = _sweeps(tmp_path, tiny_dataset, 3, ref_devices=2)
    assert [r["params_sha256"] for r in results["rows"]] == [r["params_sha256"] for r in ref["rows"]]
    assert "settings_per_process" not in results and "all of them in every process" in out


def test_a_sweep_splits_its_settings_over_the_processes(tiny_dataset, tmp_path):
    # 4 settings over 2 processes: each process trains 2 of them on whole batches (its addressable shard of the
    # stacked state holds 2 settings), the computation of one process of one device running all 4 ...
    from jaxgest.training import sweep

    results, ref, out = _sweeps(tmp_path, tiny_dataset, 4, ref_devices=1)
    assert results["settings_per_process"] == 2 and "4 settings over 2 processes, 2 each" in out
    # ... but in vmaps of 2 settings, not 4, which XLA fuses otherwise: equal to float32 rounding, not bit for bit
    task = tiny_experiment(str(tiny_dataset), 2)[0]
    split, whole = (sweep.restore_sweep(task, tmp_path / name)[0] for name in ("sweep", "ref"))
    assert np.asarray(split.step).tolist() == np.asarray(whole.step).tolist() == [2] * 4
    for a, b in zip(*(jax.tree_util.tree_leaves((s.params, s.batch_stats)) for s in (split, whole))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(
        [r["test_loss"] for r in results["rows"]], [r["test_loss"] for r in ref["rows"]], rtol=1e-5
    )
