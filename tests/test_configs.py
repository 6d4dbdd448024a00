"""experiments.configs: flag defaults that depend on the dataset (T from the manifest's info.frames)."""

from __future__ import annotations

import argparse
import json
import shutil

import pytest

from experiments import configs
from experiments import train as train_cli
from jaxgest import synthetic


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return p.parse_args(list(argv))


def test_default_frames_rules():
    assert configs.default_frames({"info": {"frames": 77}}, False)[0] == 77
    assert configs.default_frames({"info": {"frames": [40, 128]}}, False)[0] == 128  # pad to the longest
    assert configs.default_frames({"info": {"frames": [40, 128]}}, True)[0] == 128
    assert configs.default_frames({"info": {}}, True)[0] == 128
    assert configs.default_frames({"info": {}}, False)[0] == 300
    assert configs.default_frames({}, False)[0] == 300
    for junk in ("64", [128, 40], [0, 5], 0, 1.5, True, None):  # not a usable hint: the fallback
        assert configs.default_frames({"info": {"frames": junk}}, False) == configs.default_frames({}, False)


def test_a_written_synthetic_set_gets_its_own_T(tmp_path, tiny_dataset, capsys):
    synthetic.write_dataset(tmp_path / "syn", num_samples=9, progress=False)
    cfg = configs.build(_args("--data", str(tmp_path / "syn"))).train
    assert cfg.frames == synthetic.MAX_FRAMES == 128
    assert "T = 128 frames (the longest of the manifest's info.frames [40, 128])" in capsys.readouterr().err
    cfg = configs.build(_args("--data", str(tmp_path / "syn"), "--frames", "20")).train
    assert cfg.frames == 20 and "T = 20 frames (--frames)" in capsys.readouterr().err
    cfg = configs.build(_args("--data", str(tiny_dataset))).train  # no hint in its manifest: real-data default
    assert cfg.frames == 300
    with pytest.raises(configs.FlagError, match="--frames must be >= 1"):
        configs.build(_args("--data", str(tiny_dataset), "--frames", "0"))


def test_host_devices_imply_data_parallel(tiny_dataset):
    assert not configs.build(_args("--data", str(tiny_dataset))).train.data_parallel
    assert configs.build(_args("--data", str(tiny_dataset), "--host_devices", "2")).train.data_parallel


@pytest.mark.filterwarnings("ignore:jaxgest.cpu.configure")  # in-process CLI: JAX already started
def test_train_cli_records_the_chosen_T(tmp_path, tiny_dataset, capsys):
    data = tmp_path / "hinted"
    shutil.copytree(tiny_dataset, data)
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["info"]["frames"] = 12
    (data / "manifest.json").write_text(json.dumps(manifest))
    train_cli.main(["--data", str(data), "--model", "lstm", "--stream", "x3d", "--hidden", "4", "--steps", "2",
                    "--batch_size", "4", "--eval_every", "2", "--workdir", str(tmp_path / "run"), "--no_progress"])
    assert "T = 12 frames (the manifest's info.frames)" in capsys.readouterr().err
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["train_config"]["frames"] == 12


def test_every_shared_flag_has_help_that_names_its_default():
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    for action in p._actions:
        if action.dest == "help":
            continue
        assert action.help, action.option_strings
        if action.default not in (None, False):  # store_true flags are off unless given
            assert "default" in action.help, (action.option_strings, action.help)
    p.format_help()  # every %(default)s expands


def test_the_lstm_defaults_to_one_device_per_core(monkeypatch):
    from jaxgest import cpu

    monkeypatch.setattr(cpu, "devices_per_core", lambda batch, cores=None: 2 if batch % 2 == 0 else 1)
    assert configs.host_devices(_args("--model", "lstm")) == 2  # the fastest measured CPU layout for it
    assert configs.host_devices(_args("--model", "lstm", "--batch_size", "63")) == 1  # the batch must divide
    assert configs.host_devices(_args("--model", "restcn")) == 1  # the convolution nets lose 1-8% with it
    assert configs.host_devices(_args("--model", "lstm", "--host_devices", "1")) == 1  # the user's value wins
    with pytest.raises(SystemExit):  # refused at parse time, naming the flag
        _args("--host_devices", "0")
