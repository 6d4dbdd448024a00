"""experiments.configs: flag defaults that depend on the dataset (T from the manifest's info.frames)."""

from __future__ import annotations

import argparse
import json
import shutil

import pytest

from experiments import config_file, configs, settings
from experiments import train as train_cli
from jaxgest.data import synthetic


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return p.parse_args(list(argv))


def test_default_frames_rules():
    assert configs.default_frames({"info": {"frames": 77}})[0] == 77
    assert configs.default_frames({"info": {"frames": [40, 128]}})[0] == 128  # pad to the longest
    assert configs.default_frames({"info": {}})[0] == configs.TrainConfig.frames == 300
    assert configs.default_frames({})[0] == 300
    for junk in ("64", [128, 40], [0, 5], 0, 1.5, True, None):  # not a usable hint: the fallback
        assert configs.default_frames({"info": {"frames": junk}}) == configs.default_frames({})


def test_the_builtin_synthetic_set_states_its_own_T():
    assert configs.default_frames({"info": synthetic._info()})[0] == synthetic.MAX_FRAMES


# --------------------------------------------------------------------------- one source per setting

# a model's own flags that need a value to build on the tiny dataset (its 4 joints are no known layout)
BUILD_ON_TINY = {"lstm": ["--stream", "x3d"], "stgcn": ["--graph_parents", "0,0,1,2"]}


@pytest.mark.parametrize("recipe", sorted(settings.RECIPES))
@pytest.mark.parametrize("model", configs.models.names())
def test_what_help_states_is_what_a_run_gets(tiny_dataset, model, recipe, capsys):
    """--help's defaults come from settings.value; the run built without the flags has exactly those values."""
    args = _args("--data", str(tiny_dataset), "--model", model, "--recipe", recipe, *BUILD_ON_TINY.get(model, []))
    exp = configs.build(args)
    manifest = json.loads((tiny_dataset / "manifest.json").read_text())
    dims = {manifest["streams"][s]["shape"][-1] for s in exp.data.streams}
    for flag in settings.TRAIN_FIELDS:
        stated = settings.value(flag, recipe, model)
        if flag == "augment":  # 'default' names the ops of the run's stream kinds
            assert exp.train.augment.ops == configs.augment_ops(stated, dims), (flag, stated)
        elif flag == "refit":
            assert stated in ("auto", "on", "off"), stated  # decided by the budget: test_budget_rule
        else:
            got = getattr(exp.train, flag)
            assert settings.AS_FLAG.get(flag, lambda v: v)(got) == stated, (flag, got, stated)
    for flag, field in settings.DATA_FIELDS.items():
        assert getattr(exp.data, field) == settings.value(flag, recipe, model), flag
    for flag, field in settings.AUGMENT_FIELDS.items():
        assert settings.AS_FLAG[flag](getattr(exp.train.augment, field)) == settings.value(flag, recipe, model), flag
    options = configs.model_options(settings.apply_recipe(args))
    for flag in configs.models.spec(model).FLAGS:
        if flag.option not in BUILD_ON_TINY.get(model, []):
            assert options[flag.name] == settings.value(flag.name, recipe, model), flag.name
    if recipe == "thesis":  # a fixed budget: TrainConfig's
        assert (exp.train.steps, exp.train.batch_size, exp.train.warmup_steps) == (800, 64, 0)


def test_recipes_name_only_settings_that_they_can_set():
    """A recipe's key is a setting of its model (one name per setting: learning_rate, not lr) whose flag is
    unset by default: a flag with a default of its own would silently keep it."""
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    defaults = {a.dest: a.default for a in p._actions}
    for model in configs.models.names():
        own = {f.name for f in configs.models.spec(model).FLAGS}
        for name in settings.RECIPES:
            for key in settings.recipe(name, model):
                assert key in {*settings.DATA_FIELDS, *settings.TRAIN_FIELDS, *settings.BUDGET_FLAGS, *own}, (
                    model,
                    key,
                )
                assert key in own or defaults[key] is None, (model, key, defaults[key])


