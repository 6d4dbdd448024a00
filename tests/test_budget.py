"""The budget rule (batch, steps with a floor, warmup, early stop), the early stop in the loop and the refit."""

import argparse
import dataclasses
import json
import math

from experiments import configs
from jaxgest.data import pipeline as data
from jaxgest.models import res_tcn
from jaxgest.training import config as tc
from jaxgest.training import loop as train

TINY = res_tcn.ResTCNConfig(num_classes=3, stem_filters=8, units=((8, 1), (16, 2)))


def test_the_rule_from_50_to_50000_clips():
    assert [tc.rule_batch(n) for n in (10, 48, 66, 231, 990, 50_000)] == [16, 16, 16, 32, 64, 64]
    small = tc.budget_rule(48)  # 3 clips a class of 20 classes, less the carved validation
    assert (small.batch_size, small.steps_per_epoch, small.steps, small.warmup_steps) == (16, 3, 1500, 75)
    assert small.early_stop_patience == 600  # 3 evaluations of 200 steps > 20% of 1500
    quick = tc.budget_rule(990)  # the synthetic quick start: 110 epochs at batch 64, above the floor
    assert (quick.batch_size, quick.steps, quick.warmup_steps) == (64, 1702, 85)
    big = tc.budget_rule(50_000)
    assert big.steps == math.ceil(110 * 50_000 / 64) and big.early_stop_patience == math.ceil(0.2 * big.steps)
    assert big.warmup_steps < big.steps / 10  # never most of it
    given = tc.budget_rule(48, steps=300, batch_size=8, warmup_steps=0, early_stop=False)
    assert (given.steps, given.batch_size, given.warmup_steps, given.early_stop_patience) == (300, 8, 0, 0)


def _build(capsys, *argv):
    p = argparse.ArgumentParser()
    configs.add_flags(p)
    exp = configs.build(p.parse_args(list(argv)))
    return exp, [line for line in capsys.readouterr().err.splitlines() if line.startswith("budget:")]


def test_a_run_prints_its_budget_and_given_flags_win(tiny_dataset, capsys):
    exp, (line,) = _build(capsys, "--data", str(tiny_dataset))
    assert line.startswith("budget: 1,500 steps = max(110 epochs x 16 clips / batch 16 = 110, floor 1,500); batch 16 ")
    assert "warmup 75" in line and "early stop after 600 steps" in line and "refit on all 24 training clips" in line
    assert exp.budget["steps"] == 1500 and exp.budget["train_samples"] == 16 and exp.budget["why"] == line
    exp, (line,) = _build(
        capsys,
        "--data",
        str(tiny_dataset),
        "--steps",
        "7",
        "--batch_size",
        "8",
        "--warmup_steps",
        "2",
        "--refit",
        "off",
        "--early_stop_patience",
        "0",
    )
    assert (exp.train.steps, exp.train.batch_size, exp.train.warmup_steps, exp.train.refit) == (7, 8, 2, False)
    assert "7 steps (--steps)" in line and "batch 8 (--batch_size)" in line and "no early stop" in line
    exp, _ = _build(capsys, "--data", str(tiny_dataset), "--epochs", "2")
    assert exp.train.steps == 2  # a given --epochs: 2 epochs of 16 clips at batch 16, no floor
    exp, _ = _build(capsys, "--data", str(tiny_dataset), "--epochs", "2", "--min_steps", "40")
    assert exp.train.steps == 40
    exp, (line,) = _build(capsys, "--data", str(tiny_dataset), "--val_split", "test")
    assert exp.train.early_stop_patience == 0 and not exp.train.refit  # no held-out validation: nothing to stop on
    exp, (line,) = _build(capsys, "--data", str(tiny_dataset), "--recipe", "thesis")
    assert (exp.train.steps, exp.train.batch_size, exp.train.warmup_steps) == (800, 64, 0)
    assert "(recipe thesis)" in line


