"""The argument parser every experiment CLI starts from (argparse only: cheap to import, e.g. for the live CLI)."""

from __future__ import annotations

import argparse


class _ShowDefaults(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the docstring's layout and appends every flag's default."""


def parser(module: str, doc: str | None, *, show_defaults: bool = False) -> argparse.ArgumentParser:
    """Usage names ``python -m MODULE``, the description is the module docstring as written.

    ``show_defaults`` appends "(default: X)" to every flag's help; leave it off where the help
    texts already name their defaults (the shared training flags of ``experiments.configs``).
    """
    fmt = _ShowDefaults if show_defaults else argparse.RawDescriptionHelpFormatter
    return argparse.ArgumentParser(prog=f"python -m {module}", description=doc, formatter_class=fmt)


# --------------------------------------------------------------------------- console scripts (pyproject [project.scripts])
# ``main()`` of an experiment returns its results (for tests and notebooks); a console script's exit
# status must not be that dict, so each entry point calls ``main()`` and returns None (exit 0).


def _script(module: str):
    def run() -> None:
        import importlib

        importlib.import_module(module).main()

    run.__doc__ = f"Console entry point: python -m {module}."
    return run


train = _script("experiments.train")
sweep = _script("experiments.sweep")
evaluate = _script("experiments.evaluate")
online = _script("experiments.online")
hallucination_study = _script("experiments.hallucination_study")