def test_every_setting_help_states_its_default_from_the_one_source():
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    names = {*settings.DATA_FIELDS, *settings.TRAIN_FIELDS, *settings.AUGMENT_FIELDS, *settings.BUDGET_FLAGS}
    checked = set()
    for action in p._actions:
        if action.dest in names - {"val_split"} and action.help and "(default:" in action.help:  # val_split: its
            # None says what it means
            assert action.help.endswith(f"(default: {settings.default_help(action.dest)})"), action.help
            checked.add(action.dest)
        for word in ("recipe default", "default per model", "thesis 0", "thesis 64"):  # the hand-written forms
            assert word not in (action.help or ""), (action.option_strings, action.help)
    assert names - checked <= {"body_rotate", "align_3d", "val_split"}, names - checked  # defaults said otherwise
    assert settings.default_text("learning_rate") == "hallucination, lstm 0.001; restcn 0.01; stgcn 0.1"
    assert settings.default_text("center") == "sample (recipe thesis: none)"
    assert settings.default_text("warmup_steps") == "5% of the steps (recipe thesis: 0)"


def test_the_learning_rate_has_one_name():
    args = _args("--lr", "0.2")
    assert args.learning_rate == 0.2 and not hasattr(args, "lr")
    assert _args("--learning_rate", "0.3").learning_rate == 0.3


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


@pytest.mark.filterwarnings("ignore:jaxgest.devices.cpu.configure")  # in-process CLI: JAX already started
def test_train_cli_records_the_chosen_T(tmp_path, tiny_dataset, capsys):
    data = tmp_path / "hinted"
    shutil.copytree(tiny_dataset, data)
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["info"]["frames"] = 12
    (data / "manifest.json").write_text(json.dumps(manifest))
    train_cli.main(
        [
            "--data",
            str(data),
            "--model",
            "lstm",
            "--stream",
            "x3d",
            "--hidden",
            "4",
            "--steps",
            "2",
            "--batch_size",
            "4",
            "--eval_every",
            "2",
            "--workdir",
            str(tmp_path / "run"),
            "--no_progress",
        ]
    )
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


def test_every_model_defaults_to_one_device(monkeypatch):
    from jaxgest.devices import cpu

    monkeypatch.setattr(cpu, "devices_per_core", lambda batch, cores=None: 2 if batch % 2 == 0 else 1)
    # one device per core aborts the LSTM beside other work (XLA's all-reduce rendezvous) and is slower there
    assert configs.host_devices(_args("--model", "lstm")) == 1
    assert configs.host_devices(_args("--model", "restcn")) == 1  # the convolution nets lose 1-8% with it
    assert configs.host_devices(_args("--model", "lstm", "--host_devices", "2")) == 2  # the user's value wins
    with pytest.raises(SystemExit):  # refused at parse time, naming the flag
        _args("--host_devices", "0")


# --------------------------------------------------------------------------- --config: a run's or a file's flags


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.train")
    p.add_argument("--workdir", default=None)
    configs.add_flags(p)
    return p


def _record(exp: configs.Experiment) -> dict:
    """The sections of run.json that jaxgest.training.loop.run_record writes and --config reads."""
    import jax

    from jaxgest import serialize as record

    return {
        "task": exp.task.name,
        "model_config": record.jsonable(exp.task.config),
        "train_config": record.jsonable(exp.train),
        "data_config": record.jsonable(exp.data),
        "weights": record.jsonable(jax.device_get(exp.task.weights)),
        "classes": ["c0", "c1", "c2"],
        "normalizers": {},
    }


def _same(a: configs.Experiment, b: configs.Experiment) -> bool:
    return _record(a) == _record(b)


def _from_config(path, *argv: str) -> configs.Experiment:
    return configs.build(config_file.parse_args(_parser(), ["--config", str(path), *argv]))