def test_plateau_means_no_gain_of_accuracy_or_loss_for_the_patience():
    evals = [(100, 0.5, 2.0), (200, 0.6, 1.9), (300, 0.6, 1.95), (400, 0.55, 1.91)]
    assert not train.plateaued(evals, 300) and train.plateaued(evals, 200)
    assert not train.plateaued(evals + [(500, 0.6, 1.85)], 200)  # the loss improved at 500
    assert not train.plateaued(evals, 0) and not train.plateaued([], 100)


RULES = train.LoopRules(steps=10, log_every=3, eval_every=2, primary="p", patience=4, keep_best=True)


def _val(acc, loss):
    return {"loss": loss, "samples": 8, "accuracy/p": acc}


def test_the_loop_logs_and_evaluates_at_its_intervals_and_its_last_step():
    assert [d for d in range(1, 11) if RULES.logs_at(d)] == [3, 6, 9, 10]
    assert [d for d in range(1, 11) if RULES.evaluates_at(d)] == [2, 4, 6, 8, 10]


def test_after_evaluation_keeps_the_best_and_stops_on_a_plateau():
    loop = train.resumed_loop(0, [], None, None, RULES)
    assert loop == train.LoopState(step=0) and loop.stopped_at is None
    bests, stops = [], []
    for step, acc, loss in [(2, 0.5, 2.0), (4, 0.7, 1.5), (6, 0.6, 1.6), (8, 0.7, 1.55)]:
        before = loop
        loop = train.after_evaluation(dataclasses.replace(loop, step=step), [_val(acc, loss)], RULES)
        assert before.history == () or loop.history[:-1] == before.history  # a value: the old one is unchanged
        bests.append(loop.best["step"] if loop.new_best else None)
        stops.append(loop.stopped_at)
    assert bests == [2, 4, None, None]  # a tie (0.7 at 8) is no new best
    assert loop.best == {"step": 4, "val_accuracy": 0.7, "val_loss": 1.5} and loop.val == (_val(0.7, 1.55),)
    assert stops == [None, None, None, 8]  # no gain since 4: patience 4 reached at 8
    last = train.after_evaluation(dataclasses.replace(loop, step=10), [_val(0.1, 9.0)], RULES)
    assert last.stopped_at is None  # the last step is no early stop
    off = dataclasses.replace(RULES, patience=0, keep_best=False)  # a sweep: neither
    swept = train.after_evaluation(
        train.LoopState(step=2, diverged=(None, None)), [_val(0.5, 2.0), _val(0.4, 2.1)], off
    )
    assert swept.history == () and swept.best is None and not swept.new_best and swept.stopped_at is None


def test_a_resumed_loop_that_had_plateaued_stops_at_once():
    history = [(2, 0.5, 2.0), (4, 0.4, 2.1), (6, 0.4, 2.2)]
    best = {"step": 2, "val_accuracy": 0.5, "val_loss": 2.0}
    loop = train.resumed_loop(6, history, best, None, RULES)
    assert loop.stopped_at == 6 and loop.best == best and loop.history == tuple(history)
    assert train.resumed_loop(6, history[:2], best, None, RULES).stopped_at is None
    assert train.resumed_loop(10, history + [(8, 0.1, 3.0)], best, None, RULES).stopped_at is None  # it had ended


def test_best_choice_and_divergence_are_values():
    assert train.best_choice(None, 2, _val(0.5, 2.0), "p") == {"step": 2, "val_accuracy": 0.5, "val_loss": 2.0}
    best = {"step": 2, "val_accuracy": 0.5, "val_loss": 2.0}
    assert train.best_choice(best, 4, _val(0.5, 1.0), "p") is best  # accuracy decides, not the loss
    assert train.best_choice(best, 4, _val(float("nan"), 1.0), "p") is best
    assert train.best_choice(best, 4, {"loss": 1.0}, "p") is best  # no primary accuracy: no choice
    assert train.diverged_after((None, None, 3), [1.0, float("nan"), float("inf")], 7) == (None, 7, 3)
    assert train.diverged_after((None,), 1.0, 7) == (None,) and train.diverged_after((None,), float("inf"), 7) == (7,)
    loop = train.LoopState(step=4, diverged=(None, None))
    after = train.after_evaluation(loop, [_val(0.5, float("nan")), _val(0.5, 1.0)], RULES)
    assert after.diverged == (4, None) and loop.diverged == (None, None)


