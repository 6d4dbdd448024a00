"""Test setup: 4 forced host CPU devices (for the data-parallel tests) and tiny shared fixtures."""

import dataclasses
import os
import shutil
import tempfile
import warnings

# Must happen before JAX initialises its backend.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

DATA = Path(__file__).parent / "data"

# The long tests (whole trainings through the CLIs, multi-process groups, exports
# compared with their runs): marked ``slow``, so ``pytest -m "not slow"`` is the quick loop while working and
# the whole suite (``pytest``) what CI runs. A test file or one test (without its parameters).
SLOW = {
    "test_distributed.py",  # every test starts a process group
    "test_interrupt.py",  # signals to training subprocesses
    "test_st_gcn.py::test_training_through_the_generic_cli_with_a_custom_graph",
    "test_st_gcn.py::test_hallucination_over_the_graph_backbone",
    "test_st_gcn.py::test_padded_frames_do_not_change_the_logits",
    "test_st_gcn.py::test_capture_gives_the_pre_pool_activation",
    "test_st_gcn.py::test_initialisation_is_pyskls",
    "test_train.py::test_resume_equals_uninterrupted_with_augmentation_and_a_schedule",
    "test_train.py::test_resume_equals_uninterrupted",
    "test_train.py::test_data_parallel_matches_single_device",
    "test_train.py::test_checkpoint_of_another_model_is_refused",
    "test_train.py::test_non_finite_loss_stops_and_keeps_last_good_checkpoint",
    "test_export_stgcn.py::test_an_exported_stgcn_run_classifies_recordings_like_the_jax_run",
    "test_export_stgcn.py::test_stgcn_graph_equals_jax_and_ignores_padding",
    "test_export_spatial.py::test_default_recipe_export_equals_the_runs_evaluation",
    "test_sweep.py::test_sweep_step_shares_common_parts_exactly",
    "test_sweep.py::test_setting_k_equals_a_single_run",
    "test_hostile.py::test_the_default_lstm_training_is_one_device_and_finishes_beside_cpu_bound_processes",
    "test_hostile.py::test_a_sharded_lstm_step_kept_two_steps_ahead_never_deadlocks_beside_cpu_bound_processes",
    "test_lstm.py::test_train_cli_path_end_to_end",
    "test_multistream.py::test_several_modalities_train_one_run_each_and_fuse_their_scores",
    "test_configs.py::test_train_cli_repeats_a_finished_run_from_its_directory",
    "test_test_clips.py::test_a_run_reports_its_clips_and_a_finished_run_re_tests_with_other_clips",
    "test_export_spatial.py::test_predict_on_a_skeleton_file_both_paths_agree",
    "test_st_gcn.py::test_whole_network_and_its_gradients_equal_the_xla_convolution_formulation",
    "test_export.py::test_exported_runs_classify_recordings_like_the_jax_runs",
    "test_configs.py::test_train_cli_records_the_chosen_T",
    "test_cpu_flags.py::test_defaults_keep_barriers_and_training_values",
    "test_model_contract.py::test_a_model_in_one_file_trains_sweeps_exports_and_predicts",
    "test_export_stgcn.py::test_one_person_and_the_ntu_graph_export",
    "test_budget.py::test_an_early_stop_ends_on_the_best_checkpoint_and_a_rerun_stops_there_too",
    # over ~2 s (loaded 2-core VM, 2026-12-24), or sharing a module fixture that trains runs: the rest is the
    # one-minute loop
    "test_export_spatial.py",  # its fixture trains five runs
    "test_early.py",
    "test_export.py",
    "test_run_outputs.py",
    "test_budget.py::test_refit_trains_the_whole_split_for_the_selected_epochs",
    "test_res_tcn.py::test_padding_does_not_change_outputs",
    "test_res_tcn.py::test_bfloat16_compute_keeps_float32_params",
    "test_augment.py::test_deterministic_in_the_key_and_different_across_steps",
    "test_augment.py::test_a_paired_2d_stream_stays_the_projection_of_its_augmented_3d_stream",
    "test_augment.py::test_padded_frames_and_absent_points_stay_zero",
    "test_augment.py::test_flip_twice_is_the_identity",
    "test_augment.py::test_crop_resize_keeps_the_mask_and_the_first_and_last_valid_frames_inside_the_sample",
    "test_hallucination.py::test_sweep_cli_over_hallucination_weights",
    "test_hallucination.py::test_frozen_stream_is_bit_for_bit_unchanged_and_no_recompilation",
    "test_hallucination.py::test_staged_training_cli_freezes_3d_and_reports_2d_only",
    "test_hallucination.py::test_stage_init_copies_the_trained_nets",
    "test_hallucination.py::test_2d_only_inference_and_export",
    "test_hallucination.py::test_padded_frames_do_not_change_the_loss",
    "test_hallucination.py::test_three_streams_and_layers",
    "test_hallucination.py::test_hallucination_loss_by_hand",
    "test_model_contract.py::test_a_registered_backbone_carries_the_hallucination_net",
    "test_online.py::test_window_mode_runs_any_model_on_a_sliding_window",
    "test_online.py::test_streaming_equals_full_sequence",
    "test_online.py::test_online_cli_on_the_real_fixture_equals_the_offline_model",
    "test_train.py::test_golden_train_step",
    "test_train.py::test_train_step_never_recompiles",
    "test_recipes.py::test_validation_is_carved_by_subject_disjoint_from_train_and_test_and_recorded",
    "test_test_clips.py::test_a_uniform_run_validates_and_tests_on_uniform_samplings",
    "test_exit_codes.py::test_a_console_script_exits_with_the_same_status",
    "test_streams.py::test_stream_dataset_trains_an_lstm_with_an_idle_class",
    "test_outputs.py::test_the_evaluation_cross_entropy_does_not_move_with_the_loss_weights",
    "test_hostile.py::test_arrays_that_would_not_fit_are_refused_from_their_headers",
    "test_configs.py::test_what_help_states_is_what_a_run_gets",
    "test_outputs.py::test_the_hallucination_cross_entropy_is_its_2d_only_prediction_s",
    "test_res_tcn.py::test_training_batch_stats_ignore_padding",
    "test_res_tcn.py::test_split_residual_option",
    "test_train.py::test_frozen_parameters_do_not_change",
    "test_lstm.py::test_train_step_one_trace_and_learns",
    "test_lstm.py::test_custom_backward_matches_autodiff",
    "test_torch_peer.py::test_stgcn_inference_logits_equal_the_peers",  # XLA compiles the full ST-GCN++ 4-12 s
    "test_torch_peer.py::test_stgcn_training_forward_gradients_and_running_statistics_equal_the_peers_in_float64",
}


