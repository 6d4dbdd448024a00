"""The project's shape: dependencies run one way, no import cycles, a model registry, flags owned by their models."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import shutil
from pathlib import Path

import jax
import pytest

from experiments import configs, settings
from jaxgest import models
from jaxgest import serialize as record
from jaxgest.errors import UserError
from jaxgest.models.base import Flag
from jaxgest.models.task import Task

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("jaxgest", "data_prep", "experiments", "benchmarks")


def _modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _imports(name: str, path: Path, known: set[str]) -> set[str]:
    """Project modules that ``name`` imports anywhere in its file (function-level imports included)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(
                    package.split(".")[: len(package.split(".")) - node.level + 1] + ([base] if base else [])
                )
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]
        else:
            continue
        out.update(t for t in targets if t in known and t != name)
    return out


GRAPH = {n: _imports(n, p, set(_modules())) for n, p in _modules().items()}


def test_the_library_imports_no_script_or_converter_package():
    bad = {
        n: sorted(d for d in deps if d.split(".")[0] != "jaxgest")
        for n, deps in GRAPH.items()
        if n.startswith("jaxgest")
    }
    assert {n: d for n, d in bad.items() if d} == {}


def test_no_import_cycle_between_any_modules():
    index, low, stack, on_stack, cycles = {}, {}, [], set(), []

    def visit(v):  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                cycles.append(sorted(comp))

    for v in GRAPH:
        if v not in index:
            visit(v)
    assert cycles == []


# the folders of jaxgest/, bottom up: a module imports from its own folder or from folders below it
LAYERS = (
    ("jaxgest", "jaxgest.errors", "jaxgest.argtypes", "jaxgest.serialize"),  # the package's base modules
    ("jaxgest.skeleton",),  # layouts, graphs, joint features (numpy)
    ("jaxgest.devices",),  # CPU flags, the process group, the mesh
    ("jaxgest.data",),  # the shard format, reader, pipeline, synthetic set, streams
    ("jaxgest.pose",),  # the camera side (draws the synthetic set for its test videos)
    ("jaxgest.evaluation",),  # metrics, fusion (numpy)
    ("jaxgest.models",),  # the registry, specs, networks, losses
    ("jaxgest.runs",),  # a run directory: run.json, checkpoints, metrics.jsonl, plots
    ("jaxgest.training",),  # config, augmentation, steps, the loop, sweeps
    ("jaxgest.serving",),  # recognisers, export, ONNX runtime, the command filter, live loop, drone link
)
# the known knots, each an import against the order (module -> module): keep this list short and explained
UPWARD = {
    ("jaxgest.runs.checkpoint", "jaxgest.training.steps"): "restoring a TrainState needs its template (create_state)",
    ("jaxgest.models.hallucination", "jaxgest.runs.checkpoint"): "--init_2d: a stream takes a run's architecture",
}


def _layer(module: str) -> int:
    """The layer of a jaxgest module: the base modules by name, every other module by its folder."""
    for i, layer in enumerate(LAYERS):
        if module in layer or (i > 0 and module.startswith(layer[0] + ".")):
            return i
    raise AssertionError(f"{module} is in no layer of LAYERS: give it a folder")


def test_every_module_sits_in_a_folder_of_the_layers():
    for name in GRAPH:
        if name.startswith("jaxgest"):
            _layer(name)


def test_folders_import_only_their_own_and_lower_ones():
    upward = {
        (n, d)
        for n, deps in GRAPH.items()
        if n.startswith("jaxgest")
        for d in deps
        if d.startswith("jaxgest") and _layer(d) > _layer(n)
    }
    assert upward == set(UPWARD), sorted(upward - set(UPWARD))


def test_no_model_module_imports_the_training_loop():
    loop = {"jaxgest.training.loop", "jaxgest.training.sweep"}
    for name, deps in GRAPH.items():
        if name.startswith("jaxgest.models"):
            assert not deps & loop, (name, deps & loop)


SHIPPED = ("hallucination", "lstm", "restcn", "stgcn")


def test_registry_lists_the_models_and_each_has_the_interface():
    assert set(SHIPPED) <= set(models.names())  # a model added is one more (tests/test_model_contract.py adds one)
    for name in models.names():
        spec, module = models.spec(name), models.get(name)
        assert spec.NAME == module.NAME == name and module.__name__ == spec.MODULE
        assert module.FLAGS is spec.FLAGS and module.STREAMS == spec.STREAMS  # the module re-exports its spec
        assert all(isinstance(f, Flag) for f in spec.FLAGS) and len({f.name for f in spec.FLAGS}) == len(spec.FLAGS)
        options = {f.name: f.default for f in spec.FLAGS}
        task = module.build(options, num_classes=4, streams=tuple(spec.STREAMS))
        assert isinstance(task, Task) and task.name == name and task.streams == tuple(spec.STREAMS)
        rebuilt = module.config_from_dict(json.loads(json.dumps(record.jsonable(task.config))))
        assert rebuilt == task.config  # run.json round trip, nested configs and tuples included
        assert spec.TRAIN_DEFAULTS.items() <= module.train_defaults(task.config).items()  # what --help shows
        assert callable(module.predictor)  # inference (experiments.predict) on the first stream
        assert set(spec.RECIPES) <= set(settings.RECIPES), (name, spec.RECIPES)  # entries of named recipes only
        assert isinstance(spec.BACKBONE, bool) and isinstance(spec.DEVICE_PER_CORE, bool)
        if spec.EXPORT:
            assert all(callable(fn) for fn in models.exporters(name).values())
    with pytest.raises(models.UnknownModelError, match=f"registered: {', '.join(models.names())}"):
        models.get("ctrgcn")


