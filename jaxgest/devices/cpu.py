"""Process and compiler settings for jaxgest on CPU: speed only, never values. The one module for them.

Scoped where JAX allows it:

- ``jit(fn, ...)``: ``jax.jit`` with ``compiler_options()`` when the computation compiles for the
  CPU backend (nothing on GPU/TPU). The options:
  - ``xla_disable_hlo_passes=cse_barrier_expander``: XLA:CPU normally strips
    ``lax.optimization_barrier`` before fusion and re-computes the whole residual stream (and,
    backwards, its gradient chain) inside every consumer fusion. With the pass disabled, the
    barriers that ``jaxgest.models.res_tcn`` puts on unit outputs, conv inputs and dropout masks
    survive and each of those tensors is computed once. Only the order and number of
    evaluations changes, not the arithmetic.
  - ``xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED`` (jaxlib >= 0.10, where it was
    measured; older ones may not know it): the memory-optimised order keeps fewer temporaries alive
    and measured faster for all three models (benchmarks/README.md).
  The training loop, evaluation, the sweep, early detection, streaming and the benchmarks jit
  through it, so the barriers pay off without any process-wide setting.

Process-wide, because they can only be (``configure()``, before JAX starts its backend):

- ``host_devices=N``: split the CPU into N XLA devices (``--xla_force_host_platform_device_count``
  in ``XLA_FLAGS``) for data-parallel training over a Mesh; the user's own value wins.
  ``devices_per_core(batch)`` is the default the CLIs use for models that declare
  ``DEVICE_PER_CORE`` (none since the LSTM's per-core default was found to abort beside other work).
  Such a program all-reduces its gradients across the devices, and XLA:CPU runs each device's
  part of it on one shared pool of threads, where a part waiting at the all-reduce holds its
  thread. A host that dispatches steps far ahead of the devices (JAX's asynchronous dispatch)
  leaves that pool holding launches that wait for later steps while the other device's part of
  the current step waits for a thread: on a loaded machine XLA then aborts the process after
  40 s ("Termination timeout for 'all reduce' ..."), within a few hundred steps of a tiny LSTM.
  ``InFlight`` bounds what a loop has dispatched and not finished to two steps (the next batch
  is still built while the device computes), which the training loop does for every layout.
- the unrolled Threefry lowering on CPU (the one GPU and TPU use; registered for the CPU
  platform only): JAX lowers Threefry on CPU as a rolled loop, about 6x slower for dropout
  masks; the bits are identical.
- no process-wide malloc setting beyond the huge pages below: keeping freed memory in the process (glibc's
  ``mallopt``: one arena, no ``mmap``-ed blocks, no trimming; sessions 10-11) spared one thread the page faults
  of XLA's per-step temporary block, but with two threads the heap fragmented and grew every step (ST-GCN++ at
  batch 16 on 2 cores: 22.4 GB resident after 20 steps against 6.1 GB) and every model trained slower
  (docs/PERFORMANCE.md, "Malloc").
- ``synchronous_dispatch()``: run CPU computations on the calling thread (the live recogniser:
  the thread handoff, not the arithmetic, decides its latency tail on a busy machine).

Before Python starts, because glibc reads it only then (``reexec_with_hugepages()``, called by the
training CLIs' ``python -m`` and console-script entry points, never by ``main(argv)``):

- ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1``: glibc backs its large (mmap-ed) blocks with
  transparent huge pages. XLA:CPU allocates a step's temporaries afresh every step, and glibc
  hands such blocks back to the kernel when they are freed, so every step faults them in again,
  4 KB at a time: about 1.1 million page faults per ST-GCN++ step at the NTU shape (batch 16),
  about 3,000 with huge pages, and 19-30% less CPU time per step (benchmarks/README.md). Where
  the variable's name is not in ``GLIBC_TUNABLES`` yet, on Linux with glibc >= 2.35 and
  transparent huge pages not ``never``, the entry point restarts the same command (``os.execve``:
  same PID, same arguments) with it added. ``GLIBC_TUNABLES=glibc.malloc.hugetlb=0`` keeps
  4 KB pages; ``JAXGEST_CPU_DEFAULTS=0`` leaves the environment alone as well.

``JAXGEST_CPU_DEFAULTS=0`` in the environment, or ``configure(enable=False)``, turns the
compiler options and the Threefry lowering off (a benchmark's baseline).
"""

