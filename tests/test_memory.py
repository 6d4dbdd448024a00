"""A train step too large for the host's memory is refused before it runs, with the numbers (on CPU the kernel
would kill the process without a word)."""

import warnings

import jax
import jax.numpy as jnp
import pytest

from experiments import train as train_cli
from jaxgest.devices import memory


def _step():
    return jax.jit(lambda x: jnp.tanh(x @ x.T))  # a new (256, 256) output


def test_check_fits_refuses_warns_or_passes_by_the_available_memory():
    x = jnp.ones((256, 128))
    need = memory.new_bytes(_step().lower(x).compile())
    assert need and need >= 256 * 256 * 4
    with pytest.raises(memory.StepTooLarge, match=r"at batch 64 needs .* GB of memory .* a batch of about 16 would"):
        memory.check_fits(_step(), x, batch_size=64, available=need // 4)
    with pytest.warns(UserWarning, match="of memory available"):
        assert memory.check_fits(_step(), x, available=int(need / 0.9)) == need
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert memory.check_fits(_step(), x, available=100 * need) == need


def test_available_bytes_reads_meminfo_and_a_containers_limit(tmp_path, monkeypatch):
    monkeypatch.setattr(memory, "cgroup_room", lambda: None)
    info = tmp_path / "meminfo"
    info.write_text("MemTotal:       24683712 kB\nMemFree:        14183524 kB\nMemAvailable:   17534532 kB\n")
    assert memory.available_bytes(str(info)) == 17534532 * 1024
    assert memory.available_bytes(str(tmp_path / "missing")) is None
    info.write_text("MemTotal: 1 kB\n")
    assert memory.available_bytes(str(info)) is None
    monkeypatch.setattr(memory, "cgroup_room", lambda: 5 << 30)
    info.write_text("MemAvailable:   17534532 kB\n")
    assert memory.available_bytes(str(info)) == 5 << 30  # the container leaves less than the machine


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_cgroup_room_is_the_limit_less_the_usage(tmp_path, version):
    proc = tmp_path / "cgroup"
    if version == "v2":
        proc.write_text("0::/job\n")
        files = {"job/memory.max": "8000000000", "job/memory.current": "3000000000"}
        unlimited = {"job/memory.max": "max"}
    else:
        proc.write_text("5:cpu:/\n4:memory:/job\n")
        files = {"memory/job/memory.limit_in_bytes": "8000000000", "memory/job/memory.usage_in_bytes": "3000000000"}
        unlimited = {"memory/job/memory.limit_in_bytes": "9223372036854771712"}
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text + "\n")
    assert memory.cgroup_room(str(proc), str(tmp_path)) == 5_000_000_000
    for name, text in unlimited.items():
        (tmp_path / name).write_text(text + "\n")
    assert memory.cgroup_room(str(proc), str(tmp_path)) is None
    assert memory.cgroup_room(str(tmp_path / "missing"), str(tmp_path)) is None


@pytest.mark.filterwarnings("ignore:jaxgest.devices.cpu.configure")  # in-process CLI: JAX already started
def test_the_training_cli_refuses_a_step_that_does_not_fit_before_it_runs(tmp_path, tiny_dataset, monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: 1000)
    run = tmp_path / "run"
    argv = ["--data", str(tiny_dataset), "--model", "lstm", "--stream", "x3d", "--hidden", "4", "--steps", "2"]
    with pytest.raises(SystemExit, match=r"^error: the train step at batch \d+ needs .* 0.0 GB is available"):
        train_cli.main([*argv, "--batch_size", "4", "--workdir", str(run), "--no_progress"])
    assert not list(run.glob("checkpoints/*"))  # refused before the first step: nothing to resume from
