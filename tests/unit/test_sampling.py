import numpy as np
import pytest
from scipy import sparse

from common.types import Triplets
from services.grapher.graph import SparseWalk, sparse_transition_matrix, transition_matrix, walk_distribution
from services.grapher.sampling import (confidence, mask_triplets, partial_tracks, random_walk_triplets,
                                       sparse_confidence, tracking_triplets, transitive_triplets,
                                       without_partial_tracks)

W = np.array([[0, 4.0, 1, 0], [4, 0, 0, 2], [1, 0, 0, 0], [0, 2, 0, 0]])


def test_confidence_by_hand():
    # row 0 off-diagonal: W = [4, 1, 0] -> min 0, max 4
    conf = confidence(W, np.array([0, 0, 0]), np.array([1, 2, 0]), np.array([3, 1, 2]))
    # (4-0)/4 = 1 vs 1 - 0/4 = 1 -> 1;  (1-0)/4 = .25 vs 1 - 4/4 = 0 -> 0;  self positive -> 1 vs 1 - 1/4
    assert conf == pytest.approx([1.0, 0.0, 0.75])


def test_confidence_is_in_unit_interval():
    rng = np.random.default_rng(0)
    w = rng.random((20, 20))
    w = w + w.T
    np.fill_diagonal(w, 0)
    t = random_walk_triplets(walk_distribution(transition_matrix(w), 3), w, 2000, seed=1)
    assert t.confidence.min() >= 0 and t.confidence.max() <= 1
    assert np.all(t.negative != t.anchor)


def test_walk_sampling_follows_the_distribution_and_is_seeded():
    walk = walk_distribution(transition_matrix(W), 1)
    t = random_walk_triplets(walk, W, 40000, seed=3)
    from_0 = t.positive[t.anchor == 0]
    # T(0, .) = [0, 0.8, 0.2, 0]
    assert np.mean(from_0 == 1) == pytest.approx(0.8, abs=0.02)
    assert not np.any(from_0 == 3)
    again = random_walk_triplets(walk, W, 40000, seed=3)
    assert np.array_equal(t.positive, again.positive) and np.array_equal(t.negative, again.negative)
    no_self = random_walk_triplets(walk_distribution(transition_matrix(W), 2), W, 4000, seed=3,
                                   positive_self=False)
    assert not np.any(no_self.positive == no_self.anchor)


def test_tracking_and_transitive_baselines():
    video = np.array([0, 0, 1, 2])
    t = tracking_triplets(video, 400, seed=0)
    assert np.array_equal(t.positive, t.anchor)
    assert np.all(video[t.negative] != video[t.anchor])
    # chain 0-1-2-3: two hops from 0 reach 1 and 2, never 3
    chain = np.array([[0, 1, 0, 0], [1, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0]])
    tr = transitive_triplets(chain, video, 4000, seed=0)
    assert set(tr.positive[tr.anchor == 0]) == {1, 2}
    assert np.all(video[tr.negative] != video[tr.anchor])


def test_mask_triplets_draw_masks_of_the_right_sequences():
    sequence_index = np.array([2, 0, 0, 1, 1, 1, 2])
    seq = Triplets(np.array([0, 1, 2]), np.array([0, 2, 1]), np.array([1, 0, 0]), np.ones(3))
    for seed in range(20):
        m = mask_triplets(seq, sequence_index, seed)
        assert np.array_equal(sequence_index[m.anchor], seq.anchor)
        assert np.array_equal(sequence_index[m.positive], seq.positive)
        assert np.array_equal(sequence_index[m.negative], seq.negative)
        assert m.anchor[0] != m.positive[0]  # same sequence, different mask


def _sparse_pair(seed=0, n=30):
    """A small weighted graph, dense and sparse (a few isolated sequences included)."""
    rng = np.random.default_rng(seed)
    w = rng.random((n, n)) * (rng.random((n, n)) < 0.12)
    w = np.triu(w, 1) + np.triu(w, 1).T
    w[:2] = w[:, :2] = 0.0   # sequences 0 and 1 isolated: their walks stay put
    dense_walk = walk_distribution(transition_matrix(w), 3)
    walk = SparseWalk(sparse_transition_matrix(sparse.csr_matrix(w)), 3)
    return w, dense_walk, sparse.csr_matrix(w), walk