from __future__ import annotations

import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jaxgest.errors import UserError

COMPILER_DEFAULTS: dict[str, str] = {"xla_disable_hlo_passes": "cse_barrier_expander"}
SCHEDULER_DEFAULT: dict[str, str] = {"xla_cpu_scheduler_type": "CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"}
SCHEDULER_MIN_JAXLIB = (0, 10)
ENV_SWITCH = "JAXGEST_CPU_DEFAULTS"
HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"
HUGETLB_TUNABLE = "glibc.malloc.hugetlb"
HUGETLB_MIN_GLIBC = (2, 35)  # the first glibc with the tunable
REEXEC_MARK = "JAXGEST_REEXECUTED"
THP_SETTING = "/sys/kernel/mm/transparent_hugepage/enabled"

_state = {"enabled": True}


def enabled() -> bool:
    """Whether the CPU defaults are on (not switched off by ``configure(enable=False)`` or the environment)."""
    return _state["enabled"] and os.environ.get(ENV_SWITCH, "1") != "0"


def _jaxlib_version() -> tuple[int, ...]:
    try:
        import jaxlib

        return tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except (ImportError, ValueError):
        return (0, 0)


def default_compiler_options() -> dict[str, str]:
    """The CPU compiler options for the installed jaxlib."""
    return {**COMPILER_DEFAULTS, **(SCHEDULER_DEFAULT if _jaxlib_version() >= SCHEDULER_MIN_JAXLIB else {})}


def compiler_options(backend: str | None = None) -> dict[str, str]:
    """The options ``jit`` adds: the defaults on the CPU backend while enabled, else none."""
    if not enabled():
        return {}
    if backend is None:
        import jax

        backend = jax.default_backend()
    return default_compiler_options() if backend == "cpu" else {}


def jit(fn: Callable, **kwargs: Any) -> Callable:
    """``jax.jit(fn, **kwargs)`` with this module's compiler options on CPU."""
    import jax

    options = compiler_options()
    return jax.jit(fn, **kwargs, compiler_options=options) if options else jax.jit(fn, **kwargs)


def backend_initialized() -> bool:
    """Whether JAX has started its backends (after which XLA_FLAGS and dispatch settings no longer apply)."""
    try:
        from jax._src import xla_bridge  # no public API says whether the backends have started

        return bool(xla_bridge.backends_are_initialized())
    except (ImportError, AttributeError):  # private API moved: assume not started yet
        return False


