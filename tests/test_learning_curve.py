"""benchmarks.learning_curve: the subsampled datasets and the table (no training here)."""

import numpy as np

from benchmarks import learning_curve as lc
from jaxgest.data import reader


def test_a_subset_keeps_k_clips_a_class_of_the_training_split_and_the_whole_test_split(tiny_dataset, tmp_path):
    sub = lc.subset_dataset(tiny_dataset, tmp_path / "k2", "train", "test", 2, seed=0)
    ds, full = reader.open_dataset(sub), reader.open_dataset(tiny_dataset)  # verified: the shards are the same bytes
    train = ds.split_indices("train")
    assert np.bincount(ds.labels[train]).tolist() == [2, 2, 2]
    assert set(ds.ids[train]) <= set(full.ids[full.split_indices("train")])
    assert list(ds.ids[ds.split_indices("test")]) == list(full.ids[full.split_indices("test")])
    other = lc.subset_dataset(tiny_dataset, tmp_path / "k2s1", "train", "test", 2, seed=1)
    ods = reader.open_dataset(other)
    assert set(ods.ids[ods.split_indices("train")]) != set(ds.ids[train])  # the seed draws the clips
    whole = lc.subset_dataset(tiny_dataset, tmp_path / "all", "train", "test", None, seed=0)
    assert len(reader.open_dataset(whole).split_indices("train")) == len(full.split_indices("train"))


def test_the_table_has_mean_and_std_over_seeds_per_size():
    rows = [
        {
            "dataset": "d",
            "model": "m",
            "variant": "default",
            "per_class": k,
            "seed": s,
            "workdir": f"{k}{s}",
            "train_clips": 10 * (k if k != "all" else 9),
            "test_accuracy": a,
            "select_val_accuracy": 0.5,
            "select_test_accuracy": a - 0.1,
        }
        for k, s, a in ((3, 0, 0.5), (3, 1, 0.7), ("all", 0, 0.9))
    ]
    text = lc.table(rows + rows[:1])  # a line read back twice counts once
    assert "| d | m | default, test | 0.600 ± 0.141 (2, 30 clips) | 0.900 (1, 90 clips) |" in text
    assert lc._variant_flags("steps=500+augment=rotate;scale+standardize=") == [
        "--refit",
        "off",
        "--early_stop_patience",
        "0",
        "--steps",
        "500",
        "--augment",
        "rotate,scale",
        "--standardize",
    ]
