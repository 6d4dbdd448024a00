"""CPU speed defaults for jaxgest programs: two XLA/JAX settings that change speed, never values.

``configure()`` must run before JAX initialises its backend (the first array or device
query); the CLIs and benchmarks call it first thing. It applies:

- ``--xla_disable_hlo_passes=cse_barrier_expander`` in ``XLA_FLAGS``. XLA:CPU normally strips
  ``lax.optimization_barrier`` before fusion, so it re-computes the whole residual stream
  (and, backwards, its gradient chain) inside every consumer fusion, including a transposed
  copy per weight-gradient convolution. With the pass disabled the barriers that
  ``jaxgest.models.res_tcn`` puts on unit outputs, conv inputs and dropout masks survive,
  and each of those tensors is computed once. Only the order and number of evaluations
  changes, not the arithmetic. Skipped when ``XLA_FLAGS`` already names
  ``--xla_disable_hlo_passes`` (the user's value wins).
- ``--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED`` (jaxlib >= 0.10, where it
  was measured; XLA aborts on a flag it does not know, so older jaxlibs do not get it). XLA:CPU's
  default concurrency-optimised scheduler keeps more temporaries alive; the memory-optimised
  order measured faster on the 2-core VM: LSTM step 1,219 -> 1,414 samples/s, Res-TCN
  104 -> 111, hallucination 36.4 -> 38.0 (batch 64, quiet machine).
- The unrolled Threefry lowering on CPU (the one GPU and TPU use): JAX lowers Threefry on CPU
  as a rolled 5-iteration loop, about 6x slower for dropout masks; the bits are identical.

``JAXGEST_CPU_DEFAULTS=0`` in the environment turns all of them off.

Not applied, measured: ``GLIBC_TUNABLES=glibc.malloc.hugetlb=1`` (set before Python starts;
glibc reads tunables only then) backs XLA's per-step buffers with transparent huge pages: page
faults per Res-TCN step at batch 64 fall from ~30,500 to ~700. On one core with another job on
the other core it made the step 12-19% faster (3 interleaved pairs; torch +3-4%); on the quiet
2-core VM it changed nothing (3 pairs: 114.0 vs 114.5 samples/s). Worth setting for pinned
single-core jobs on a shared machine; benchmarks record the value as ``glibc_tunables``.
"""

from __future__ import annotations

import os
import warnings

XLA_DEFAULTS: tuple[str, ...] = ("--xla_disable_hlo_passes=cse_barrier_expander",)
ENV_SWITCH = "JAXGEST_CPU_DEFAULTS"
SCHEDULER_DEFAULT = "--xla_cpu_scheduler_type=CPU_SCHEDULER_TYPE_MEMORY_OPTIMIZED"
SCHEDULER_MIN_JAXLIB = (0, 10)


def default_flags() -> tuple[str, ...]:
    """The XLA_FLAGS defaults for the installed jaxlib."""
    try:
        import jaxlib

        version = tuple(int(p) for p in jaxlib.__version__.split(".")[:2])
    except (ImportError, ValueError):
        version = (0, 0)
    return XLA_DEFAULTS + ((SCHEDULER_DEFAULT,) if version >= SCHEDULER_MIN_JAXLIB else ())


def _flag_name(flag: str) -> str:
    return flag.split("=", 1)[0]


def merged_xla_flags(user_flags: str, defaults: tuple[str, ...] = XLA_DEFAULTS) -> str:
    """``user_flags`` plus each default whose flag name the user did not set."""
    given = {_flag_name(f) for f in user_flags.split()}
    extra = [f for f in defaults if _flag_name(f) not in given]
    return " ".join([user_flags.strip(), *extra]).strip()


def backend_initialized() -> bool:
    """Whether JAX has started its backends (after which XLA_FLAGS and dispatch settings no longer apply)."""
    try:
        from jax._src import xla_bridge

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
        warnings.warn(f"jaxgest.cpu: cannot switch the Threefry lowering ({e}); dropout stays slower on CPU")
        return False


HOST_DEVICES_FLAG = "--xla_force_host_platform_device_count"


def _set_xla_flags(flags: tuple[str, ...]) -> None:
    before = os.environ.get("XLA_FLAGS", "")
    merged = merged_xla_flags(before, flags)
    if merged != before.strip():
        if backend_initialized():
            warnings.warn(f"jaxgest.cpu.configure() ran after JAX started its backend; XLA_FLAGS {list(flags)} not applied")
        else:
            os.environ["XLA_FLAGS"] = merged


def configure(enable: bool = True, host_devices: int = 1) -> dict[str, object]:
    """Apply the CPU defaults (see module docstring); returns what was applied, for benchmark records.

    ``host_devices > 1`` also splits the CPU into that many XLA devices (``HOST_DEVICES_FLAG``) for
    data-parallel training over a Mesh, with or without the defaults; the user's XLA_FLAGS value wins.
    ``enable=False`` (a benchmark's baseline) or ``JAXGEST_CPU_DEFAULTS=0`` applies no defaults and says so.
    """
    if host_devices < 1:
        raise ValueError(f"host_devices must be >= 1, got {host_devices}")
    if host_devices > 1:
        _set_xla_flags((f"{HOST_DEVICES_FLAG}={host_devices}",))
    record = lambda on: {  # noqa: E731
        "cpu_defaults": on, "xla_flags": os.environ.get("XLA_FLAGS", ""), "glibc_tunables": os.environ.get("GLIBC_TUNABLES", ""),
    }
    if not enable or os.environ.get(ENV_SWITCH, "1") == "0":
        return record(False)
    _set_xla_flags(default_flags())
    return record(True) | {"unrolled_threefry": use_unrolled_threefry(True)}
