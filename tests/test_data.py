"""The loader: deterministic (seed, step) order, padding/cropping with masks, padded eval batches, prefetch."""

import numpy as np
import pytest

from jaxgest.data import pipeline as data
from jaxgest.data import reader


def _ragged(lengths, f=3):
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    values = np.arange(offsets[-1] * f, dtype=np.float32).reshape(-1, f) + 1
    return reader.Ragged(values, offsets)


def test_train_order_is_a_function_of_seed_and_step():
    r, labels = _ragged([5] * 10), np.arange(10)
    a = [b["index"] for b in data.train_batches({"x": r}, labels, batch_size=4, frames=5, seed=3, num_steps=6)]
    b = [
        b["index"]
        for b in data.train_batches({"x": r}, labels, batch_size=4, frames=5, seed=3, start_step=4, num_steps=2)
    ]
    np.testing.assert_array_equal(np.stack(a[4:]), np.stack(b))  # resuming at step 4 sees the same batches
    c = [b["index"] for b in data.train_batches({"x": r}, labels, batch_size=4, frames=5, seed=4, num_steps=6)]
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
    # every epoch visits every sample once: steps 0..4 (20 positions) cover two full epochs of 10
    first_two_epochs = np.concatenate(a[:5])
    assert sorted(first_two_epochs[:10]) == list(range(10)) and sorted(first_two_epochs[10:]) == list(range(10))


def test_pad_and_crop_with_mask():
    r = _ragged([2, 6])
    batch = data.make_batch({"x": r}, np.array([0, 1]), np.array([0, 1]), frames=4, crop="start")
    np.testing.assert_array_equal(batch["mask"], [[1, 1, 0, 0], [1, 1, 1, 1]])
    np.testing.assert_array_equal(batch["x"][0, 2:], 0)
    np.testing.assert_array_equal(batch["x"][1], r[1][:4])
    center = data.make_batch({"x": r}, np.array([0, 1]), np.array([1]), frames=4, crop="center")
    np.testing.assert_array_equal(center["x"][0], r[1][1:5])
    rnd = data.make_batch(
        {"x": r}, np.array([0, 1]), np.array([1]), frames=4, crop="random", rng=np.random.default_rng(0)
    )
    start = int(np.nonzero((r[1] == rnd["x"][0, 0]).all(1))[0][0])
    np.testing.assert_array_equal(rnd["x"][0], r[1][start : start + 4])


def test_eval_batches_cover_every_sample_once_with_masked_padding():
    r, labels = _ragged([3, 4, 5, 6, 7]), np.arange(5)
    batches = list(data.eval_batches({"x": r}, labels, batch_size=2, frames=8))
    assert len(batches) == 3 == data.num_eval_batches(5, 2)
    assert all(b["x"].shape == (2, 8, 3) for b in batches)
    valid = np.concatenate([b["index"][b["weight"] > 0] for b in batches])
    np.testing.assert_array_equal(valid, np.arange(5))
    np.testing.assert_array_equal(batches[-1]["weight"], [1, 0])
    np.testing.assert_array_equal(batches[-1]["mask"][1], 0)  # the padding sample has no valid frame


def test_normalizer_fit_and_apply():
    r = reader.Ragged(np.array([[1.0, 10.0], [3.0, 10.0]], np.float32), np.array([0, 2]))
    n = data.Normalizer.fit(r)
    np.testing.assert_allclose(n(r.values), [[-1, 0], [1, 0]], atol=1e-6)
    assert data.Normalizer.from_dict(n.to_dict()).mean_F.tolist() == n.mean_F.tolist()


def test_prefetch_passes_items_and_errors():
    assert list(data.Prefetch(iter(range(10)), depth=2)) == list(range(10))

    def broken():
        yield 1
        raise RuntimeError("bad shard")

    it = data.Prefetch(broken())
    assert next(it) == 1
    with pytest.raises(RuntimeError, match="bad shard"):
        next(it)


def test_load_split_of_dataset(tiny_dataset):
    ds = reader.open_dataset(tiny_dataset)
    streams, labels, idx = data.load_split(ds, "train", ["x3d", "x2d"])
    assert streams["x3d"].values.shape[1] == 12 and streams["x2d"].values.shape[1] == 8
    np.testing.assert_array_equal(streams["x3d"].lengths, ds.lengths[idx])
    assert set(ds.meta["subject"][idx]) == {0, 1, 2}
    with pytest.raises(reader.DatasetError, match="no stream 'openpose'"):
        data.load_split(ds, "train", ["openpose"])