def test_the_base_supplies_what_a_model_leaves_out():
    from jaxgest.models import base, lstm_spec, res_tcn, res_tcn_spec

    # what the shipped models leave to the base: each is the base's, not a copy of it
    assert res_tcn.train_defaults.__qualname__.startswith("_train_defaults")
    assert res_tcn.train_defaults(res_tcn.ResTCNConfig()) == {}
    assert res_tcn.config_from_dict.__qualname__.startswith("_config_from_dict")
    assert res_tcn.predictor.__qualname__.startswith("_predictor")
    assert lstm_spec.record_flags({"hidden": 8, "other": 1}, {}) == {"hidden": 8}
    assert res_tcn_spec.DEVICE_PER_CORE is False and res_tcn_spec.MODULE == "jaxgest.models.res_tcn"
    assert models.backbones() == ("restcn", "stgcn") and tuple(models.BACKBONES) == models.backbones()
    assert "restcn" in models.BACKBONES and "lstm" not in models.BACKBONES  # argparse's choices test
    with pytest.raises(AttributeError, match="has no attribute 'init_runs'"):
        res_tcn.init_runs  # noqa: B018 (an optional name the base does not supply: getattr(m, n, None) is None)
    assert set(base.SPEC_DEFAULTS).isdisjoint(base.MODULE_DEFAULTS)
    with pytest.raises(models.NoExporterError, match="no ONNX export for model 'restcn'"):
        _without_export("restcn")


def _without_export(name: str):
    spec = models.spec(name)
    saved = spec.EXPORT
    spec.EXPORT = None
    try:
        return models.exporters(name)
    finally:
        spec.EXPORT = saved


# what a spec may import: no JAX, Flax or network code, so every CLI's --help stays fast (test_console_scripts);
# the registry itself (the hallucination net's --backbone choices) and serialize (the base's config_from_dict)
# import none either
SPEC_IMPORTS = {
    "jaxgest.argtypes",
    "jaxgest.errors",
    "jaxgest.skeleton.graphs",
    "jaxgest.skeleton",
    "jaxgest.skeleton.layouts",
    "jaxgest.models.base",
    "jaxgest.models",
    "jaxgest.serialize",
    "jaxgest.devices.cpu",
}


def test_specs_import_no_network_code():
    for name in models.names():
        spec = models.REGISTRY[name]
        deps = GRAPH[spec] - {models.REGISTRY[n] for n in models.names()}  # a spec may read another spec
        assert deps <= SPEC_IMPORTS, (spec, deps - SPEC_IMPORTS)
        for dep in deps:
            assert GRAPH[dep] <= SPEC_IMPORTS, (dep, GRAPH[dep] - SPEC_IMPORTS)


def test_spec_constants_agree_with_the_code_they_stand_for():
    from experiments import sweep as sweep_cli
    from jaxgest.models import hallucination_spec, losses
    from jaxgest.training import sweep

    assert hallucination_spec.HAL_REDUCTIONS == losses.HAL_REDUCTIONS
    assert hallucination_spec.WEIGHTS == losses.LossWeights._fields
    assert sweep_cli.CONV_BATCHING == sweep.CONV_BATCHING


@pytest.mark.parametrize(
    "name, options",
    [
        ("restcn", {"dropout": 0.3, "l1": 0.0, "split_residual": True, "label_smoothing": 0.1}),
        ("lstm", {"hidden": 8, "layers": 2, "dropout": 0.25}),
        ("stgcn", {"dropout": 0.1, "graph": "BODY_25"}),
        ("stgcn", {"graph_parents": "0,0,1,1"}),
        ("hallucination", {"loss_weights": "a=10,p=1", "hal_reduction": "sum", "dropout": 0.2}),
        ("hallucination", {"backbone": "stgcn"}),
    ],
)
def test_record_flags_rebuild_the_model_config_and_weights(name, options):
    spec, module = models.spec(name), models.get(name)
    shapes = (
        {"x3d": (1, 4, 3), "x2d": (1, 4, 2)} if options.get("graph_parents") else {"x3d": (1, 25, 3), "x2d": (1, 25, 2)}
    )
    streams = tuple(spec.STREAMS) if name != "stgcn" else ("x3d",)
    build = lambda opts: module.build(
        {**{f.name: f.default for f in spec.FLAGS}, **opts}, num_classes=4, streams=streams, frame_shapes=shapes
    )
    task = build(options)
    weights = record.jsonable(jax.device_get(task.weights))
    back = spec.record_flags(json.loads(json.dumps(record.jsonable(task.config))), weights)
    assert set(back) <= {f.name for f in spec.FLAGS}
    again = build(back)
    assert again.config == task.config
    assert record.jsonable(jax.device_get(again.weights)) == weights


