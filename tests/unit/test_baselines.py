import numpy as np
import pytest
import torch

from services.trainer.baselines import (DecParams, DeepClusterParams, dec_labels, deepcluster_labels,
                                        student_t_assignment, target_distribution)


def _blobs(k=3, per=40, dim=32, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(k, dim)) * 4
    x = np.concatenate([c + rng.normal(size=(per, dim)) for c in centres]).astype(np.float32)
    return x, np.repeat(np.arange(k), per)


def _same_partition(a, b):
    return all(len(set(b[a == v])) == 1 for v in set(a)) and len(set(a)) == len(set(b))


def test_student_t_and_target_distribution_by_hand():
    z = torch.tensor([[0.0, 0.0], [2.0, 0.0]])
    mu = torch.tensor([[0.0, 0.0], [1.0, 0.0]])
    q = student_t_assignment(z, mu)
    # point 0: 1/(1+0) = 1 and 1/(1+1) = 0.5 -> (2/3, 1/3); point 1: 1/(1+4) = 0.2 and 0.5 -> (2/7, 5/7)
    assert torch.allclose(q, torch.tensor([[2 / 3, 1 / 3], [2 / 7, 5 / 7]]))
    p = target_distribution(q)
    f = q.sum(0)
    w = q ** 2 / f
    assert torch.allclose(p, w / w.sum(1, keepdim=True))
    assert torch.allclose(p.sum(1), torch.ones(2))
    assert p[0, 0] > q[0, 0] and p[1, 1] > q[1, 1]  # sharpened towards the confident cluster


FAST_DEC = DecParams(pretrain_epochs=20, max_steps=200)
FAST_DC = DeepClusterParams(epochs=5)


def test_dec_recovers_separated_blobs_and_is_seeded():
    x, truth = _blobs()
    labels = dec_labels(x, 3, seed=0, params=FAST_DEC)
    assert labels.shape == truth.shape and labels.dtype == np.int64
    assert _same_partition(labels, truth)
    assert np.array_equal(labels, dec_labels(x, 3, seed=0, params=FAST_DEC))


def test_deepcluster_recovers_separated_blobs_and_is_seeded():
    x, truth = _blobs(k=4, seed=1)
    labels = deepcluster_labels(x, 4, seed=0, params=FAST_DC)
    assert labels.shape == truth.shape and set(labels) <= set(range(4))
    assert _same_partition(labels, truth)
    assert np.array_equal(labels, deepcluster_labels(x, 4, seed=0, params=FAST_DC))


@pytest.mark.parametrize("fn", [dec_labels, deepcluster_labels])
def test_baselines_reject_too_many_categories(fn):
    with pytest.raises(ValueError):
        fn(np.zeros((3, 4), np.float32), 5)
