"""The process group: one run across several processes (one host or many) on JAX's distributed runtime.

``initialize`` calls ``jax.distributed.initialize`` (gloo collectives on CPU, NCCL on GPU) when a
process group is asked for, and does nothing otherwise, so a single-process run is unchanged::

    flag               environment                 meaning
    --coordinator      JAX_COORDINATOR_ADDRESS     host:port of process 0's coordinator service (read by JAX too)
    --num_processes    JAX_NUM_PROCESSES           processes in the group
    --process_id       JAX_PROCESS_ID              this process's index, 0 .. N-1
    --distributed      JAXGEST_DISTRIBUTED         auto (default) | on | off
    --distributed_timeout  JAXGEST_DISTRIBUTED_TIMEOUT  seconds to wait for every process to join

``auto`` starts a group when any of the three is given, or when SLURM or Open MPI runs more than
one task (JAX's own cluster detection then fills in what is not given); ``on`` always calls
``jax.distributed.initialize`` (its auto-detection covers Kubernetes and the other environments
it knows); ``off`` never. ``experiments.launch`` sets the three variables for N local processes.

Once a group is up, ``jax.devices()`` holds every process's devices: the training loop
(``jaxgest.training.loop.fit``) shards each global batch over a mesh of all of them, each process
building only its rows (``jaxgest.devices.mesh.process_rows``), and only process 0 writes files.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import socket
import sys
import time
from collections.abc import Mapping
from typing import Any

from jaxgest import argtypes
from jaxgest.errors import UserError

ENV_COORDINATOR = "JAX_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "JAX_NUM_PROCESSES"
ENV_PROCESS_ID = "JAX_PROCESS_ID"
ENV_MODE = "JAXGEST_DISTRIBUTED"
ENV_TIMEOUT = "JAXGEST_DISTRIBUTED_TIMEOUT"
MODES = ("auto", "on", "off")
DEFAULT_TIMEOUT_S = 120
DEFAULT_HEARTBEAT_S = 100  # JAX's default: a process silent this long is declared dead and the group stops


class DistributedError(UserError):
    """A process group that cannot be formed: a bad setting, or a coordinator that does not answer."""


@dataclasses.dataclass(frozen=True)
class GroupConfig:
    """What ``initialize`` is asked for; None fields are left to JAX's cluster auto-detection."""

    mode: str = "auto"
    coordinator: str | None = None
    num_processes: int | None = None
    process_id: int | None = None
    timeout_s: int = DEFAULT_TIMEOUT_S
    heartbeat_s: int = DEFAULT_HEARTBEAT_S


def _env_int(env: Mapping[str, str], name: str) -> int | None:
    text = env.get(name, "").strip()
    if not text:
        return None
    try:
        return int(text)
    except ValueError:
        raise DistributedError(f"environment variable {name}={text!r} is not an integer") from None


def config_from_env(env: Mapping[str, str] | None = None) -> GroupConfig:
    """The group asked for by the environment (the variables of the module docstring)."""
    env = os.environ if env is None else env
    mode = env.get(ENV_MODE, "auto").strip() or "auto"
    if mode not in MODES:
        raise DistributedError(f"environment variable {ENV_MODE}={mode!r}: expected one of {', '.join(MODES)}")
    timeout = _env_int(env, ENV_TIMEOUT)
    return GroupConfig(
        mode,
        env.get(ENV_COORDINATOR) or None,
        _env_int(env, ENV_NUM_PROCESSES),
        _env_int(env, ENV_PROCESS_ID),
        DEFAULT_TIMEOUT_S if timeout is None else timeout,
    )


