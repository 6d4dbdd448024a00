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


def test_available_bytes_reads_meminfo(tmp_path):
    info = tmp_path / "meminfo"
    info.write_text("MemTotal:       24683712 kB\nMemFree:        14183524 kB\nMemAvailable:   17534532 kB\n")
    assert memory.available_bytes(str(info)) == 17534532 * 1024
    assert memory.available_bytes(str(tmp_path / "missing")) is None
    info.write_text("MemTotal: 1 kB\n")
    assert memory.available_bytes(str(info)) is None


@pytest.mark.filterwarnings("ignore:jaxgest.devices.cpu.configure")  # in-process CLI: JAX already started
def test_the_training_cli_refuses_a_step_that_does_not_fit_before_it_runs(tmp_path, tiny_dataset, monkeypatch):
    monkeypatch.setattr(memory, "available_bytes", lambda: 1000)
    run = tmp_path / "run"
    argv = ["--data", str(tiny_dataset), "--model", "lstm", "--stream", "x3d", "--hidden", "4", "--steps", "2"]
    with pytest.raises(SystemExit, match=r"^error: the train step at batch \d+ needs .* 0.0 GB is available"):
        train_cli.main([*argv, "--batch_size", "4", "--workdir", str(run), "--no_progress"])
    assert not list(run.glob("checkpoints/*"))  # refused before the first step: nothing to resume from
