"""The end of every converter CLI run: one summary line, the rejected samples, an exit status (JAX-free).

    ap = cli.parser("data_prep.x", "Convert ... into a jaxgest shard dataset.")
    return cli.run_converter(lambda: convert_x(...), args.out)        # a shard converter's main()
    return cli.run(lambda: cli.Report(summary, rejected, verb="skipped"))  # any other producer

Exit status (``jaxgest.errors``, every CLI's): 0 done (rejected samples do not fail a run); 1 a user error, the
output dataset corrupt, mismatched or not writable (``ShardError``) or the source wrong (any other ``UserError``:
a converter's own error, e.g. ``ChaLearnError``, ``NtuSourceError``), as one ``error: ...`` line on stderr naming
the file; 2 a bad argument (argparse). Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import stat
import sys
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from jaxgest.data.format import MANIFEST
from jaxgest.data.shards import ShardError
from jaxgest.data.splits import holdout_split
from jaxgest.errors import EXIT_OK, EXIT_STATUS, EXIT_USER_ERROR, DatasetWarning, UserError

SHOW_REJECTED = 10
EPILOG = (
    "Rejected samples are listed with reasons and kept in the output; a split that looks wrong, e.g. a "
    "class without training samples, is a 'warning:' line. " + EXIT_STATUS
)


@dataclasses.dataclass(frozen=True)
class Report:
    """What a finished run prints: a summary line and the samples it left out ({id, reason} each)."""

    summary: str
    rejected: Sequence[Mapping[str, str]] = ()
    verb: str = "rejected"
    where: str | None = None  # where the full list is kept, named when it is cut


def manifest_report(manifest: Mapping[str, Any], out: str | Path) -> Report:
    """The report of a shard dataset written to ``out``: samples, frames, classes, split sizes, rejected."""
    splits = ", ".join(f"{k} {len(v)}" for k, v in manifest["splits"].items())
    rejected = manifest["rejected"]
    summary = (f"{out}: {manifest['num_samples']} samples, {manifest['num_frames']} frames, "
               f"{len(manifest['classes'])} classes ({splits}); {len(rejected)} rejected")  # fmt: skip
    return Report(summary, rejected, "rejected", f"'rejected' in {Path(out) / MANIFEST}")


def print_report(report: Report, *, limit: int = SHOW_REJECTED, file: TextIO | None = None) -> None:
    """Print the summary line and the first ``limit`` left-out samples with their reasons."""
    file = file or sys.stdout
    print(report.summary, file=file)
    for r in report.rejected[:limit]:
        print(f"  {report.verb} {r['id']}: {r['reason']}", file=file)
    more = len(report.rejected) - limit
    if more > 0:
        print(f"  ... and {more} more" + (f" (all in {report.where})" if report.where else ""), file=file)


def run(job: Callable[[], Report], *, limit: int = SHOW_REJECTED) -> int:
    """Run ``job``, print its report; a dataset or source error becomes one stderr line and exit status 1.

    A ``DatasetWarning`` (a class without training samples, an empty test split) is one ``warning: ...`` line.
    """
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", DatasetWarning)
            report = job()
        for w in caught:
            if issubclass(w.category, DatasetWarning):
                print(f"warning: {w.message}", file=sys.stderr)
            else:
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    except ShardError as e:  # before UserError: ShardError is one
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    except UserError as e:
        print(f"error: {e}", file=sys.stderr)
        return EXIT_USER_ERROR
    print_report(report, limit=limit)
    return EXIT_OK


def run_converter(convert: Callable[[], Mapping[str, Any]], out: str | Path, *, limit: int = SHOW_REJECTED) -> int:
    """``run`` for a shard converter: ``convert()`` returns the manifest written to ``out``."""
    return run(lambda: manifest_report(convert(), out), limit=limit)


def read_text(path: str | Path, error: type[UserError]) -> str:
    """The text of a file the user named (a list, split or class file); a read failure raises ``error`` naming it."""
    try:
        with open_regular(path) as f:  # a FIFO named as a list file would block the read forever
            return f.read().decode()
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{path}: cannot read: {e}") from e


def open_regular(path: str | os.PathLike):
    """``open(path, "rb")`` for a regular file only: a FIFO, socket or device named like a source file is an
    ``OSError`` here, before a read that would wait for a writer forever (opened non-blocking, then checked)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            kind = (
                "a FIFO"
                if stat.S_ISFIFO(mode)
                else "a socket"
                if stat.S_ISSOCK(mode)
                else "a directory"
                if stat.S_ISDIR(mode)
                else "a device"
            )
            raise OSError(f"{os.fspath(path)}: {kind}, not a regular file; not read")
        if hasattr(os, "set_blocking"):
            os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise


def parser(module: str, description: str, epilog: str = EPILOG) -> argparse.ArgumentParser:
    """A converter's argument parser: usage names ``python -m MODULE``, the epilog its exit status."""
    return argparse.ArgumentParser(prog=f"python -m {module}", description=description, epilog=epilog)


def add_flag(p: argparse.ArgumentParser | argparse._ArgumentGroup, option: str, **kw: Any) -> argparse.Action:
    """``p.add_argument(option, **kw)`` for an underscore flag (the one spelling of every CLI) that also accepts
    its dashed spelling (``--shard-size`` for ``--shard_size``), which older command lines used; ``--help``
    shows the underscore one only."""
    action = p.add_argument(option, **kw)
    dashed = "--" + option[2:].replace("_", "-")
    if dashed != option:
        alias = {k: v for k, v in kw.items() if k != "required"}
        p.add_argument(
            dashed, **{**alias, "dest": action.dest, "default": argparse.SUPPRESS, "help": argparse.SUPPRESS}
        )
    return action


def warn_unheld_classes(
    out: str | Path,
    splits: Mapping[str, Sequence[str]],
    label_of: Mapping[str, int],
    classes: Sequence[str],
    fraction: float | None,
    remedy: str,
) -> None:
    """A ``DatasetWarning`` naming the classes that a ``--test_fraction`` hold-out left without a test sample:
    a class of n samples gets round(fraction * n) of them, 0 when it has too few (one recording per class
    gives an empty test split). ``remedy``: what else names a test split (e.g. "--split_file")."""
    if not fraction:
        return  # no hold-out asked for
    counts: dict[int, int] = {}
    for label in label_of.values():
        counts[label] = counts.get(label, 0) + 1
    held = {label_of[i] for i in splits.get("test", ()) if i in label_of}
    missed = sorted(k for k in counts if k not in held)
    if missed:
        some = ", ".join(f"{classes[k]!r} ({counts[k]})" for k in missed[:5])
        warnings.warn(
            f"{out}: --test_fraction {fraction} holds out no sample of {len(missed)} of the {len(counts)} classes "
            f"(too few samples: round({fraction} x n) = 0), e.g. {some}; give a larger --test_fraction or "
            f"{remedy}",
            DatasetWarning,
            stacklevel=2,
        )


def holdout_splits(
    out: str | Path, items: Sequence[Any], classes: Sequence[str], fraction: float, seed: int, remedy: str
) -> tuple[dict[str, Any], Callable[[list[dict[str, Any]]], dict[str, list[str]]]]:
    """(the manifest's split rule, the converter's split function) of a ``--test_fraction`` hold-out by class.

    The fraction is checked now, against ``items`` (objects with ``id`` and ``label``), before anything is
    converted; the split itself is drawn over the converted samples' records, so a rejected recording does not
    shift the others, and a class left without a test sample is named (``warn_unheld_classes``, ``remedy``)."""
    holdout_split([r.id for r in items], [r.label for r in items], fraction, seed)

    def split_fn(records: list[dict[str, Any]]) -> dict[str, list[str]]:
        label_of = {r["id"]: r["label"] for r in records}
        splits = holdout_split(list(label_of), list(label_of.values()), fraction, seed)
        warn_unheld_classes(out, splits, label_of, classes, fraction, remedy)
        return splits

    return {"test_fraction": fraction, "seed": seed}, split_fn


def command(module: str, argv: Sequence[str] | None) -> list[str]:
    """The command line recorded in the manifest: ``python -m MODULE ARGS`` (``argv`` None: this process's)."""
    return ["python", "-m", module, *(sys.argv[1:] if argv is None else argv)]