def _cluster_tasks(env: Mapping[str, str]) -> int:
    """Tasks of a SLURM step or an Open MPI job this process is one of (1 outside them)."""
    if all(k in env for k in ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID")):
        return _env_int(env, "SLURM_NTASKS") or 1
    if "OMPI_MCA_orte_hnp_uri" in env and "OMPI_COMM_WORLD_SIZE" in env:
        return _env_int(env, "OMPI_COMM_WORLD_SIZE") or 1
    return 1


def wanted(cfg: GroupConfig, env: Mapping[str, str] | None = None) -> bool:
    """Whether ``cfg`` asks for a process group (``auto``: a setting given, or a multi-task SLURM / Open MPI job)."""
    env = os.environ if env is None else env
    if cfg.mode != "auto":
        return cfg.mode == "on"
    given = (cfg.coordinator, cfg.num_processes, cfg.process_id)
    return any(v is not None for v in given) or _cluster_tasks(env) > 1


def _check(cfg: GroupConfig) -> None:
    if cfg.num_processes is not None and cfg.num_processes < 1:
        raise DistributedError(f"--num_processes must be >= 1, got {cfg.num_processes}")
    if cfg.process_id is not None and cfg.num_processes is not None and not 0 <= cfg.process_id < cfg.num_processes:
        raise DistributedError(
            f"--process_id {cfg.process_id} must lie in 0 .. {cfg.num_processes - 1} "
            f"(--num_processes {cfg.num_processes})"
        )
    if cfg.timeout_s < 1:
        raise DistributedError(f"--distributed_timeout (${ENV_TIMEOUT}) must be >= 1 second, got {cfg.timeout_s}")
    if cfg.coordinator is not None:
        host, sep, port = cfg.coordinator.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise DistributedError(f"--coordinator {cfg.coordinator!r}: expected HOST:PORT")


def _use_gloo() -> None:
    """CPU collectives across processes through gloo, unless the user chose an implementation (mpi)."""
    import jax

    if os.environ.get("JAX_CPU_COLLECTIVES_IMPLEMENTATION"):
        return
    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, ValueError):  # a JAX without the option (gloo was then its only choice)
        pass


def initialize(cfg: GroupConfig | None = None) -> bool:
    """Join the process group ``cfg`` asks for (default: the environment's); False when none is asked for.

    Must run before JAX starts its backends. A coordinator that does not answer within
    ``cfg.timeout_s`` is a ``DistributedError`` naming this process and the address.
    """
    import jax

    cfg = config_from_env() if cfg is None else cfg
    _check(cfg)
    if not wanted(cfg) or is_initialized():
        return is_initialized()
    _use_gloo()
    who = f"process {cfg.process_id if cfg.process_id is not None else '?'}"
    who += f" of {cfg.num_processes}" if cfg.num_processes is not None else ""
    where = cfg.coordinator or os.environ.get(ENV_COORDINATOR)
    if where and cfg.process_id is not None and cfg.process_id != 0:
        # jaxlib aborts the process (no Python exception) when it cannot register with the coordinator:
        # find out first, and say so in one line
        _wait_for_coordinator(where, cfg.timeout_s, who)
    try:
        jax.distributed.initialize(
            cfg.coordinator,
            cfg.num_processes,
            cfg.process_id,
            initialization_timeout=cfg.timeout_s,
            heartbeat_timeout_seconds=cfg.heartbeat_s,
        )
    except (ValueError, TypeError) as e:  # a setting JAX refuses, or nothing to auto-detect
        raise DistributedError(
            f"{who}: cannot start the process group: {e} (see --coordinator, --num_processes, --process_id)"
        ) from e
    print(
        f"process {jax.process_index()} of {jax.process_count()}: {jax.local_device_count()} local of "
        f"{jax.device_count()} devices, coordinator {where or 'auto-detected'}",
        file=sys.stderr,
    )
    return True


def _wait_for_coordinator(address: str, timeout_s: float, who: str) -> None:
    """Return once a TCP connection to ``address`` (HOST:PORT) opens; a DistributedError after ``timeout_s``."""
    host, _, port = address.rpartition(":")
    host = host.strip("[]")  # [::1]:1234
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        try:
            with socket.create_connection((host, int(port)), timeout=max(0.1, min(left, 2.0))):
                return
        except OSError as e:
            if time.monotonic() + 0.25 >= deadline:
                raise DistributedError(
                    f"{who} could not reach the coordinator at {address} within {timeout_s:g} s "
                    f"({e.strerror or e}); is process 0 running, and is the address reachable from "
                    "here? (--coordinator, --distributed_timeout)"
                ) from None
            time.sleep(0.25)