@pytest.mark.parametrize(
    "flags",
    [
        (
            "--stream",
            "x2d",
            "--dropout",
            "0.3",
            "--l1",
            "0",
            "--seed",
            "3",
            "--augment",
            "rotate,flip",
            "--layout",
            "NTU25",
            "--center",
            "frame",
            "--lr",
            "0.05",
            "--decay_steps",
            "5,9",
            "--schedule",
            "step",
            "--clip_norm",
            "2",
            "--split_residual",
            "--test_clips",
            "4",
            "--crop",
            "uniform",
        ),
        (
            "--recipe",
            "thesis",
            "--val_split",
            "test",
            "--epochs",
            "2",
            "--batch_size",
            "8",
            "--plateau_patience_epochs",
            "1.5",
        ),
        (
            "--model",
            "lstm",
            "--stream",
            "x3d",
            "--hidden",
            "8",
            "--layers",
            "2",
            "--frames",
            "12",
            "--host_devices",
            "2",
            "--up_bone",
            "0,1",
            "--side_bone",
            "1,2",
            "--scale_bone",
            "0,2",
            "--root",
            "0",
            "--body_rotate",
            "--no_body_scale",
        ),
        (
            "--model",
            "stgcn",
            "--graph_parents",
            "0,0,1,1",
            "--align_3d",
            "--weight_decay",
            "0",
            "--val_fraction",
            "0.3",
            "--val_by",
            "class",
            "--val_seed",
            "4",
            "--warmup_steps",
            "3",
        ),
        (
            "--model",
            "hallucination",
            "--stream",
            "x2d,x3d",
            "--loss_weights",
            "a=10,p=1",
            "--hal_reduction",
            "sum",
            "--augment",
            "rotate,scale",
            "--augment_pairing",
            "independent",
            "--freeze",
            "net3d",
            "--optimizer",
            "adamw",
            "--eval_every",
            "3",
            "--log_every",
            "2",
        ),
    ],
)
def test_a_run_repeated_from_its_run_json_has_the_same_configs(tiny_dataset, tmp_path, flags):
    exp = configs.build(_parser().parse_args(["--data", str(tiny_dataset), *flags]))
    (tmp_path / "run.json").write_text(json.dumps(_record(exp)))
    assert _same(_from_config(tmp_path, "--workdir", str(tmp_path / "again")), exp)  # RUN_DIR
    assert _same(_from_config(tmp_path / "run.json"), exp)  # or its run.json


def test_a_command_line_flag_changes_only_its_field(tiny_dataset, tmp_path):
    exp = configs.build(_parser().parse_args(["--data", str(tiny_dataset), "--steps", "5", "--dropout", "0.3"]))
    (tmp_path / "run.json").write_text(json.dumps(_record(exp)))
    base = _record(exp)
    seed = _record(_from_config(tmp_path, "--seed", "7"))
    assert seed["train_config"] == {**base["train_config"], "seed": 7} and {**seed, "train_config": None} == {
        **base,
        "train_config": None,
    }
    dropout = _record(_from_config(tmp_path, "--dropout", "0.1"))
    assert dropout == {**base, "model_config": {**base["model_config"], "dropout": 0.1}}
    stream = _record(_from_config(tmp_path, "--stream", "x2d"))
    assert stream == {**base, "data_config": {**base["data_config"], "streams": ["x2d"]}}
    epochs = _from_config(tmp_path, "--epochs", "1")  # --epochs replaces the run's --steps
    assert epochs.train.steps == 1 and epochs.train.seed == exp.train.seed
    lstm = _from_config(
        tmp_path, "--model", "lstm", "--stream", "x3d", "--host_devices", "1"
    )  # the run's restcn flags drop
    # the LSTM's recipe dropout (0.5), not the file's 0.3
    assert lstm.task.name == "lstm" and lstm.data == exp.data and lstm.task.config.dropout == 0.5


def test_a_plain_json_config_file_gives_flags_and_the_command_line_wins(tiny_dataset, tmp_path):
    path = tmp_path / "lstm.json"
    path.write_text(
        json.dumps(
            {
                "model": "lstm",
                "data": str(tiny_dataset),
                "stream": "x3d",
                "hidden": 8,
                "steps": 3,
                "standardize": False,
                "body_rotate": True,
                "freeze": None,
                "lr": 0.0001,
            }
        )
    )
    exp = _from_config(path, "--hidden", "16", "--host_devices", "1")
    assert exp.task.config.hidden == 16 and exp.train.steps == 3 and exp.train.learning_rate == 1e-4
    assert not exp.data.standardize and exp.data.rotate


@pytest.mark.parametrize(
    "content, match",
    [
        (None, "no such file"),
        ("{not json", "not a readable JSON file"),
        ("[1, 2]", "expected a JSON object"),
        ('{"bogus": 1}', "'bogus' is not a flag of python -m experiments.train"),
        ('{"steps": "many"}', "argument --steps: must be an integer >= 1, got 'many'"),
        ('{"steps": 0}', "--steps"),
        ('{"model": "ctrgcn"}', "argument --model: invalid choice"),
        ('{"standardize": "yes"}', "'standardize' is a switch"),
        ('{"task": "ctrgcn", "train_config": {}, "data_config": {}, "model_config": {}}', "unknown model 'ctrgcn'"),
        (
            '{"task": "restcn", "train_config": {"momentum": 0.5}, "data_config": {"path": "d", "streams": ["x3d"], '
            '"train_split": "train", "test_split": "test"}, "model_config": {}, "weights": {"l1": 0}}',
            "momentum=0.5",
        ),
        (
            '{"task": "restcn", "train_config": {"bogus": 1}, "data_config": {"path": "d", "streams": ["x3d"], '
            '"train_split": "train", "test_split": "test"}, "model_config": {}}',
            "unknown fields ['bogus']",
        ),
        ('{"task": "restcn", "train_config": {}, "data_config": {}, "model_config": {}}', "not a complete run record"),
    ],
)
def test_an_unreadable_or_invalid_config_file_is_a_user_error_naming_it(tmp_path, content, match):
    path = tmp_path / "cfg.json"
    if content is not None:
        path.write_text(content)
    with pytest.raises(config_file.ConfigError, match=f"--config {path}") as e:
        config_file.config_argv(_parser(), str(path), [])
    assert match in str(e.value)
    with pytest.raises(SystemExit, match=f"^error: --config {path}"):  # the CLI: one line, exit status 1
        train_cli.main(["--config", str(path)])


