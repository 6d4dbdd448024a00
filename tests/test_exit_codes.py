"""One exit-status convention for every CLI: 0 done, 1 a user error (one ``error: ...`` line), 2 bad arguments."""

from __future__ import annotations

import importlib
import subprocess
import sys
from pathlib import Path

import pytest

from jaxgest import errors

ROOT = Path(__file__).resolve().parents[1]
MISSING = "/nonexistent/jaxgest-test"
# every CLI, with arguments that parse but name an input that is not there: a user error
CLIS = {
    "data_prep.arrays": ["--npz", f"{MISSING}.npz", "--out", "{tmp}/out"],
    "data_prep.chalearn": ["--lists", MISSING, "--keypoints", MISSING, "--out", "{tmp}/out"],
    "data_prep.msr_action3d": ["--src", MISSING, "--out", "{tmp}/out.npz"],
    "data_prep.ntu": ["--src", MISSING, "--out", "{tmp}/out"],
    "data_prep.openpose": ["--src", MISSING, "--out", "{tmp}/out"],
    "data_prep.streams": ["--src", MISSING, "--out", "{tmp}/out"],
    "data_prep.synthetic": ["--baseline", MISSING],
    "data_prep.videos": ["--src", MISSING, "--out", "{tmp}/out"],
    "experiments.evaluate": ["--workdir", MISSING],
    "experiments.export": ["--workdir", MISSING],
    "experiments.fuse": [MISSING, MISSING],
    "experiments.hallucination_study": ["--data", MISSING, "--workdir", "{tmp}/run"],
    "experiments.online": ["--workdir", MISSING, "--keypoints", MISSING],
    "experiments.predict": ["--workdir", MISSING, MISSING],
    "experiments.record_gestures": ["--video", MISSING, "--classes", "a,b", "--out", "{tmp}/out"],
    "experiments.demo_video": ["--out", f"{MISSING}/demo.avi"],
    "experiments.seeds": ["--seeds", "0", "--workdir", "{tmp}/run", "--", "--data", MISSING],
    "experiments.stream_eval": ["--workdir", MISSING, "--data", MISSING],
    "experiments.sweep": ["--data", MISSING, "--workdir", "{tmp}/run", "--grid", "alpha=1,2"],
    "experiments.train": ["--data", MISSING, "--workdir", "{tmp}/run"],
}


def _status(module: str, argv: list[str]) -> tuple[int, str]:
    """The exit status and stderr of ``python -m module argv`` called as a function (``main(argv)``)."""
    main = importlib.import_module(module).main
    try:
        code = main(argv)
    except SystemExit as e:
        code = e.code
    if isinstance(code, str):  # sys.exit("error: ...") prints it and exits 1
        return 1, code
    return int(code or 0), ""


def test_the_convention_is_stated_once():
    assert (errors.EXIT_OK, errors.EXIT_USER_ERROR, errors.EXIT_BAD_ARGUMENTS) == (0, 1, 2)


@pytest.mark.parametrize("module", sorted(CLIS))
def test_help_is_0_an_unknown_flag_2_a_missing_input_1(module, tmp_path, capsys):
    assert _status(module, ["--help"])[0] == errors.EXIT_OK
    assert _status(module, ["--no_such_flag"])[0] == errors.EXIT_BAD_ARGUMENTS
    code, message = _status(module, [a.format(tmp=tmp_path) for a in CLIS[module]])
    err = message or capsys.readouterr().err
    assert code == errors.EXIT_USER_ERROR, (module, code, err[-400:])
    assert "error:" in err and "Traceback" not in err, (module, err[-400:])


def test_a_console_script_exits_with_the_same_status():
    out = subprocess.run(
        [sys.executable, "-m", "experiments.evaluate", "--workdir", MISSING],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == errors.EXIT_USER_ERROR and out.stderr.startswith("error: "), out.stderr
    out = subprocess.run(
        [sys.executable, "-m", "data_prep.ntu", "--src", MISSING], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == errors.EXIT_BAD_ARGUMENTS and "--out" in out.stderr, out.stderr
