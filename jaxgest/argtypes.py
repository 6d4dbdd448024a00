"""Range-checked value types for argparse's ``type=`` (standard library only), shared by every CLI.

    p.add_argument("--batch_size", type=argtypes.positive_int, default=64)
    p.add_argument("--dropout", type=argtypes.fraction, default=0.5)         # [0, 1)

A value out of range is refused at parse time: argparse prints ``argument --batch_size:
must be an integer >= 1, got '0'`` and exits with status 2, before anything is built.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable


def _number(kind: type, text: str, what: str) -> int | float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
    return value


def _checked(kind: type, what: str, ok: Callable[[int | float], bool], name: str) -> Callable[[str], int | float]:
    def parse(text: str) -> int | float:
        value = _number(kind, text, what)
        if not ok(value):
            raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}")
        return value

    parse.__name__ = name  # argparse names the type in "invalid <name> value" messages
    return parse


positive_int = _checked(int, "an integer >= 1", lambda v: v >= 1, "positive_int")
nonnegative_int = _checked(int, "an integer >= 0", lambda v: v >= 0, "nonnegative_int")
positive_float = _checked(float, "a finite number > 0", lambda v: v > 0, "positive_float")
nonnegative_float = _checked(float, "a finite number >= 0", lambda v: v >= 0, "nonnegative_float")
fraction = _checked(float, "a number in [0, 1)", lambda v: 0 <= v < 1, "fraction")
probability = _checked(float, "a number in [0, 1]", lambda v: 0 <= v <= 1, "probability")
# a seed feeds jax.random.PRNGKey (a C long) and numpy's generators (>= 0)
seed = _checked(int, f"an integer in 0 .. {2**63 - 1}", lambda v: 0 <= v < 2**63, "seed")


def step_list(text: str) -> str:
    """Comma-separated training steps >= 1, increasing (``--decay_steps 3000,6000``); the text is kept as given."""
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not text.strip():
        return text  # none (how a run record writes an empty list)
    try:
        steps = [int(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"must be steps >= 1 separated by commas, e.g. 3000,6000, got {text!r}"
        ) from None
    if any(s < 1 for s in steps) or any(b <= a for a, b in zip(steps, steps[1:])):
        raise argparse.ArgumentTypeError(f"must be increasing steps >= 1 separated by commas, got {text!r}")
    return text


step_list.__name__ = "step_list"
