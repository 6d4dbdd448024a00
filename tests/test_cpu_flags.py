"""jaxgest.devices.cpu: the CPU defaults keep the user's XLA_FLAGS, change no values, and really take effect."""

import json
import os
import subprocess
import sys

import jax
import numpy as np
import pytest

from jaxgest.devices import cpu


@pytest.fixture(autouse=True)
def _keep_the_switch():
    """A test that switches the defaults off (``configure(enable=False)``) must not leave them off for later tests."""
    saved = dict(cpu._state)
    yield
    cpu._state.clear()
    cpu._state.update(saved)


def test_merged_flags_keep_the_users_value():
    host = "--xla_force_host_platform_device_count=4"
    assert cpu.merged_xla_flags("", (host,)) == host
    assert (
        cpu.merged_xla_flags("--xla_cpu_enable_fast_math=false", (host,)) == f"--xla_cpu_enable_fast_math=false {host}"
    )
    assert (
        cpu.merged_xla_flags("--xla_force_host_platform_device_count=2", (host,))
        == "--xla_force_host_platform_device_count=2"
    )


def test_scheduler_default_only_where_measured(monkeypatch):
    import jaxlib

    assert cpu.default_compiler_options().items() >= cpu.COMPILER_DEFAULTS.items()
    monkeypatch.setattr(jaxlib, "__version__", "0.9.2")
    assert cpu.default_compiler_options() == cpu.COMPILER_DEFAULTS  # an older jaxlib may not know the option
    monkeypatch.setattr(jaxlib, "__version__", "0.10.2")
    assert cpu.default_compiler_options() == {**cpu.COMPILER_DEFAULTS, **cpu.SCHEDULER_DEFAULT}


def test_compiler_options_only_on_the_cpu_backend_and_only_while_enabled(monkeypatch):
    assert cpu.compiler_options("cpu") == cpu.default_compiler_options()
    assert cpu.compiler_options("gpu") == {} and cpu.compiler_options("tpu") == {}
    monkeypatch.setenv(cpu.ENV_SWITCH, "0")
    assert cpu.compiler_options("cpu") == {}


def test_switch_off_changes_no_process_setting(monkeypatch):
    monkeypatch.setenv(cpu.ENV_SWITCH, "0")
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    monkeypatch.setenv("GLIBC_TUNABLES", "glibc.malloc.hugetlb=0")
    off = {
        "cpu_defaults": False,
        "compiler_options": {},
        "xla_flags": "--xla_cpu_enable_fast_math=false",
        "glibc_tunables": "glibc.malloc.hugetlb=0",
    }
    assert cpu.configure() == off
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"
    monkeypatch.delenv(cpu.ENV_SWITCH)
    try:
        assert cpu.configure(enable=False) == off  # a benchmark's baseline: nothing applied, jit adds no options
        assert cpu.compiler_options("cpu") == {}
    finally:
        cpu.configure(enable=True)
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false"  # the compiler options never go to XLA_FLAGS


def test_devices_per_core_only_where_the_batch_divides():
    assert cpu.devices_per_core(64, cores=2) == 2
    assert cpu.devices_per_core(63, cores=2) == 1
    assert cpu.devices_per_core(64, cores=1) == 1


def test_unrolled_threefry_gives_the_same_bits():
    key = jax.random.key(7)
    draw = lambda k: (jax.random.bits(k, (3, 1001)), jax.random.bernoulli(k, 0.7, (5, 17)), jax.random.normal(k, (9,)))
    try:
        assert cpu.use_unrolled_threefry(False)
        rolled = jax.jit(lambda k: draw(k))(key)  # a fresh function is lowered with the rule in force now
        assert cpu.use_unrolled_threefry(True)
        unrolled = jax.jit(lambda k: draw(k))(key)
    finally:
        cpu.use_unrolled_threefry(False)
    for a, b in zip(rolled, unrolled):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


_STEP_SCRIPT = r"""
import json, sys
from jaxgest.devices import cpu
info = cpu.configure()
import jax, jax.numpy as jnp, numpy as np
from jaxgest.training import steps
from jaxgest.models import res_tcn
task = res_tcn.task(res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2))), "x3d")
rng = np.random.default_rng(0)
mask = (np.arange(16)[None] < rng.integers(5, 17, 4)[:, None]).astype(np.float32)
batch = {"x3d": rng.standard_normal((4, 16, 12)).astype(np.float32), "mask": mask,
         "label": rng.integers(0, 3, 4).astype(np.int32), "weight": np.ones(4, np.float32),
         "index": np.arange(4, dtype=np.int32)}
cfg = steps.TrainConfig(batch_size=4, frames=16)
tx = steps.make_optimizer(cfg)
state = steps.create_state(task, steps.init_variables(task, batch, 0), cfg, tx)
step = cpu.jit(steps.make_train_step(task, tx))
hlo = step.lower(state, batch, task.weights).compile().as_text()
losses = []
for _ in range(3):
    state, m = step(state, batch, task.weights)
    losses.append(float(m["loss"]))
kernel = np.asarray(state.params["unit1"]["conv"]["kernel"]).ravel()[:8].tolist()
print(json.dumps({"info": info, "barriers": hlo.count("opt-barrier"), "losses": losses, "kernel": kernel}))
"""