def _parse(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    return p.parse_args(list(argv))


@pytest.mark.parametrize(
    "model, flag", [("restcn", "--hidden=4"), ("hallucination", "--l1=0"), ("lstm", "--init_2d=runs/x")]
)
def test_a_flag_of_another_model_is_an_error_naming_both(tiny_dataset, model, flag):
    with pytest.raises(configs.FlagError, match=f"{flag.split('=')[0]} is not a flag of --model {model}"):
        configs.build(_parse("--model", model, "--data", str(tiny_dataset), flag))


def test_model_flags_take_the_models_defaults(tiny_dataset):
    assert configs.build(_parse("--data", str(tiny_dataset))).task.config.dropout == 0.5
    lstm_exp = configs.build(
        _parse(
            "--model",
            "lstm",
            "--data",
            str(tiny_dataset),
            "--stream",
            "x3d",
            "--host_devices",
            "1",
            "--recipe",
            "thesis",
        )
    )  # the default recipe gives the LSTM dropout 0.5
    assert lstm_exp.task.config.dropout == 0.0 and lstm_exp.train.optimizer == "adam"
    assert configs.build(_parse("--data", str(tiny_dataset), "--dropout", "0.2")).task.config.dropout == 0.2
    assert float(configs.build(_parse("--data", str(tiny_dataset), "--l1", "0.5")).task.weights["l1"]) == 0.5


def test_streams_are_checked_against_the_dataset(tiny_dataset, tmp_path, capsys):
    with pytest.raises(configs.FlagError, match="no stream 'bogus'; its streams: x3d, x2d"):
        configs.build(_parse("--data", str(tiny_dataset), "--stream", "bogus"))
    with pytest.raises(configs.FlagError, match="--model lstm's default streams: .* no stream 'openpose'"):
        configs.build(_parse("--model", "lstm", "--data", str(tiny_dataset)))
    one = tmp_path / "one"  # a dataset with one stream that is not the model's default: that stream is used
    shutil.copytree(tiny_dataset, one)
    manifest = json.loads((one / "manifest.json").read_text())
    manifest["streams"] = {"x2d": manifest["streams"]["x2d"]}
    (one / "manifest.json").write_text(json.dumps(manifest))
    assert configs.build(_parse("--data", str(one))).data.streams == ("x2d",)
    assert "the dataset's only one" in capsys.readouterr().err


@dataclasses.dataclass(frozen=True)
class Inner:
    units: tuple[tuple[int, int], ...] = ((1, 2),)


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = Inner()
    names: tuple[str, ...] = ()
    path: str | None = None


def test_record_round_trip_and_unknown_fields():
    value = Outer(Inner(((3, 4), (5, 6))), ("a", "b"), None)
    assert record.from_dict(Outer, json.loads(json.dumps(record.jsonable(value)))) == value
    assert record.from_dict(Outer, {}) == Outer()  # fields an older record lacks take their defaults
    with pytest.raises(record.RecordError, match=r"unknown fields \['bogus'\]"):
        record.from_dict(Outer, {"bogus": 1})


def test_cli_prints_a_user_error_as_one_line_and_lets_bugs_through(tiny_dataset, tmp_path, monkeypatch):
    from experiments import train as train_cli
    from jaxgest.training import loop as train

    with pytest.raises(SystemExit, match="^error: --stream: .* no stream 'nope'"):
        train_cli.main(
            ["--data", str(tiny_dataset), "--stream", "nope", "--workdir", str(tmp_path / "w"), "--no_progress"]
        )

    def bug(*a, **k):
        raise KeyError("a bug")

    monkeypatch.setattr(train, "train_and_evaluate", bug)
    with pytest.raises(KeyError, match="a bug"):
        train_cli.main(
            ["--data", str(tiny_dataset), "--workdir", str(tmp_path / "w"), "--no_progress", "--frames", "8"]
        )


def test_every_user_error_class_is_a_user_error():
    from jaxgest.data import reader, shards, synthetic
    from jaxgest.models import base, losses
    from jaxgest.runs import checkpoint
    from jaxgest.serving import early
    from jaxgest.serving import streaming as online
    from jaxgest.training import loop as train
    from jaxgest.training import steps, sweep

    for cls in (
        checkpoint.CheckpointMismatchError,
        checkpoint.RunDirectoryError,
        reader.DatasetError,
        early.EarlyDetectionError,
        losses.LossWeightError,
        online.RunError,
        shards.ShardError,
        steps.FreezeError,
        sweep.SweepError,
        synthetic.SyntheticError,
        train.NonFiniteLossError,
        train.ResumeMismatchError,
        base.InitRunError,
        configs.FlagError,
        record.RecordError,
        models.UnknownModelError,
    ):
        assert issubclass(cls, UserError), cls
