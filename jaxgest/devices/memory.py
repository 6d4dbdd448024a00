"""Whether a compiled step fits the host's memory, asked before it runs.

On the CPU backend a step whose buffers do not fit is not refused by XLA: the kernel's out-of-memory killer ends
the process (SIGKILL, no message, exit -9). ``check_fits`` compiles the step (the compiled program is cached:
the jitted call that follows reuses it), reads XLA's buffer sizes from ``memory_analysis()`` and refuses, with
the numbers, a step whose new buffers (temporaries and unaliased outputs) exceed the memory available: the
kernel's ``MemAvailable``, or a container's memory cgroup limit where that leaves less. GPU and TPU backends
report their own out-of-memory errors and are not checked.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from jaxgest.errors import UserError

MEMINFO = "/proc/meminfo"
CGROUP_ROOT = "/sys/fs/cgroup"
WARN_FRACTION = 0.8  # a step that needs more than this share of the available memory: a warning


class StepTooLarge(UserError):
    """A step that does not fit the host's memory (a user error: one line at the CLI)."""


def _meminfo_available(meminfo: str) -> int | None:
    try:
        with open(meminfo) as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _read_int(path: Path) -> int | None:
    try:
        text = path.read_text().strip()
    except OSError:
        return None
    return int(text) if text.isdigit() else None  # cgroup v2's "max": no limit


def cgroup_room(proc_cgroup: str = "/proc/self/cgroup", root: str = CGROUP_ROOT) -> int | None:
    """The bytes this process's memory cgroup still allows (limit - usage; v2 or v1), None without a limit."""
    try:
        lines = Path(proc_cgroup).read_text().splitlines()
    except OSError:
        return None
    for line in lines:
        _, controllers, path = (line.split(":", 2) + ["", ""])[:3]
        if controllers == "":  # v2: one unified hierarchy
            base = Path(root, path.lstrip("/"))
            limit, usage = base / "memory.max", base / "memory.current"
        elif "memory" in controllers.split(","):  # v1
            base = Path(root, "memory", path.lstrip("/"))
            limit, usage = base / "memory.limit_in_bytes", base / "memory.usage_in_bytes"
        else:
            continue
        cap, used = _read_int(limit), _read_int(usage)
        if cap is not None and used is not None and cap < 1 << 60:  # v1 writes a huge number for "no limit"
            return max(0, cap - used)
    return None


def available_bytes(meminfo: str = MEMINFO) -> int | None:
    """The memory available to this process without swapping: the kernel's ``MemAvailable`` (Linux), or less
    where the process's memory cgroup (a container's limit) leaves less; None where neither is known."""
    known = [n for n in (_meminfo_available(meminfo), cgroup_room()) if n is not None]
    return min(known) if known else None


def new_bytes(compiled: Any) -> int | None:
    """The bytes a compiled program allocates when it runs: temporaries and the outputs not aliased to (donated)
    inputs; None where the backend gives no memory analysis."""
    try:
        m = compiled.memory_analysis()
    except (AttributeError, NotImplementedError, RuntimeError):
        return None
    if m is None:
        return None
    return int(m.temp_size_in_bytes + m.output_size_in_bytes - m.alias_size_in_bytes)


def _gb(n: float) -> str:
    return f"{n / 1e9:.1f} GB"


def check_fits(fn: Callable, *args: Any, batch_size: int | None = None, available: int | None = None) -> int | None:
    """Compile the jitted ``fn`` for ``args`` and refuse it (``StepTooLarge``) where its new buffers exceed the
    available memory; warn above ``WARN_FRACTION`` of it. Returns the bytes it needs (None: not known, not CPU).

    ``batch_size`` names the batch in the message, with the largest batch that would fit if the buffers scale
    with it; ``available``: the bytes to measure against (default: ``available_bytes()``).
    """
    import jax

    if jax.default_backend() != "cpu":
        return None
    need = new_bytes(fn.lower(*args).compile())
    have = available if available is not None else available_bytes()
    if need is None or have is None:
        return need
    what = f"the train step at batch {batch_size}" if batch_size else "the train step"
    if need > have:
        hint = "free memory"
        if batch_size and batch_size > 1:
            fit = max(1, math.floor(batch_size * have / need))
            hint = f"a batch of about {fit} would fit (--batch_size), or {hint}"
        raise StepTooLarge(
            f"{what} needs {_gb(need)} of memory (XLA's temporaries and outputs), {_gb(have)} is available: {hint}"
        )
    if need > WARN_FRACTION * have:
        warnings.warn(
            f"{what} needs {_gb(need)} of the {_gb(have)} of memory available: other processes may push it out "
            f"of memory",
            stacklevel=2,
        )
    return need
