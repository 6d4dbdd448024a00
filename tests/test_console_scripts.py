"""The console scripts of pyproject.toml name callables that exist and run the same programs as python -m."""

import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _scripts() -> dict[str, str]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]


def test_every_console_script_names_a_callable():
    scripts = _scripts()
    assert {"jaxgest-train", "jaxgest-sweep", "jaxgest-evaluate", "jaxgest-online", "jaxgest-prep-ntu"} <= set(scripts)
    for name, target in scripts.items():
        module, _, attr = target.partition(":")
        assert callable(getattr(importlib.import_module(module), attr)), name


def test_a_console_script_exits_0_with_its_help():
    # what the installed jaxgest-train wrapper runs: sys.exit(experiments.cli.train())
    code = "import sys; sys.argv = ['jaxgest-train', '--help']; from experiments import cli; sys.exit(cli.train())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0 and "python -m experiments.train" in out.stdout
