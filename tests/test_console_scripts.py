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


CLIS = ("train", "sweep", "evaluate", "online", "predict", "export", "hallucination_study", "fuse", "seeds")
# what a --help must not need: importing any of these raises ImportError in the child process
HEAVY = ("jax", "jaxlib", "flax", "optax", "orbax", "matplotlib", "onnxruntime")


def test_every_help_works_with_jax_unimportable():
    code = f"""
import runpy, sys
for name in {HEAVY!r}:
    sys.modules[name] = None  # import name -> ImportError
from experiments import cli, configs
configs.add_flags(cli.parser("experiments.train", None))
for m in {CLIS!r}:
    sys.argv = [m, "--help"]
    try:
        runpy.run_module("experiments." + m, run_name="__main__")
    except SystemExit as e:
        assert e.code in (0, None), (m, e.code)
sys.argv = ["jaxgest-sweep", "--help"]
try:
    cli.sweep()
except SystemExit as e:
    assert e.code in (0, None), e.code
print("loaded:", sorted(n for n in {HEAVY!r} if sys.modules.get(n) is not None))
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    for m in CLIS:
        assert f"usage: python -m experiments.{m}" in out.stdout, m
    assert out.stdout.count("usage: python -m experiments.sweep") == 2  # and the console script
    assert "loaded: []" in out.stdout
