import numpy as np
import pytest
import torch

from common.types import Triplets
from services.trainer.projection import (Projection, TrainParams, embed, false_negatives, new_projection,
                                         soft_triplet_loss, train_projection, train_steps, triplet_loss)


def test_soft_loss_by_hand():
    a = torch.tensor([[0.0, 0.0], [0.0, 0.0]])
    p = torch.tensor([[3.0, 4.0], [1.0, 0.0]])   # distance 5, 1
    n = torch.tensor([[6.0, 8.0], [0.0, 10.0]])  # distance 10, 10
    conf = torch.tensor([0.5, 1.0])
    # 5 - 10 + 10*0.5 = 0 -> 0 ;  1 - 10 + 10*1 = 1
    assert soft_triplet_loss(a, p, n, conf, alpha=10).tolist() == pytest.approx([0.0, 1.0])
    assert triplet_loss(a, p, n, margin=10).tolist() == pytest.approx([5.0, 1.0])


def test_pca_init_is_the_pca_projection():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(300, 20)).astype(np.float32) * np.linspace(1, 3, 20).astype(np.float32)
    model = Projection(20, 16, 8)
    model.set_input_statistics(x)
    model.init_pca(x)
    z = embed(model, x)
    xc = (x - x.mean(0)) / np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean())
    _, _, vt = np.linalg.svd(xc, full_matrices=False)
    assert np.allclose(z, xc @ vt[:8].T, atol=1e-4)


def test_training_pulls_positives_together_and_is_seeded():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(4, 32)) * 3
    labels = np.repeat(np.arange(4), 50)
    x = (centres[labels] + rng.normal(size=(200, 32))).astype(np.float32)
    a = rng.integers(0, 200, 3000)
    p = np.array([rng.choice(np.flatnonzero(labels == labels[i])) for i in a])
    n = np.array([rng.choice(np.flatnonzero(labels != labels[i])) for i in a])
    t = Triplets(a, p, n, np.ones(len(a)))
    params = TrainParams(epochs=3, init="random", seed=5)
    m1, history = train_projection(x, t, params)
    m2, _ = train_projection(x, t, params)
    assert np.array_equal(embed(m1, x), embed(m2, x))
    assert history[-1] < history[0]


def test_bad_confidence_is_refused():
    x = np.zeros((3, 4), np.float32)
    model = new_projection(x + np.eye(3, 4, dtype=np.float32), TrainParams(init="random"))
    from services.trainer.projection import train_steps
    with pytest.raises(ValueError, match="confidences"):
        train_steps(model, x, Triplets(np.array([0]), np.array([1]), np.array([2]), np.array([np.nan])),
                    TrainParams())


def test_false_negatives_by_hand():
    a = torch.zeros(3, 2)
    p = torch.tensor([[3.0, 4.0], [1.0, 0.0], [0.0, 2.0]])    # distance 5, 1, 2
    n = torch.tensor([[0.0, 1.0], [0.0, 10.0], [2.0, 0.0]])   # distance 1, 10, 2
    # only a negative strictly nearer than its positive is a false negative
    assert false_negatives(a, p, n).tolist() == [True, False, False]


def test_cancelled_triplets_leave_the_second_half_of_training_unchanged():
    # every negative is its anchor (distance 0), so every triplet is a false negative once cancelling starts
    # (epoch 2 of 4); without momentum a step without loss changes nothing
    rng = np.random.default_rng(0)
    x = rng.normal(size=(40, 8)).astype(np.float32)
    a = rng.integers(0, 40, 200)
    t = Triplets(a, (a + rng.integers(1, 40, 200)) % 40, a, np.ones(200))   # a positive is never its anchor
    runs = {}
    for cancel in (False, True):
        params = TrainParams(epochs=4, momentum=0.0, hidden_dim=16, out_dim=4, cancel_false_negatives=cancel)
        model = new_projection(x, params)
        first_half = TrainParams(**{**params.__dict__, "epochs": 2, "cancel_false_negatives": False})
        half = new_projection(x, first_half)
        train_steps(half, x, t, first_half)
        _, history = train_steps(model, x, t, params)
        runs[cancel] = (history, embed(model, x), embed(half, x))
    history, full, half = runs[True]
    assert history[0] > 0 and history[2:] == [0.0, 0.0]
    assert np.array_equal(full, half)                       # epochs 3 and 4 left it as epoch 2 did
    history, full, half = runs[False]
    assert history[2] > 0 and not np.allclose(full, half)   # the paper's training goes on learning