@pytest.mark.parametrize("positive_self", [True, False])
def test_sparse_sampler_draws_the_dense_triplet_distribution(positive_self):
    # 300,000 triplets over 30 anchors: 10,000 draws per anchor, so a draw frequency has a standard error of
    # at most 0.005 and the difference of two independent ones at most 0.0071; the tolerance 0.03 is over 4
    # standard errors (seeds fixed: 11 dense, 12 sparse, independent draws of the same distribution)
    w, dense_walk, w_sparse, walk = _sparse_pair()
    n, draws = len(w), 300_000
    dense = random_walk_triplets(dense_walk, w, draws, seed=11, positive_self=positive_self)
    ours = random_walk_triplets(walk, w_sparse, draws, seed=12, positive_self=positive_self)

    def frequencies(t, which):
        table = np.zeros((n, n))
        np.add.at(table, (t.anchor, which), 1.0)
        return table / table.sum(axis=1, keepdims=True)

    for a, b in ((dense.positive, ours.positive), (dense.negative, ours.negative)):
        assert np.abs(frequencies(dense, a) - frequencies(ours, b)).max() < 0.03
    assert np.all(ours.negative != ours.anchor)
    if not positive_self:   # only the isolated sequences may be their own positive
        assert set(ours.anchor[ours.positive == ours.anchor]) <= {0, 1}
    # mean confidence per anchor within sampling error (confidences are in [0, 1]: standard error <= 0.005)
    mean_dense = np.bincount(dense.anchor, dense.confidence, n) / np.bincount(dense.anchor, minlength=n)
    mean_ours = np.bincount(ours.anchor, ours.confidence, n) / np.bincount(ours.anchor, minlength=n)
    assert np.abs(mean_dense - mean_ours).max() < 0.03
    # and with the same seed the sparse sampler makes the same draws (it inverts the same cumulative sums;
    # only round-off at a boundary between two columns could differ)
    same = random_walk_triplets(walk, w_sparse, draws, seed=11, positive_self=positive_self)
    assert np.array_equal(same.anchor, dense.anchor)
    assert np.mean(same.positive == dense.positive) > 0.999 and np.mean(same.negative == dense.negative) > 0.999
    assert np.allclose(same.confidence, confidence(w, same.anchor, same.positive, same.negative), atol=1e-12)


def test_sparse_confidence_equals_the_dense_one():
    w, _, w_sparse, _ = _sparse_pair(seed=3)
    full = np.ones((5, 5)) - np.eye(5)   # a complete row: its minimum is a stored entry, not 0
    full[0, 1] = full[1, 0] = 3.0
    rng = np.random.default_rng(0)
    for dense_w in (w, full):
        n = len(dense_w)
        a, p, q = (rng.integers(0, n, 500) for _ in range(3))
        assert np.allclose(sparse_confidence(sparse.csr_matrix(dense_w), a, p, q), confidence(dense_w, a, p, q),
                           rtol=0, atol=1e-15)


def test_sparse_sampler_says_when_no_negative_exists():
    walk = SparseWalk(sparse_transition_matrix(sparse.csr_matrix(np.array([[0.0, 1.0], [1.0, 0.0]]))), 3)
    with pytest.raises(ValueError, match="no negative can be drawn for 2 of 2 sequences"):
        random_walk_triplets(walk, sparse.csr_matrix(np.array([[0.0, 1.0], [1.0, 0.0]])), 10, seed=0)


def test_sparse_baselines_make_the_dense_draws():
    rng = np.random.default_rng(4)
    n = 40
    a = (rng.random((n, n)) < 0.06).astype(float)
    a = np.triu(a, 1) + np.triu(a, 1).T
    video = rng.integers(0, 5, n)
    dense = transitive_triplets(a, video, 5000, seed=2)
    ours = transitive_triplets(sparse.csr_matrix(a), video, 5000, seed=2)
    assert np.array_equal(dense.anchor, ours.anchor) and np.array_equal(dense.positive, ours.positive)
    assert np.array_equal(dense.negative, ours.negative)
    dense = tracking_triplets(video, 5000, seed=2)
    ours = tracking_triplets(video, 5000, seed=2, dense_max_sequences=10)
    assert np.array_equal(dense.positive, ours.positive) and np.array_equal(dense.negative, ours.negative)


def test_partial_tracks_are_those_shorter_than_a_share_of_the_median():
    counts = np.array([24, 24, 10, 16, 15, 30])   # median (16 + 24) / 2 = 20
    assert partial_tracks(counts, 2 / 3).tolist() == [False, False, True, False, False, False]   # below 13.33
    assert partial_tracks(counts, 0.8).tolist() == [False, False, True, False, True, False]      # below 16
    assert not partial_tracks(counts, 0.0).any()
    with pytest.raises(ValueError, match="share"):
        partial_tracks(counts, 1.0)


def test_partial_tracks_are_neither_anchor_nor_positive_but_stay_negatives():
    triplets = Triplets(np.array([0, 2, 1, 3, 1]), np.array([1, 0, 2, 0, 3]), np.array([2, 1, 0, 2, 2]),
                        np.array([0.1, 0.2, 0.3, 0.4, 0.5]))
    partial = np.array([False, False, True, False])
    kept = without_partial_tracks(triplets, partial)
    assert kept.anchor.tolist() == [0, 3, 1] and kept.positive.tolist() == [1, 0, 3]
    assert kept.negative.tolist() == [2, 2, 2] and np.allclose(kept.confidence, [0.1, 0.4, 0.5])
    with pytest.raises(ValueError, match="every one of the 5 triplets"):
        without_partial_tracks(triplets, np.array([True, True, True, False]))
