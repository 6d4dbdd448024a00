"""The benchmarks build what they time: every registered model's task at the torch peers' shapes."""

import pytest

from benchmarks import train_step
from jaxgest import models


@pytest.mark.parametrize("model", models.names())
def test_train_step_builds_every_model_at_the_peers_shapes(model):
    task, shapes, classes, cfg = train_step._bench_task(model, 4, "float32")
    assert task.name == model and set(shapes) == set(task.streams) and cfg.batch_size == 4
    assert task.config.num_classes == classes or task.config.net2d.num_classes == classes
