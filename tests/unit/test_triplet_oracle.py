"""benches/bench_triplet_oracle.py's draws from the truth: right category, never the anchor, spread over the pool."""
import numpy as np
import pytest


CATEGORY = np.array([0, 0, 0, 1, 1, 2])   # three sequences of category 0, two of 1, one of 2


def test_true_positives_are_other_sequences_of_the_anchor_category(load_bench):
    anchor = np.repeat(np.arange(6), 200)
    picks = load_bench("bench_triplet_oracle").true_draws(anchor, CATEGORY, True, np.random.default_rng(0))
    assert np.array_equal(CATEGORY[picks], CATEGORY[anchor])
    alone = anchor == 5                       # category 2 has no other sequence: the anchor itself
    assert np.array_equal(picks[alone], anchor[alone])
    assert not np.any(picks[~alone] == anchor[~alone])
    # anchor 0's positives are spread over sequences 1 and 2, about half each (200 draws)
    counts = np.bincount(picks[anchor == 0], minlength=3)
    assert counts[0] == 0 and 60 < counts[1] < 140 and counts[1] + counts[2] == 200


def test_true_negatives_are_sequences_of_other_categories(load_bench):
    anchor = np.repeat(np.arange(6), 300)
    picks = load_bench("bench_triplet_oracle").true_draws(anchor, CATEGORY, False, np.random.default_rng(1))
    assert not np.any(CATEGORY[picks] == CATEGORY[anchor])
    # anchor 5 (category 2) draws uniformly among the five others: each about 60 of 300
    assert set(np.bincount(picks[anchor == 5], minlength=5)[:5] > 25) == {True}


def test_true_negatives_need_a_second_category(load_bench):
    with pytest.raises(ValueError, match="no negative"):
        load_bench("bench_triplet_oracle").true_draws(np.array([0, 1]), np.array([0, 0]), False, np.random.default_rng(0))


def test_positive_kinds_split_the_positives_by_hand(load_bench):
    # sequences: 0 and 1 are object 7 of category 0, 2 is object 8 of category 0, 3 is category 1
    category, instance = np.array([0, 0, 0, 1]), np.array([7, 7, 8, 7])
    anchor = np.array([0, 0, 0, 0, 0])
    positive = np.array([0, 1, 1, 2, 3])   # own sequence, own object twice, other object, other category
    shares = load_bench("bench_triplet_oracle").positive_kinds(anchor, positive, category, instance)
    assert shares == {"own sequence": 0.2, "own object": 0.4, "other object": 0.2, "other category": 0.2}
