"""jaxgest.data.splits: the dataset-agnostic split rules the converters share."""

from __future__ import annotations

import pytest

from jaxgest.data import splits
from jaxgest.errors import UserError


def test_holdout_split_is_stratified_and_seeded():
    ids = [f"s{i}" for i in range(40)]
    labels = [i % 4 for i in range(40)]
    a = splits.holdout_split(ids, labels, 0.3, seed=1)
    assert a == splits.holdout_split(ids, labels, 0.3, seed=1)
    assert a != splits.holdout_split(ids, labels, 0.3, seed=2)
    assert len(a["test"]) == 12 and sorted(a["train"] + a["test"]) == sorted(ids)
    assert all(sum(int(i[1:]) % 4 == k for i in a["test"]) == 3 for k in range(4))
    with pytest.raises(splits.SplitError, match="test fraction") as e:
        splits.holdout_split(ids, labels, 1.0, seed=0)
    assert isinstance(e.value, UserError)


def test_splits_by_name_keeps_orders():
    got = splits.splits_by_name(["a", "b", "c", "d"], ["test", "train", "test", "val"])
    assert got == {"test": ["a", "c"], "train": ["b"], "val": ["d"]} and list(got) == ["test", "train", "val"]
    with pytest.raises(ValueError):  # one name per id
        splits.splits_by_name(["a", "b"], ["train"])