# Under pytest-xdist (the README's ``-n 2 --dist loadgroup``) a test file runs on one worker, so its module
# fixtures train once; these files share a group: the ones that start processes and time them (process groups,
# signals, training beside CPU-bound processes) run one after another, never two beside each other, and the
# ST-GCN++ files share the session's CLI run (``stgcn_cli_run``).
XDIST_GROUPS = {
    "test_distributed.py": "processes",
    "test_interrupt.py": "processes",
    "test_hostile.py": "processes",
    "test_export_stgcn.py": "test_st_gcn.py",
}


def pytest_configure(config):
    """A program XLA compiled once in this test process is read back when compiled again: a refit's train step (the
    default recipe trains twice), a resumed run's, the same tiny model trained by several tests. The cache is this
    pytest process's own (jax.config, not the environment: the processes tests start, and those that import this
    file as a module, compile as users' do), empty at start and removed at the end; programs that compile in
    under a second are not kept."""
    import jax

    config.xla_cache = tempfile.mkdtemp(prefix="jaxgest-tests-xla-")
    jax.config.update("jax_compilation_cache_dir", config.xla_cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)


def pytest_unconfigure(config):
    shutil.rmtree(getattr(config, "xla_cache", ""), ignore_errors=True)


def pytest_collection_modifyitems(config, items):
    for item in items:
        file, _, name = item.nodeid.rpartition("/")[2].partition("::")
        if file in SLOW or f"{file}::{name.partition('[')[0]}" in SLOW:
            item.add_marker(pytest.mark.slow)
        item.add_marker(pytest.mark.xdist_group(XDIST_GROUPS.get(file, file)))