# --------------------------------------------------------------------------- CLI


def add_flags(p: argparse.ArgumentParser) -> None:
    """The process-group flags (docs/DISTRIBUTED.md); each defaults to its environment variable."""
    g = p.add_argument_group(
        "process group",
        "one run across several processes and hosts (docs/DISTRIBUTED.md); a single process needs none of these",
    )
    g.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help=f"address of process 0's coordinator service (default: ${ENV_COORDINATOR}, else auto-detected)",
    )
    g.add_argument(
        "--num_processes",
        type=argtypes.positive_int,
        default=None,
        metavar="N",
        help=f"processes in the group (default: ${ENV_NUM_PROCESSES}, else auto-detected)",
    )
    g.add_argument(
        "--process_id",
        type=argtypes.nonnegative_int,
        default=None,
        metavar="I",
        help=f"this process's index 0 .. N-1 (default: ${ENV_PROCESS_ID}, else auto-detected)",
    )
    g.add_argument(
        "--distributed",
        default=None,
        choices=MODES,
        help="auto: a group when one of the three is given or SLURM / Open MPI runs several tasks; on: always "
        f"ask JAX's cluster detection; off: a single process (default: ${ENV_MODE}, else auto)",
    )
    g.add_argument(
        "--distributed_timeout",
        type=argtypes.positive_int,
        default=None,
        metavar="S",
        help=f"seconds to wait for every process to join (default: ${ENV_TIMEOUT}, else {DEFAULT_TIMEOUT_S})",
    )


def config_from_args(args: argparse.Namespace, env: Mapping[str, str] | None = None) -> GroupConfig:
    """The flags of ``add_flags`` over the environment's settings."""
    base = config_from_env(env)
    pick = lambda flag, default: default if getattr(args, flag, None) is None else getattr(args, flag)  # noqa: E731
    return dataclasses.replace(
        base,
        mode=pick("distributed", base.mode),
        coordinator=pick("coordinator", base.coordinator),
        num_processes=pick("num_processes", base.num_processes),
        process_id=pick("process_id", base.process_id),
        timeout_s=pick("distributed_timeout", base.timeout_s),
    )


def initialize_from_args(args: argparse.Namespace) -> bool:
    """``initialize`` with the CLI's flags (call it before JAX starts its backends, after ``cpu.configure``)."""
    return initialize(config_from_args(args))


# --------------------------------------------------------------------------- the group, once formed


def is_initialized() -> bool:
    """Whether this process is in a process group (False before ``initialize`` and for a single process)."""
    import jax

    check = getattr(jax.distributed, "is_initialized", None)
    if check is not None:
        return bool(check())
    from jax._src import distributed as _d  # JAX before is_initialized()

    return _d.global_state.client is not None


def process_count() -> int:
    """Processes in the group (1 without one; never starts JAX's backends on its own for a single process)."""
    if not is_initialized():
        return 1
    import jax

    return jax.process_count()


def process_index() -> int:
    """This process's index in the group (0 without one)."""
    if not is_initialized():
        return 0
    import jax

    return jax.process_index()


def is_primary() -> bool:
    """Whether this process writes the run's files (process 0, or the only one)."""
    return process_index() == 0


def barrier(name: str) -> None:
    """Wait until every process of the group reaches ``barrier(name)`` (nothing for a single process)."""
    if process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def broadcast_flag(value: bool) -> bool:
    """Process 0's ``value`` on every process (``value`` itself for a single process)."""
    if process_count() == 1:
        return value
    import numpy as np
    from jax.experimental import multihost_utils

    return bool(np.asarray(multihost_utils.broadcast_one_to_all(np.int32(value))))


def preempted(step: int) -> bool:
    """Whether the group stops before ``step`` (call it at every step): once SIGTERM reaches any process, JAX's
    preemption service has all of them agree on one step, and this is True there on every process."""
    if process_count() == 1:
        return False
    from jax.experimental import multihost_utils

    return bool(multihost_utils.reached_preemption_sync_point(step))


def describe() -> dict[str, Any]:
    """{"processes": N} for a record (empty for a single process)."""
    return {} if process_count() == 1 else {"processes": process_count()}