def _run_step(defaults: str) -> dict:
    env = {**os.environ, cpu.ENV_SWITCH: defaults}
    out = subprocess.run([sys.executable, "-c", _STEP_SCRIPT], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_defaults_keep_barriers_and_training_values():
    fast, plain = _run_step("1"), _run_step("0")
    assert (
        fast["info"]["cpu_defaults"]
        and fast["info"]["compiler_options"]["xla_disable_hlo_passes"] == "cse_barrier_expander"
    )
    assert "cse_barrier_expander" not in fast["info"]["xla_flags"]  # scoped to the jit, not the process
    assert fast["barriers"] > 0, "optimization barriers were stripped: the CPU defaults did not take effect"
    assert plain["barriers"] == 0
    np.testing.assert_allclose(fast["losses"], plain["losses"], rtol=1e-5)
    np.testing.assert_allclose(fast["kernel"], plain["kernel"], rtol=1e-5, atol=1e-7)


def test_host_devices_flag_is_added_once_and_the_users_value_wins(monkeypatch):
    monkeypatch.setattr(cpu, "backend_initialized", lambda: False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_enable_fast_math=false")
    cpu.configure(enable=False, host_devices=4)
    assert os.environ["XLA_FLAGS"] == "--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=4"
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2")
    cpu.configure(enable=False, host_devices=4)
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"
    with pytest.raises(ValueError, match="host_devices"):
        cpu.configure(host_devices=0)


def test_hugepage_environ_adds_the_tunable_only_where_it_applies():
    linux = {"platform": "linux", "glibc": (2, 36), "thp": True}
    assert cpu.hugepage_environ({"A": "1"}, **linux) == {"A": "1", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    assert cpu.hugepage_environ({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}, **linux)["GLIBC_TUNABLES"] == (
        "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    )  # the user's other tunables kept
    for users in ("glibc.malloc.hugetlb=0", "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=2"):
        assert cpu.hugepage_environ({"GLIBC_TUNABLES": users}, **linux) is None  # the user's value wins
    assert cpu.hugepage_environ({cpu.ENV_SWITCH: "0"}, **linux) is None
    assert cpu.hugepage_environ({}, **{**linux, "platform": "darwin"}) is None
    assert cpu.hugepage_environ({}, **{**linux, "glibc": (2, 34)}) is None  # before the tunable existed
    assert cpu.hugepage_environ({}, **{**linux, "glibc": ()}) is None  # musl
    assert cpu.hugepage_environ({}, **{**linux, "thp": False}) is None  # transparent huge pages "never"


_ENTRY_PROBE = """
import json, os, sys
from experiments import cli
print("start", os.getpid(), flush=True)
cli.entry(lambda: print(json.dumps({"pid": os.getpid(), "tunables": os.environ.get("GLIBC_TUNABLES"),
                                     "args": sys.argv[1:]})))
"""


def _run_entry_probe(tmp_path, args=("--flag", "a b"), **extra_env):
    script = tmp_path / "probe.py"
    script.write_text(_ENTRY_PROBE)
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", cpu.REEXEC_MARK)} | extra_env
    out = subprocess.run(
        [sys.executable, str(script), *args],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=os.path.dirname(os.path.dirname(__file__)),
    ).stdout.splitlines()
    return [line for line in out if line.startswith("start")], json.loads(out[-1])


def test_cli_entry_restarts_once_with_huge_pages(tmp_path):
    if cpu.hugepage_environ({}) is None:
        pytest.skip("huge-page malloc does not apply here (not Linux + glibc >= 2.35 with transparent huge pages)")
    starts, result = _run_entry_probe(tmp_path)
    assert len(starts) == 2 and len(set(starts)) == 1  # restarted once, the same process (execve keeps the PID)
    assert result["tunables"] == "glibc.malloc.hugetlb=1" and result["args"] == ["--flag", "a b"]
    starts, result = _run_entry_probe(tmp_path, GLIBC_TUNABLES="glibc.malloc.hugetlb=0")
    assert len(starts) == 1 and result["tunables"] == "glibc.malloc.hugetlb=0"  # the user's choice: no restart
    starts, result = _run_entry_probe(tmp_path, **{cpu.REEXEC_MARK: "1"})
    assert len(starts) == 1 and result["tunables"] is None  # restarted once already: never a loop
    starts, result = _run_entry_probe(tmp_path, args=("--help",))
    assert len(starts) == 1 and result["tunables"] is None  # --help computes nothing: not started twice