def make_tiny_dataset(
    path: Path, n: int = 40, classes: int = 3, seed: int = 0, shard_size: int = 16, min_len: int = 6, max_len: int = 30
) -> dict:
    """A small ragged dataset whose class shows in the mean and the motion of its frames."""
    from jaxgest.data import shards

    rng = np.random.default_rng(seed)
    writer = shards.DatasetWriter(
        path,
        name="tiny",
        classes=[f"c{i}" for i in range(classes)],
        streams={"x3d": shards.StreamSpec((1, 4, 3)), "x2d": shards.StreamSpec((1, 4, 2))},
        fingerprint={"tiny": seed, "n": n},
    )

    def sample(i: int) -> shards.Sample:
        length = int(rng.integers(min_len, max_len + 1))
        label = i % classes
        t = np.linspace(0, 1, length)[:, None, None, None]
        x = rng.normal(scale=0.3, size=(length, 1, 4, 3)) + np.sin(2 * np.pi * (label + 1) * t)
        return shards.Sample(
            f"s{i:03d}", label, {"x3d": x.astype(np.float32), "x2d": x[..., :2].astype(np.float32)}, {"subject": i % 5}
        )

    def splits(records):
        return {
            "train": [r["id"] for r in records if r["subject"] < 3],
            "test": [r["id"] for r in records if r["subject"] >= 3],
        }

    return shards.convert(
        list(range(n)),
        sample,
        writer,
        splits=splits,
        item_id=lambda i: f"s{i:03d}",
        shard_size=shard_size,
        progress=False,
    )


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("tiny")
    make_tiny_dataset(path)
    return path


def variables_without_compiling(model, *inputs, seed: int = 0) -> dict:
    """Variables of ``model.init``'s tree and shapes (``jax.eval_shape``: nothing compiled), drawn with numpy:
    kernels and their biases U(+-1/sqrt(fan_in)) (PyTorch's conv default), BatchNorm scales U(0.5, 1.5) and
    offsets N(0, 0.1), other leaves (an adjacency) N(0, 0.3), batch statistics mean 0 and variance 1. ``init``
    itself compiles the forward pass and a threefry draw per parameter (about 30 s for a four-block ST-GCN++ on
    2 cores), which a test that compares two computations on the same parameters does not need."""
    import jax

    rng = np.random.default_rng(seed)
    shapes = jax.eval_shape(model.init, jax.random.key(0), *inputs)

    def draw(tree: dict, collection: str) -> dict:
        out = {}
        fan_in = int(np.prod(tree["kernel"].shape[:-1])) if "kernel" in tree else None
        for name, leaf in tree.items():
            if isinstance(leaf, dict):
                out[name] = draw(leaf, collection)
                continue
            if collection == "batch_stats":
                a = np.ones(leaf.shape) if name == "var" else np.zeros(leaf.shape)
            elif name in ("kernel", "bias") and fan_in is not None:
                a = rng.uniform(-1, 1, leaf.shape) / np.sqrt(fan_in)
            elif name == "scale":
                a = rng.uniform(0.5, 1.5, leaf.shape)
            elif name == "bias":
                a = rng.normal(0, 0.1, leaf.shape)
            else:
                a = rng.normal(0, 0.3, leaf.shape)
            out[name] = a.astype(leaf.dtype)
        return out

    return {collection: draw(tree, collection) for collection, tree in shapes.items()}


