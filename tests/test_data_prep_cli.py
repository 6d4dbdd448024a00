"""The shared end of the converter CLIs (data_prep.cli): summary, rejected samples, exit status."""

from __future__ import annotations

import io
import re
from collections.abc import Callable

import numpy as np
import pytest

from data_prep import arrays, chalearn, cli, msr_action3d, ntu, openpose
from data_prep import synthetic as prep_synthetic
from jaxgest.data import splits, synthetic
from jaxgest.data.shards import ShardError
from jaxgest.errors import UserError


def _npz(tmp_path, n: int = 14, rejected: int = 12):
    rng = np.random.default_rng(0)
    path = tmp_path / "d.npz"
    np.savez(
        path,
        x=rng.normal(size=(n, 5, 2)).astype(np.float32),
        y=np.arange(n) % 2,
        rejected_ids=np.array([f"gone{i:02d}" for i in range(rejected)]),
        rejected_reasons=np.array([f"reason {i}" for i in range(rejected)]),
    )
    return path


def test_converter_exit_status_summary_and_rejected(tmp_path, capsys):
    path, out = _npz(tmp_path), tmp_path / "out"
    assert arrays.main(["--npz", str(path), "--out", str(out), "--test_fraction", "0.5", "--no_progress"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == f"{out}: 14 samples, 70 frames, 2 classes (train 6, test 8); 12 rejected"
    assert lines[1:11] == [f"  rejected gone{i:02d}: reason {i}" for i in range(10)]
    assert lines[11] == f"  ... and 2 more (all in 'rejected' in {out / 'manifest.json'})" and len(lines) == 12
    # another split rule into the same directory: a dataset error, status 1, one line on stderr
    assert arrays.main(["--npz", str(path), "--out", str(out), "--test_fraction", "0.25", "--no_progress"]) == 1
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.startswith(f"error: {out}") and len(captured.err.splitlines()) == 1
    # an unreadable source: status 1 (a user error), the message names the file
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    assert arrays.main(["--npz", str(tmp_path / "bad.npz"), "--out", str(tmp_path / "o2"), "--no_progress"]) == 1
    assert f"error: {tmp_path / 'bad.npz'}: not a readable .npz" in capsys.readouterr().err


def test_every_converter_reports_source_errors_as_status_1(tmp_path, capsys):
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "train_list.txt").write_text("only_one_field\n")
    assert (
        chalearn.main(
            [
                "--lists",
                str(tmp_path / "lists"),
                "--keypoints",
                str(tmp_path),
                "--out",
                str(tmp_path / "o1"),
                "--no_progress",
            ]
        )
        == 1
    )
    assert "train_list.txt:1: expected" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert openpose.main(["--src", str(tmp_path / "empty"), "--out", str(tmp_path / "o2"), "--no_progress"]) == 1
    assert "no <class>/<recording>/ folders" in capsys.readouterr().err
    assert msr_action3d.main(["--src", str(tmp_path / "empty"), "--out", str(tmp_path / "m.npz")]) == 1
    assert "error: " in capsys.readouterr().err


def test_report_limit_and_other_errors_propagate():
    buf = io.StringIO()
    rows = [{"id": "a", "reason": "x"}, {"id": "b", "reason": "y"}]
    cli.print_report(cli.Report("2 items", rows, "skipped"), limit=1, file=buf)
    assert buf.getvalue() == "2 items\n  skipped a: x\n  ... and 1 more\n"
    buf = io.StringIO()
    cli.print_report(cli.Report("none"), file=buf)
    assert buf.getvalue() == "none\n"

    def broken(exc: Exception) -> Callable[[], cli.Report]:
        def job() -> cli.Report:
            raise exc

        return job

    for bug in (KeyError("a bug, not bad input"), ValueError("a plain ValueError is a bug too")):
        with pytest.raises(type(bug)):  # only bad input becomes an exit status; bugs keep their traceback
            cli.run(broken(bug))
    assert cli.run(broken(UserError("bad flag"))) == cli.EXIT_USER_ERROR
    assert cli.run(broken(ShardError("bad --out"))) == cli.EXIT_USER_ERROR
    assert cli.command("data_prep.arrays", []) == ["python", "-m", "data_prep.arrays"]


@pytest.mark.parametrize(
    "error",
    [
        ShardError,
        openpose.OpenPoseError,
        ntu.SkeletonFormatError,
        ntu.NtuNameError,
        ntu.NtuSourceError,
        chalearn.ChaLearnError,
        arrays.ArraysError,
        msr_action3d.MSRError,
        synthetic.SyntheticError,
        splits.SplitError,
    ],
    ids=lambda e: e.__name__,
)
def test_every_format_error_is_a_user_error(error):
    assert issubclass(error, UserError)  # what cli.run and the shard writer's per-item handler catch


def test_unreadable_files_the_user_names_are_source_errors(tmp_path, capsys):
    (tmp_path / "lists").mkdir()
    (tmp_path / "lists" / "train_list.txt").write_text("train/001/M_00001.avi train/001/K_00001.avi 1\n")
    assert (
        chalearn.main(
            [
                "--lists",
                str(tmp_path / "lists"),
                "--keypoints",
                str(tmp_path),
                "--out",
                str(tmp_path / "o"),
                "--classes",
                str(tmp_path / "nope.txt"),
                "--no_progress",
            ]
        )
        == 1
    )
    assert f"error: {tmp_path / 'nope.txt'}: cannot read" in capsys.readouterr().err
    np.save(tmp_path / "one.npy", np.zeros((2, 3)))
    assert arrays.main(["--npz", str(tmp_path / "one.npy"), "--out", str(tmp_path / "o2"), "--no_progress"]) == 1
    assert "a single .npy array, not an .npz archive" in capsys.readouterr().err


# --------------------------------------------------------------------------- one flag spelling


def _help(main: Callable, capsys) -> str:
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("module", [arrays, chalearn, msr_action3d, ntu, openpose, prep_synthetic])
def test_every_converter_flag_is_spelled_with_underscores(module, capsys):
    flags = set(re.findall(r"--[a-z0-9_-]+", _help(module.main, capsys)))
    assert flags and not [f for f in flags if "-" in f[2:]], flags


def test_ntu_and_its_benchmark_take_the_old_dashed_flags_as_aliases(capsys):
    from benchmarks import ntu_convert

    p = ntu.build_parser()
    for argv in (["--shard_size", "7", "--no_progress"], ["--shard-size", "7", "--no-progress"]):
        args = p.parse_args(["--src", "s", "--out", "o", *argv])
        assert (args.shard_size, args.no_progress) == (7, True)
    args = p.parse_args(["--src", "s", "--out", "o"])
    assert (args.shard_size, args.no_progress) == (1000, False)  # the alias leaves the default alone
    with pytest.raises(SystemExit):
        p.parse_args(["--src", "s", "--out", "o", "--shard-size", "0"])  # range-checked under either name
    assert "argument --shard-size: must be an integer >= 1" in capsys.readouterr().err
    text = p.format_help()
    assert (
        "--shard_size" in text
        and "--no_progress" in text
        and "--shard-size" not in text
        and "--no-progress" not in text
    )
    b = ntu_convert.build_parser()
    for argv in (["--shard_size", "5", "--no_public"], ["--shard-size", "5", "--no-public"]):
        args = b.parse_args(["--src", "s", *argv])
        assert (args.shard_size, args.no_public) == (5, True)
    assert (b.parse_args(["--src", "s"]).shard_size, b.parse_args(["--src", "s"]).no_public) == (200, False)
    assert "--no-public" not in b.format_help() and "--no_public" in b.format_help()
