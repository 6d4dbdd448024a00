"""top-k, mean per-class accuracy, score fusion and the seeds summary."""

import numpy as np
import pytest

from jaxgest.evaluation import metrics


def test_topk_counts_the_label_among_the_k_best():
    scores = np.array([[0.1, 0.5, 0.4], [0.6, 0.3, 0.1], [0.2, 0.3, 0.5]])
    labels = np.array([2, 1, 0])
    assert metrics.topk_accuracy(scores, labels, 1) == 0.0
    assert metrics.topk_accuracy(scores, labels, 2) == pytest.approx(2 / 3)  # the third's label ranks last
    assert metrics.topk_accuracy(scores, labels, 3) == 1.0
    assert metrics.topk_accuracy(scores, labels, 10) == 1.0  # k beyond the classes: all of them


def test_topk_ties_rank_as_argmax_does():
    scores = np.array([[0.5, 0.5, 0.0]])
    assert metrics.topk_accuracy(scores, np.array([0]), 1) == 1.0
    assert metrics.topk_accuracy(scores, np.array([1]), 1) == 0.0


def test_mean_class_accuracy_weighs_classes_equally():
    labels = np.array([0] * 9 + [1])
    pred = np.zeros(10, int)  # all class 0: 0.9 accuracy, but class 1 is never right
    assert metrics.mean_class_accuracy(pred, labels) == pytest.approx(0.5)
    assert metrics.classification_metrics(np.eye(2)[pred], labels)["top1"] == pytest.approx(0.9)


def test_fuse_is_a_weighted_sum_and_refuses_mismatched_runs():
    a, b = np.array([[0.9, 0.1]]), np.array([[0.2, 0.8]])
    assert metrics.fuse([a, b]).argmax(1)[0] == 0  # 1.1 vs 0.9
    assert metrics.fuse([a, b], [1, 2]).argmax(1)[0] == 1  # 1.3 vs 1.7
    np.testing.assert_allclose(metrics.fuse([a, b], [1, 2]), [[1.3, 1.7]])
    with pytest.raises(metrics.FusionError, match="weights"):
        metrics.fuse([a, b], [1])
    with pytest.raises(metrics.FusionError, match="shapes"):
        metrics.fuse([a, np.ones((2, 2))])


def test_mean_std_over_seeds():
    assert metrics.mean_std([0.8, 0.9, 1.0]) == pytest.approx((0.9, 0.1))
    assert metrics.mean_std([0.7]) == (0.7, 0.0)