OPENPOSE_FIXTURE = DATA / "openpose" / "psl_good"
NTU_FIXTURES = (DATA / "ntu" / "S001C001P001R001A011.skeleton", DATA / "ntu" / "S001C003P008R002A058.skeleton")


def make_openpose_dataset(path: Path) -> Path:
    """A tiny 2-class openpose dataset made from the real fixture: class 1 is the sequence mirrored."""
    from data_prep import openpose
    from jaxgest.data import shards

    seq = openpose.read_sequence(OPENPOSE_FIXTURE).openpose()
    rng = np.random.default_rng(0)
    writer = shards.DatasetWriter(
        path,
        name="fixture",
        classes=["left", "right"],
        streams={"openpose": shards.StreamSpec((50, 3))},
        fingerprint={"fixture": 1},
    )

    def sample(i):
        kp = seq[rng.integers(0, 20) :].copy()
        det = kp[..., 2] > 0
        kp[..., :2] += rng.normal(scale=3.0, size=kp[..., :2].shape)
        if i % 2:
            kp[..., 0] = 1920 - kp[..., 0]
        kp[~det] = 0
        return shards.Sample(f"f{i:02d}", i % 2, {"openpose": kp.astype(np.float32)}, {"subject": i % 4})

    def splits(records):
        return {
            "train": [r["id"] for r in records if r["subject"] < 3],
            "test": [r["id"] for r in records if r["subject"] == 3],
        }

    shards.convert(
        list(range(12)), sample, writer, splits=splits, item_id=lambda i: f"f{i:02d}", shard_size=8, progress=False
    )
    return path


def make_ntu_dataset(path: Path) -> Path:
    """A tiny 2-class NTU-shaped dataset (x3d (2, 25, 3), x2d (2, 25, 2)) from the two real .skeleton fixtures."""
    from data_prep import ntu
    from jaxgest.data import shards

    samples = [ntu.ntu_sample(str(p)) for p in NTU_FIXTURES]
    rng = np.random.default_rng(0)
    writer = shards.DatasetWriter(
        path,
        name="ntu_fixture",
        classes=["a011", "a058"],
        streams={"x3d": shards.StreamSpec((2, 25, 3)), "x2d": shards.StreamSpec((2, 25, 2))},
        fingerprint={"ntu_fixture": 1},
    )

    def sample(i):
        src = samples[i % 2]
        start = int(rng.integers(0, 10))
        streams = {
            s: (src.streams[s][start:] + rng.normal(scale=0.01, size=src.streams[s][start:].shape)).astype(np.float32)
            for s in ("x3d", "x2d")
        }
        return shards.Sample(f"n{i:02d}", i % 2, streams, {"subject": i % 4})

    def splits(records):
        return {
            "train": [r["id"] for r in records if r["subject"] < 3],
            "test": [r["id"] for r in records if r["subject"] == 3],
        }

    shards.convert(
        list(range(8)), sample, writer, splits=splits, item_id=lambda i: f"n{i:02d}", shard_size=8, progress=False
    )
    return path


def _train(task, dataset: Path, streams: tuple[str, ...], workdir: Path, frames: int, **kw) -> Path:
    from jaxgest.data import pipeline as data
    from jaxgest.training import loop as train
    from jaxgest.training import steps

    cfg = steps.TrainConfig(steps=4, batch_size=4, frames=frames, eval_every=4, log_every=2, **kw)
    train.train_and_evaluate(
        task, data.DataConfig(str(dataset), streams, "train", "test"), cfg, workdir, progress=False
    )
    return workdir


@pytest.fixture(scope="session")
def tiny_lstm_run(tmp_path_factory) -> Path:
    """A 1 x 8 LSTM trained 4 steps on the OpenPose fixture (stream openpose, 2 classes)."""
    from jaxgest.models import lstm

    root = tmp_path_factory.mktemp("lstm_run")
    task = lstm.task(lstm.LSTMConfig(num_classes=2, hidden=8), "openpose")
    return _train(
        task,
        make_openpose_dataset(root / "data"),
        ("openpose",),
        root / "run",
        64,
        optimizer="adam",
        learning_rate=1e-2,
        crop="start",
    )