def _run(dataset, workdir, steps=12, **kw):
    cfg = tc.TrainConfig(steps=steps, batch_size=4, frames=16, eval_every=2, log_every=2, schedule="cosine", **kw)
    dc = data.DataConfig(str(dataset), ("x3d",), "train", "test", val_fraction=0.34)
    return train.train_and_evaluate(res_tcn.task(TINY, "x3d"), dc, cfg, workdir, progress=False)


def test_an_early_stop_ends_on_the_best_checkpoint_and_a_rerun_stops_there_too(tiny_dataset, tmp_path, monkeypatch):
    real = train.plateaued
    monkeypatch.setattr(train, "plateaued", lambda evals, patience: bool(evals) and evals[-1][0] >= 6)
    first = _run(tiny_dataset, tmp_path / "run", early_stop_patience=4)
    assert first["early_stop"]["step"] == 6 and first["steps"] == first["best_val"]["step"] <= 6
    events = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [e["step"] for e in events if e["event"] == "early_stop"] == [6]
    again = _run(tiny_dataset, tmp_path / "run", early_stop_patience=4)  # resumes at 6, which stops at once
    assert again["resumed_from"] == 6 and again["params_sha256"] == first["params_sha256"]
    monkeypatch.setattr(train, "plateaued", real)
    off = _run(tiny_dataset, tmp_path / "off")
    assert off["early_stop"] is None and off["steps"] == 12


def test_refit_trains_the_whole_split_for_the_selected_epochs(tiny_dataset, tmp_path):
    results = _run(tiny_dataset, tmp_path / "run", steps=8, refit=True)
    refit = results["refit"]
    assert (refit["selection_clips"], refit["validation_clips"], refit["train_clips"]) == (16, 8, 24)
    assert refit["selected_steps"] == 8 and results["steps"] == refit["steps"] == 12  # 8 steps x 24 / 16 clips
    assert results["validation"]["split"] is None and results["refit"]["selection_results"]["val_accuracy"] is not None
    assert json.loads((tmp_path / "run" / "select" / "results.json").read_text())["steps"] == 8
    record = json.loads((tmp_path / "run" / "run.json").read_text())
    assert record["data_config"]["val_fraction"] == 0.0 and record["refit"]["selected_steps"] == 8
    assert not (tmp_path / "run" / "best").exists()  # no validation left to choose a checkpoint on
    again = _run(tiny_dataset, tmp_path / "run", steps=8, refit=True)
    assert again["params_sha256"] == results["params_sha256"]
    # the selection resumed where it had ended keeps its last validation accuracy (from its metrics.jsonl)
    assert again["refit"]["selection_results"] == results["refit"]["selection_results"]


def test_an_inferred_layout_and_graph_are_named_with_how_to_name_others():
    from types import SimpleNamespace

    streams = {"x": {"shape": [None, 20, 3]}}
    ds = SimpleNamespace(manifest={"streams": streams}, streams=streams)
    args = SimpleNamespace(layout=None)
    line = configs.inferred_layout_line(args, ds.manifest, ds, "x", {"graph": "auto", "graph_parents": None})
    assert line.startswith("layout of 'x': MSR20 (taken from its 20 joints; root HipCenter; another: --layout NTU25|")
    assert line.endswith("; the graph model's graph too (another: --graph, or --graph_parents)")
    assert configs.inferred_layout_line(SimpleNamespace(layout="MSR20"), ds.manifest, ds, "x", {}) is None
    named = {"streams": {"x": {**streams["x"], "layout": "MSR20"}}}
    assert configs.inferred_layout_line(args, named, ds, "x", {}) is None