def test_a_repeated_run_needs_its_own_workdir(tiny_dataset, tmp_path):
    run = tmp_path / "runs" / "restcn-x3d-train-s0"
    run.mkdir(parents=True)
    exp = configs.build(_parser().parse_args(["--data", str(tiny_dataset), "--steps", "2"]))
    (run / "run.json").write_text(json.dumps(_record(exp)))
    args = config_file.parse_args(_parser(), ["--config", str(run)])
    with pytest.raises(configs.FlagError, match="pass --workdir for the new run"):
        config_file.check_workdir(args, str(run))
    config_file.check_workdir(args, str(tmp_path / "other"))  # another directory is fine
    config_file.check_workdir(
        config_file.parse_args(_parser(), ["--config", str(run), "--workdir", str(run)]), str(run)
    )  # resume


def test_every_config_field_is_a_flag_or_refused(tiny_dataset):
    """A field added to DataConfig or TrainConfig must get a flag in flags_from_record (or join NON_FLAG_FIELDS)."""
    import dataclasses

    record = _record(configs.build(_parser().parse_args(["--data", str(tiny_dataset)])))
    flags = config_file.flags_from_record(record, "run.json")
    other = {
        "root": 1,
        "layout": "NTU25",
        "val_split": "test",
        "up_bone": [0, 1],
        "side_bone": [0, 1],
        "scale_bone": [0, 1],
        "parents": [0, 0, 1],
    }

    def changed(value, name):
        if value is None:
            return other[name]
        if isinstance(value, bool):
            return not value
        if isinstance(value, (int, float)):
            return value + 1
        if isinstance(value, str):
            return {
                "center": "frame",
                "val_by": "class",
                "optimizer": "adam",
                "schedule": "step",
                "crop": "start",
                "modality": "bone",
            }.get(name, value + "x")
        if isinstance(value, list):
            return [*value, 3] if name == "decay_steps" else [*value, "x2d"]
        raise AssertionError(name)

    for section in ("data_config", "train_config"):
        for name, value in record[section].items():
            if name == "augment":
                continue
            again = {**record, section: {**record[section], name: changed(value, name)}}
            if name in config_file.NON_FLAG_FIELDS:
                with pytest.raises(config_file.ConfigError, match=name):
                    config_file.flags_from_record(again, "run.json")
            else:
                assert config_file.flags_from_record(again, "run.json") != flags, (section, name)
    augment = record["train_config"]["augment"]
    for name in (f.name for f in dataclasses.fields(configs.TrainConfig().augment)):
        again = {
            **record,
            "train_config": {
                **record["train_config"],
                "augment": {**augment, name: changed(augment[name], name) if name != "ops" else ["flip"]},
            },
        }
        if name == "ops":
            assert config_file.flags_from_record(again, "run.json")["augment"] == "flip"
        elif name == "paired":
            assert config_file.flags_from_record(again, "run.json")["augment_pairing"] == "independent"
        else:
            with pytest.raises(config_file.ConfigError, match="augment ranges"):
                config_file.flags_from_record(again, "run.json")


