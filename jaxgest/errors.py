"""The one base class of errors a user can fix: bad input, bad flags, a mismatched run (standard library only).

Every CLI catches ``UserError`` alone and prints its message as one line with what to do;
any other exception is a bug and keeps its traceback. Library modules raise a subclass
named after what is wrong (``DatasetError``, ``ShardError``, ``CheckpointMismatchError``, ...).
``UserError`` is a ``ValueError``, so code that caught ``ValueError`` before still works.
"""

from __future__ import annotations

# The exit status of every CLI (experiments/, data_prep/): one convention, tested in tests/test_exit_codes.py.
EXIT_OK = 0  # done (a converter's rejected samples and a run's warnings do not fail it)
EXIT_USER_ERROR = 1  # a UserError: an input, dataset, run directory or output that is wrong (one "error: ..." line)
EXIT_BAD_ARGUMENTS = 2  # a flag that is unknown, missing or out of range, refused before anything runs (argparse)
EXIT_STATUS = (
    "Exit status: 0 done; 1 an input, dataset, run directory or output that is wrong (one 'error: ...' "
    "line that names it); 2 a flag that is unknown, missing or out of range (refused before anything "
    "runs). A traceback is a bug; an interrupted training run exits 130 (Ctrl-C) or 143 (SIGTERM) with "
    "its checkpoint kept."
)


class UserError(ValueError):
    """Something the user gave (a file, a flag, a run directory) is wrong; the message says what and where."""


class DatasetWarning(UserWarning):
    """Something legal but probably a mistake in a dataset (a class without training samples, an empty
    test split, a sample in both training and test): converters and the reader warn, and go on."""


class TrainingInterrupted(Exception):
    """SIGTERM or Ctrl-C stopped training between two steps, after a checkpoint of the step reached.

    Not a ``UserError``: nothing is wrong, and the same command resumes. ``exit_status`` is the
    shell's for that signal (143 SIGTERM, 130 SIGINT), what the training CLIs exit with.
    """

    def __init__(self, message: str, signum: int, step: int):
        super().__init__(message)
        self.signum, self.step = signum, step
        self.exit_status = 128 + signum