def use_unrolled_threefry(enable: bool = True) -> bool:
    """Lower Threefry on CPU unrolled (True) or as JAX's rolled loop (False); False if JAX's internals moved."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as tf

        rule = tf._threefry2x32_lowering_rule if enable else tf._threefry2x32_cpu_lowering_rule
        mlir.register_lowering(tf.threefry2x32_p, rule, platform="cpu")
        return True
    except (ImportError, AttributeError) as e:
        warnings.warn(
            f"jaxgest.devices.cpu: cannot switch the Threefry lowering ({e}); dropout stays slower on CPU", stacklevel=2
        )
        return False


def merged_xla_flags(user_flags: str, flags: tuple[str, ...]) -> str:
    """``user_flags`` plus each of ``flags`` whose flag name the user did not set."""
    name = lambda f: f.split("=", 1)[0]  # noqa: E731
    given = {name(f) for f in user_flags.split()}
    return " ".join([user_flags.strip(), *[f for f in flags if name(f) not in given]]).strip()


def _set_xla_flags(flags: tuple[str, ...]) -> None:
    before = os.environ.get("XLA_FLAGS", "")
    merged = merged_xla_flags(before, flags)
    if merged != before.strip():
        if backend_initialized():
            warnings.warn(
                f"jaxgest.devices.cpu.configure() ran after JAX started its backend; "
                f"XLA_FLAGS {list(flags)} not applied",
                stacklevel=2,
            )
        else:
            os.environ["XLA_FLAGS"] = merged


def devices_per_core(batch_size: int, cores: int | None = None) -> int:
    """One XLA device per core where the batch divides over them, else 1 (never more devices than cores)."""
    cores = cores or len(os.sched_getaffinity(0))
    return cores if cores > 1 and batch_size % cores == 0 else 1


class InFlight:
    """At most ``depth`` dispatched steps unfinished: ``admit(x)`` after dispatching a step waits for the
    step ``depth - 1`` before it (``x``: any array that step computes). See the module docstring on host devices."""

    def __init__(self, depth: int = 2):
        if depth < 1:
            raise ValueError(f"depth must be >= 1, got {depth}")
        self._depth, self._pending = depth, []

    def admit(self, x: Any) -> None:
        import jax

        self._pending.append(x)
        if len(self._pending) >= self._depth:
            jax.block_until_ready(self._pending.pop(0))


def configure(enable: bool = True, host_devices: int = 1) -> dict[str, object]:
    """Apply the process-wide CPU settings (see module docstring); returns what is in force, for benchmark records.

    ``host_devices > 1`` splits the CPU into that many XLA devices, with or without the defaults.
    ``enable=False`` (a benchmark's baseline) or ``JAXGEST_CPU_DEFAULTS=0`` applies no defaults,
    ``jit`` included, and says so.
    """
    if host_devices < 1:
        raise UserError(f"host_devices must be >= 1, got {host_devices}")
    if host_devices > 1:
        _set_xla_flags((f"{HOST_DEVICES_FLAG}={host_devices}",))
    _state["enabled"] = enable
    record = {
        "cpu_defaults": enabled(),
        "compiler_options": default_compiler_options() if enabled() else {},
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
    }
    if not enabled():
        return record
    return record | {"unrolled_threefry": use_unrolled_threefry(True)}


def synchronous_dispatch() -> bool:
    """Run CPU computations on the calling thread; True if it took effect (only before JAX starts its backend)."""
    import jax

    started = backend_initialized()
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    return not started


def _glibc_version() -> tuple[int, ...]:
    """(major, minor) of the C library when it is glibc, else ()."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()  # "glibc 2.36"
        return tuple(int(p) for p in version.split(".")[:2]) if name == "glibc" else ()
    except (AttributeError, ValueError, OSError):  # not glibc (musl, macOS, Windows)
        return ()


def _transparent_hugepages() -> bool:
    """Whether the kernel gives transparent huge pages to a process that asks (mode ``always`` or ``madvise``)."""
    try:
        return "[never]" not in Path(THP_SETTING).read_text()
    except OSError:
        return False


def hugepage_environ(
    environ: dict[str, str],
    *,
    platform: str | None = None,
    glibc: tuple[int, ...] | None = None,
    thp: bool | None = None,
) -> dict[str, str] | None:
    """``environ`` with ``glibc.malloc.hugetlb=1`` added to ``GLIBC_TUNABLES``, or None where it does not apply.

    None: the tunable is named already (the user's value wins, ``=0`` included), the CPU defaults are
    off (``JAXGEST_CPU_DEFAULTS=0``), not Linux, not glibc >= 2.35, or transparent huge pages are ``never``.
    """
    tunables = environ.get("GLIBC_TUNABLES", "")
    if HUGETLB_TUNABLE in (t.split("=", 1)[0] for t in tunables.split(":")) or environ.get(ENV_SWITCH, "1") == "0":
        return None
    if (platform or sys.platform) != "linux" or (glibc if glibc is not None else _glibc_version()) < HUGETLB_MIN_GLIBC:
        return None
    if not (thp if thp is not None else _transparent_hugepages()):
        return None
    return {**environ, "GLIBC_TUNABLES": ":".join(filter(None, [tunables, f"{HUGETLB_TUNABLE}=1"]))}


def reexec_with_hugepages() -> None:
    """Restart this program with ``hugepage_environ`` (same PID, arguments, open files) where it applies.

    For a program's entry point only, before it has done anything: the process image is replaced.
    """
    env = hugepage_environ(dict(os.environ))
    argv = getattr(sys, "orig_argv", None)
    if env is None or not argv or not sys.executable or os.environ.get(REEXEC_MARK):
        return  # REEXEC_MARK: restarted once already (a C library that drops the variable cannot loop)
    env[REEXEC_MARK] = "1"
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, argv, env)
