"""Test setup: 4 forced host CPU devices (for the data-parallel tests) and tiny shared fixtures."""

import os

# Must happen before JAX initialises its backend.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=4")
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

DATA = Path(__file__).parent / "data"


def make_tiny_dataset(path: Path, n: int = 40, classes: int = 3, seed: int = 0, shard_size: int = 16,
                      min_len: int = 6, max_len: int = 30) -> dict:
    """A small ragged dataset whose class shows in the mean and the motion of its frames."""
    from jaxgest import shards

    rng = np.random.default_rng(seed)
    writer = shards.DatasetWriter(
        path, name="tiny", classes=[f"c{i}" for i in range(classes)],
        streams={"x3d": shards.StreamSpec((1, 4, 3)), "x2d": shards.StreamSpec((1, 4, 2))},
        fingerprint={"tiny": seed, "n": n},
    )

    def sample(i: int) -> shards.Sample:
        length = int(rng.integers(min_len, max_len + 1))
        label = i % classes
        t = np.linspace(0, 1, length)[:, None, None, None]
        x = rng.normal(scale=0.3, size=(length, 1, 4, 3)) + np.sin(2 * np.pi * (label + 1) * t)
        return shards.Sample(f"s{i:03d}", label, {"x3d": x.astype(np.float32), "x2d": x[..., :2].astype(np.float32)},
                             {"subject": i % 5})

    def splits(records):
        return {"train": [r["id"] for r in records if r["subject"] < 3],
                "test": [r["id"] for r in records if r["subject"] >= 3]}

    return shards.convert(list(range(n)), sample, writer, splits=splits, item_id=lambda i: f"s{i:03d}",
                          shard_size=shard_size, progress=False)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("tiny")
    make_tiny_dataset(path)
    return path