TINY_UNITS = ((8, 1), (16, 2), (16, 1))


@pytest.fixture(scope="session")
def ntu_dataset(tmp_path_factory) -> Path:
    return make_ntu_dataset(tmp_path_factory.mktemp("ntu_data"))


@pytest.fixture(scope="session")
def tiny_restcn_run(tmp_path_factory, ntu_dataset) -> Path:
    """A three-unit Res-TCN trained 4 steps on the NTU fixture's x3d stream."""
    from jaxgest.models import res_tcn

    cfg = res_tcn.ResTCNConfig(num_classes=2, stem_filters=8, units=TINY_UNITS)
    return _train(res_tcn.task(cfg, "x3d"), ntu_dataset, ("x3d",), tmp_path_factory.mktemp("restcn_run"), 40)


@pytest.fixture(scope="session")
def tiny_hallucination_run(tmp_path_factory, ntu_dataset) -> Path:
    """A hallucination net of three-unit Res-TCNs trained 4 steps (from scratch) on the NTU fixture's x2d, x3d."""
    from jaxgest.models import hallucination, res_tcn

    net = res_tcn.ResTCNConfig(num_classes=2, stem_filters=8, units=TINY_UNITS)
    task = hallucination.task(hallucination.HallucinationConfig(net2d=net, net3d=net))
    return _train(task, ntu_dataset, ("x2d", "x3d"), tmp_path_factory.mktemp("hal_run"), 40)


# The CLIs' ST-GCN++ in the tests that train it: three narrow blocks (no residual, a strided one with its 1x1 conv, an
# identity one; the graph conv mixing 3, 8 and 16 channels, the last by the batched dot) for PYSKL's ten of 64-256
# channels, whose train step and evaluation XLA compiles for about half a minute more on 2 cores. Those tests check
# flags, records, checkpoints and exports, which the size does not change; run.json records the blocks, so whatever
# reads the run back builds the same network. The full size: its parameters counted (test_st_gcn.py) and, with the
# bench extra's torch, compiled against its PyTorch peer (test_torch_peer.py).
SMALL_STGCN_BLOCKS = ((8, 1), (16, 2), (16, 1))


def small_stgcn(monkeypatch: pytest.MonkeyPatch) -> None:
    """``jaxgest.models.st_gcn.build`` (what the CLIs call) with ``SMALL_STGCN_BLOCKS``, until ``monkeypatch`` ends."""
    from jaxgest.models import st_gcn

    build = st_gcn.build

    def small(*args, **kwargs):
        task = build(*args, **kwargs)
        return st_gcn.task(dataclasses.replace(task.config, blocks=SMALL_STGCN_BLOCKS), task.streams)

    monkeypatch.setattr(st_gcn, "build", small)


@pytest.fixture(scope="session")
def stgcn_cli_run(tmp_path_factory, tiny_dataset) -> tuple[dict, Path]:
    """(results, run directory) of ST-GCN++ (``SMALL_STGCN_BLOCKS``) trained 3 steps through the generic training
    CLI on the tiny dataset with a custom graph (--graph_parents 0,0,1,2)."""
    from experiments import train as train_cli

    workdir = tmp_path_factory.mktemp("stgcn_cli") / "w"
    argv = ["--model", "stgcn", "--data", str(tiny_dataset), "--graph_parents", "0,0,1,2", "--frames", "16"]
    argv += ["--steps", "3", "--batch_size", "4", "--eval_every", "3", "--workdir", str(workdir), "--no_progress"]
    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        small_stgcn(mp)
        warnings.filterwarnings("ignore", "jaxgest.devices.cpu.configure")  # in-process CLI: JAX already started
        results = train_cli.main(argv)
    return results, workdir
