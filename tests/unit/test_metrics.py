import numpy as np
import pytest

from common.metrics import best_f_beta, cluster_accuracy, clustering_scores
from services.grapher.labels import category_labels, sequence_labels, stable_relabel


def test_acc_of_a_permuted_labelling_is_one():
    truth = np.array([0, 0, 1, 1, 2, 2])
    assert cluster_accuracy(truth, np.array([2, 2, 0, 0, 1, 1])) == 1.0
    # one item wrong out of six
    assert cluster_accuracy(truth, np.array([2, 2, 0, 1, 1, 1])) == pytest.approx(5 / 6)
    s = clustering_scores(truth, np.array([2, 2, 0, 0, 1, 1]))
    assert s == {"acc": 100.0, "ari": 1.0, "nmi": 1.0}


def test_best_f_beta_by_hand():
    # sorted distances: 1(T) 2(T) 3(F) 4(T); threshold 2 gives P=1, R=2/3
    f, thr = best_f_beta(np.array([4, 1, 3, 2.0]), np.array([True, True, False, True]), beta=0.5)
    expected = 1.25 * 1 * (2 / 3) / (0.25 * 1 + 2 / 3)
    assert thr == 2.0 and f == pytest.approx(expected)


def test_labels_sequence_vote_and_stable_relabel():
    x = np.array([[0, 0], [0, 0.1], [5, 5], [5, 5.1]], np.float32)
    labels = category_labels(x, 2)
    assert labels[0] == labels[1] != labels[2] == labels[3]
    assert list(sequence_labels(np.array([1, 1, 0, 2]), np.array([0, 0, 1, 1]), 3)) == [1, 0, -1]
    prev = np.array([0, 0, 1, 1, -1])
    cur = np.array([1, 1, 0, 0, 2])
    assert list(stable_relabel(prev, cur)) == [0, 0, 1, 1, 2]
    with pytest.raises(ValueError, match="cannot form 5 categories from 4"):
        category_labels(x, 5)