@pytest.mark.filterwarnings("ignore:jaxgest.devices.cpu.configure")  # in-process CLI: JAX already started
def test_train_cli_repeats_a_finished_run_from_its_directory(tmp_path, tiny_dataset, capsys):
    from jaxgest import serialize as record
    from jaxgest.runs import checkpoint

    first = tmp_path / "first"
    train_cli.main(
        [
            "--data",
            str(tiny_dataset),
            "--model",
            "lstm",
            "--stream",
            "x3d",
            "--hidden",
            "4",
            "--steps",
            "2",
            "--batch_size",
            "4",
            "--eval_every",
            "2",
            "--frames",
            "8",
            "--workdir",
            str(first),
        ]
    )
    bar = capsys.readouterr().err
    assert "batch loss=" in bar and "batch acc=" in bar  # the bar says whose values it shows: the last logged batch's
    again = tmp_path / "again"
    train_cli.main(["--config", str(first), "--seed", "1", "--workdir", str(again), "--no_progress"])
    a, b = checkpoint.read_run(first), checkpoint.read_run(again)

    def floats(tree):
        if isinstance(tree, dict):
            tree = list(tree.values())
        return (
            [tree]
            if isinstance(tree, float)
            else [x for v in tree for x in floats(v)]
            if isinstance(tree, list)
            else []
        )

    written = floats(a) + floats([json.loads(line) for line in (first / "metrics.jsonl").read_text().splitlines()])
    assert written and all(
        v == record.short_float(v) for v in written
    )  # no float32 noise: 1e-4, not 9.999999747378752e-05
    assert b["train_config"] == {**a["train_config"], "seed": 1}
    assert {k: b[k] for k in ("task", "model_config", "data_config", "weights")} == {
        k: a[k] for k in ("task", "model_config", "data_config", "weights")
    }


def test_a_sweep_repeats_from_its_sweep_json(tiny_dataset, tmp_path):
    def sweep_parser():
        p = argparse.ArgumentParser(prog="python -m experiments.sweep")
        p.add_argument("--workdir", default=None)
        p.add_argument("--grid", action="append", default=[])
        p.add_argument("--setting", action="append", default=[])
        configs.add_flags(p)
        return p

    exp = configs.build(_parser().parse_args(["--data", str(tiny_dataset), "--steps", "3"]))
    (tmp_path / "sweep.json").write_text(json.dumps({**_record(exp), "settings": [{"l1": 0.0}, {"l1": 0.001}]}))
    args = config_file.parse_args(sweep_parser(), ["--config", str(tmp_path)])
    assert args.setting == ["l1=0.0", "l1=0.001"] and args.grid == [] and args.steps == 3
    assert (
        config_file.parse_args(sweep_parser(), ["--config", str(tmp_path), "--grid", "l1=0,1"]).setting == []
    )  # --grid replaces them
    assert _same(_from_config(tmp_path / "sweep.json"), exp)  # experiments.train: the sweep's run, without its settings


def test_a_named_layout_picks_the_graph_of_a_graph_model(tmp_path):
    """25 2D points named BODY_25 get OpenPose's graph, not NTU-25's (the joint count alone would say NTU-25)."""
    import numpy as np

    from jaxgest.data import shards

    writer = shards.DatasetWriter(
        tmp_path / "op",
        name="op",
        classes=["a", "b"],
        streams={"x": shards.StreamSpec((1, 25, 2))},
        fingerprint={"t": 1},
    )
    rng = np.random.default_rng(0)
    sample = lambda i: shards.Sample(f"s{i}", i % 2, {"x": rng.normal(size=(9, 1, 25, 2)).astype(np.float32)}, {})  # noqa: E731
    shards.convert(
        list(range(8)),
        sample,
        writer,
        splits=lambda r: {"train": [x["id"] for x in r[:6]], "test": [x["id"] for x in r[6:]]},
        item_id=lambda i: f"s{i}",
        shard_size=8,
        progress=False,
    )
    build = lambda *flags: configs.build(_args("--data", str(tmp_path / "op"), "--model", "stgcn", *flags)).task.config  # noqa: E731
    assert build("--layout", "BODY_25").graph == "BODY_25"  # one vocabulary: the layout is the graph
    assert build().graph == "NTU25"  # nothing named: by the joint count
    assert build("--layout", "BODY_25", "--graph", "NTU25").graph == "NTU25"  # a graph given wins
    assert build("--graph", "ntu25").graph == "NTU25"  # a former graph name (an older run.json's) is read
    manifest = {"streams": {"x": {"layout": "BODY_25"}}, "info": {"layout": "NTU25"}}
    assert configs.named_graph(None, manifest, "x") == "BODY_25"  # the stream's hint before the dataset's
    assert configs.named_graph(None, {"streams": {"x": {}}, "info": {"layout": {"x": "MSR20"}}}, "x") == "MSR20"
    assert configs.named_graph(None, {"streams": {"x": {}}}, "x") is None
    assert configs.named_graph("HAND21", manifest, "x") == "HAND21"  # every layout has its graph
