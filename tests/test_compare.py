"""benchmarks.compare and benchmarks.gpu_check: the commands they run and the targets they judge by (no timing)."""

import argparse

import pytest

from benchmarks import compare, gpu_check


def _args(**over) -> argparse.Namespace:
    base = dict(
        model="restcn",
        batch=8,
        steps=2,
        warmup=1,
        dtype="bfloat16",
        torch_device="cuda",
        torch_python="python-with-torch",
        torch_script=compare.TORCH_SCRIPT,
        jax_args="",
        skip=[],
    )
    return argparse.Namespace(**{**base, **over})


def _flag(cmd: list[str], name: str) -> str:
    return cmd[cmd.index(name) + 1]


def test_every_run_gets_the_same_shapes_and_dtype_and_the_peers_their_device():
    cmds = compare.commands(_args())
    assert set(cmds) == set(compare.IMPLS)
    for impl, cmd in cmds.items():
        assert (_flag(cmd, "--model"), _flag(cmd, "--batch"), _flag(cmd, "--dtype")) == ("restcn", "8", "bfloat16")
        assert ("--device" in cmd) == impl.startswith("torch")  # JAX runs on its default backend
    assert _flag(cmds["torch-eager"], "--device") == "cuda" and "--compile" in cmds["torch-compile"]
    stgcn = compare.commands(_args(model="stgcn", skip=["jax"]))
    assert set(stgcn) == {"torch-eager", "torch-compile"}
    assert stgcn["torch-eager"][1].endswith("torch_stgcn.py")  # the graph model's own peer


def _records(platform: str, jax: float, eager: float, compiled: float, fraction: float) -> list[dict]:
    return [
        {"impl": "jax", "samples_per_s": jax, "platform": platform, "fraction_of_matmul": fraction},
        {"impl": "torch-eager", "samples_per_s": eager},
        {"impl": "torch-compile", "samples_per_s": compiled},
        {"impl": "torch-compile", "error": "a failed repeat is not a result"},
    ]


def test_cpu_targets_are_ahead_of_the_faster_torch_and_the_ceiling_fraction():
    s = compare.summarize(_records("cpu", 278.0, 184.0, 196.0, 0.69), "restcn", 64)
    assert s["platform"] == "cpu" and s["faster_torch"] == "torch-compile"
    assert s["ratio"] == pytest.approx(278.0 / 196.0)
    assert (s["target_ratio"], s["meets_ratio"]) == (1.0, True)
    assert (s["target_fraction_of_matmul"], s["meets_fraction_of_matmul"]) == (0.85, False)
    behind = compare.summarize(_records("cpu", 3578.0, 5727.0, 5848.0, 0.16), "lstm", 64)
    assert behind["meets_ratio"] is False and behind["target_fraction_of_matmul"] is None  # no ceiling target
    assert compare.summarize(_records("cpu", 7.7, 6.9, 7.1, 0.29), "stgcn", 16)["target_fraction_of_matmul"] == 0.70
    assert compare.summarize(_records("cpu", 196.0, 100.0, 196.0, 0.5), "restcn", 64)["meets_ratio"] is False  # a tie


def test_gpu_targets_are_twice_torch_and_half_the_bf16_rate():
    s = compare.summarize(_records("gpu", 3000.0, 1000.0, 1600.0, 0.55), "stgcn", 64)
    assert (s["platform"], s["target_ratio"], s["meets_ratio"]) == ("gpu", 2.0, False)  # 1.875x
    assert (s["target_fraction_of_matmul"], s["meets_fraction_of_matmul"]) == (0.5, True)
    assert compare.summarize(_records("gpu", 3200.0, 1000.0, 1600.0, 0.4), "lstm", 64)["meets_ratio"] is True


def test_without_a_torch_result_there_is_no_ratio_and_the_errors_are_kept():
    records = [{"impl": "jax", "samples_per_s": 10.0}, {"impl": "torch-eager", "error": "exit 1"}]
    s = compare.summarize(records, "lstm", 8)
    assert s["ratio"] is None and s["meets_ratio"] is None and s["errors"] == {"torch-eager": "exit 1"}


def test_gpu_check_refuses_an_unknown_model_before_running_anything(capsys):
    with pytest.raises(SystemExit) as e:
        gpu_check.main(["--models", "restcn,resnet"])
    assert e.value.code == 2 and "resnet" in capsys.readouterr().err
