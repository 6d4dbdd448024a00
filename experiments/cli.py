"""The argument parser every experiment CLI starts from (argparse only: cheap to import, e.g. for the live CLI).

Its epilog states the exit status; a ``DatasetWarning`` prints as one ``warning: ...`` line.
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import textwrap
import warnings

from jaxgest import errors
from jaxgest.errors import DatasetWarning, TrainingInterrupted, UserError


class _ShowDefaults(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the docstring's layout and appends every flag's default."""


EXIT_STATUS = textwrap.fill(
    errors.EXIT_STATUS + " Warnings (a corrupt checkpoint passed over, a sample in both training and test) are "
    "'warning: ...' lines on stderr.",
    width=79,
)
_show_warning = warnings.showwarning


def _warning_line(message, category, filename, lineno, file=None, line=None):  # noqa: ANN001, ANN202
    """A DatasetWarning as one ``warning: ...`` line (the others as Python shows them)."""
    if issubclass(category, DatasetWarning):
        print(f"warning: {message}", file=sys.stderr)
    else:
        _show_warning(message, category, filename, lineno, file, line)


def parser(module: str, doc: str | None, *, show_defaults: bool = False) -> argparse.ArgumentParser:
    """Usage names ``python -m MODULE``, the description is the module docstring as written, the epilog the exit status.

    ``show_defaults`` appends "(default: X)" to every flag's help; leave it off where the help
    texts already name their defaults (the shared training flags of ``experiments.configs``).
    """
    fmt = _ShowDefaults if show_defaults else argparse.RawDescriptionHelpFormatter
    warnings.showwarning = _warning_line  # the CLI's DatasetWarnings read like its errors
    return argparse.ArgumentParser(prog=f"python -m {module}", description=doc, formatter_class=fmt, epilog=EXIT_STATUS)


@contextlib.contextmanager
def training_exits():
    """A training CLI's ends: a ``UserError`` as one ``error: ...`` line (status 1); an interruption
    (SIGTERM, Ctrl-C: checkpoint kept) as its ``interrupted: ...`` line and the signal's status."""
    try:
        yield
    except UserError as e:
        sys.exit(f"error: {e}")
    except TrainingInterrupted as e:
        print(f"interrupted: {e}", file=sys.stderr)
        sys.exit(e.exit_status)


# --------------------------------------------------------------------------- console scripts ([project.scripts])
# ``main()`` of an experiment returns its results (for tests and notebooks); a console script's exit
# status must not be that dict, so each entry point calls ``main()`` and returns None (exit 0).


def _restart_for_compute() -> None:
    """Restart this program once with huge-page malloc where that applies
    (``jaxgest.devices.cpu.reexec_with_hugepages``: XLA's per-step buffers then cost no page faults);
    not for ``-h`` / ``--help``, which computes nothing and would pay its start-up twice."""
    if not {"-h", "--help"} & set(sys.argv[1:]):
        from jaxgest.devices import cpu

        cpu.reexec_with_hugepages()


def entry(main) -> None:  # noqa: ANN001
    """A compute CLI's ``python -m`` start: ``_restart_for_compute()``, then ``main()``. ``main(argv)`` called
    from Python (tests, notebooks) never restarts anything."""
    _restart_for_compute()
    main()


def _script(module: str, *, compute: bool = True):
    def run() -> None:
        import importlib

        if compute:
            _restart_for_compute()  # before the module's imports, so the restarted process alone pays them
        importlib.import_module(module).main()

    run.__doc__ = f"Console entry point: python -m {module}."
    return run


train = _script("experiments.train")
sweep = _script("experiments.sweep")
evaluate = _script("experiments.evaluate")
online = _script("experiments.online", compute=False)  # frame by frame: latency, not per-step buffers
hallucination_study = _script("experiments.hallucination_study")
fuse = _script("experiments.fuse")
seeds = _script("experiments.seeds")
launch = _script("experiments.launch", compute=False)  # its workers are experiments.train processes
