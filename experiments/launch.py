"""Start N processes of one command on this host as one process group, and fail as one.

    python -m experiments.launch --processes 2 -- python -m experiments.train --steps 400 --workdir runs/two
    python -m experiments.launch --processes 2 -- python -m experiments.sweep --grid l1=0,1e-4 --workdir runs/sw

Process i gets JAX_COORDINATOR_ADDRESS (127.0.0.1 and a free port, or --coordinator), JAX_NUM_PROCESSES=N
and JAX_PROCESS_ID=i in its environment, which jaxgest.devices.distributed reads (process 0 runs the
coordinator). Each output line is printed prefixed by its process id: "[1] ...". When a process
exits non-zero, is killed, or cannot reach the coordinator, the others are stopped (SIGTERM, then
SIGKILL after --grace seconds, each with everything it started) and the launcher exits non-zero
naming that process. Interrupting or killing the launcher stops them all too. For several hosts
use the cluster's own launcher (SLURM's srun, mpirun): docs/DISTRIBUTED.md.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import threading
import time

from experiments import cli
from jaxgest import argtypes
from jaxgest.devices import distributed

POLL_S = 0.05


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def process_env(base: dict[str, str], coordinator: str, processes: int, index: int) -> dict[str, str]:
    """The environment of process ``index``: the group's three variables over ``base``."""
    return {
        **base,
        distributed.ENV_COORDINATOR: coordinator,
        distributed.ENV_NUM_PROCESSES: str(processes),
        distributed.ENV_PROCESS_ID: str(index),
        "PYTHONUNBUFFERED": "1",
    }


def _relay(index: int, stream, out, lock: threading.Lock) -> None:
    """Copy ``stream`` to ``out`` line by line (a progress bar's \\r updates too), each prefixed "[index] "."""
    prefix, pending = f"[{index}] ".encode(), b""
    for chunk in iter(lambda: stream.read1(65536), b""):
        pending += chunk
        while True:
            cut = min((p for p in (pending.find(b"\n"), pending.find(b"\r")) if p >= 0), default=-1)
            if cut < 0:
                break
            with lock:  # a bare \r (a progress bar redrawing) needs no prefix of its own
                out.write((prefix if cut else b"") + pending[: cut + 1])
                out.flush()
            pending = pending[cut + 1 :]
    if pending:
        with lock:
            out.write(prefix + pending + b"\n")
            out.flush()


def _die_with_parent() -> None:
    """In the child, before exec (Linux): SIGKILL when the launcher dies, even by SIGKILL itself."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the launcher's own stop_all is the only guard
        pass


def _signal_group(proc: subprocess.Popen, sig: int) -> None:
    """``sig`` to the process and everything it started (its own session: the process group of its pid)."""
    try:
        os.killpg(proc.pid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def _describe(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with status {rc}"


def stop_all(procs: list[subprocess.Popen], grace_s: float) -> None:
    """SIGTERM every process group still running, SIGKILL what is left after ``grace_s``; reap them all."""
    for p in procs:
        if p.poll() is None:
            _signal_group(p, signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
        time.sleep(POLL_S)
    for p in procs:
        _signal_group(p, signal.SIGKILL)  # also what a process that exited left behind
        p.wait()


def launch(
    command: list[str], processes: int, *, coordinator: str | None = None, grace_s: float = 5.0, out=None
) -> int:
    """Run ``command`` as ``processes`` processes of one group; 0 when all exit 0, else the first failure's status."""
    out = out or sys.stdout.buffer
    coordinator = coordinator or f"127.0.0.1:{free_port()}"
    lock = threading.Lock()
    procs: list[subprocess.Popen] = []
    relays: list[threading.Thread] = []
    interrupted: list[int] = []

    def on_signal(signum, frame):  # noqa: ANN001, ARG001
        interrupted.append(signum)

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    failure: tuple[int, int] | None = None
    unstartable = False
    try:
        for i in range(processes):  # every process first (no thread runs while the children fork), then the relays
            procs.append(
                subprocess.Popen(
                    command,
                    env=process_env(dict(os.environ), coordinator, processes, i),
                    stdin=subprocess.DEVNULL,
                    stdout=subprocess.PIPE,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                    preexec_fn=_die_with_parent,
                )
            )
        for i, p in enumerate(procs):
            relays.append(threading.Thread(target=_relay, args=(i, p.stdout, out, lock), daemon=True))
            relays[-1].start()
        while failure is None and not interrupted and any(p.poll() is None for p in procs):
            for i, p in enumerate(procs):
                if p.poll() is not None and p.returncode != 0:
                    failure = (i, p.returncode)
                    break
            time.sleep(POLL_S)
        if failure is None:  # the last ones may have failed between two polls
            failure = next(
                ((i, p.returncode) for i, p in enumerate(procs) if p.poll() is not None and p.returncode), None
            )
    except OSError as e:  # the command cannot start
        print(f"error: cannot start {command[0]!r}: {e.strerror or e}", file=sys.stderr)
        unstartable = True
    finally:
        stop_all(procs, grace_s)
        for t in relays:
            t.join(timeout=5.0)
        for s, h in old.items():
            signal.signal(s, h)
    if unstartable:
        return 127
    if interrupted:
        print(
            f"error: interrupted ({signal.Signals(interrupted[0]).name}); stopped all {processes} processes",
            file=sys.stderr,
        )
        return 128 + interrupted[0]
    if failure is not None:
        i, rc = failure
        pid = procs[i].pid if i < len(procs) else "-"
        print(
            f"error: process {i} of {processes} (pid {pid}) {_describe(rc)}; stopped the other processes "
            f"(its output is above, prefixed [{i}])",
            file=sys.stderr,
        )
        return rc if rc > 0 else 128 - rc
    return 0


def main(argv: list[str] | None = None) -> int:
    p = cli.parser("experiments.launch", __doc__)
    p.add_argument("--processes", type=argtypes.positive_int, required=True, metavar="N", help="processes to start")
    p.add_argument(
        "--coordinator",
        default=None,
        metavar="HOST:PORT",
        help="address for process 0's coordinator service (default: 127.0.0.1 and a free port)",
    )
    p.add_argument(
        "--grace",
        type=argtypes.positive_float,
        default=5.0,
        metavar="S",
        help="seconds between SIGTERM and SIGKILL when the processes are stopped (JAX's preemption handler "
        "takes SIGTERM: a process in a collective ends at the SIGKILL) (default: %(default)s)",
    )
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the command every process runs")
    args = p.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the command after --, e.g. -- python -m experiments.train --steps 100")
    code = launch(command, args.processes, coordinator=args.coordinator, grace_s=args.grace)
    if code:
        sys.exit(code)  # the console script's wrapper drops a return value
    return code


if __name__ == "__main__":
    main()
