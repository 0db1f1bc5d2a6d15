import numpy as np
import pytest

from common.descriptors import split_mid_level
from services.grapher.partition import (PartitionParams, clustering_stability, estimate_categories, joint_embedding,
                                        knn_affinity, most_stable_count, sequence_descriptors, sequence_partition,
                                        spectral_embedding, spectral_partition)


def _same_partition(a, b):
    """True when two labelings group the items identically (up to renaming)."""
    a, b = np.asarray(a), np.asarray(b)
    return all(len(set(b[a == v])) == 1 for v in set(a)) and len(set(a)) == len(set(b))


def test_sequence_descriptors_by_hand():
    # two masks of sequence 0 at (3, 0) and (1, 0), one of sequence 1 at (-1, 0) ... mean (1, 0)
    emb = np.array([[3.0, 0.0], [1.0, 0.0], [-1.0, 0.0], [1.0, 4.0]])
    seq = np.array([0, 0, 1, 2])
    z = sequence_descriptors(emb, seq)
    # centred: (2, -1), (0, -1), (-2, -1), (0, 3); normalised and averaged
    x = np.array([[2, -1], [0, -1], [-2, -1], [0, 3]], float)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    expected = np.stack([x[:2].mean(0), x[2], x[3]])
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    assert np.allclose(z, expected)
    assert np.allclose(np.linalg.norm(z, axis=1), 1.0)


def test_sequence_descriptors_reject_empty_sequence():
    with pytest.raises(ValueError):
        sequence_descriptors(np.ones((3, 2)), np.array([0, 0, 2]), n_sequences=3)


def test_knn_affinity_is_symmetric_local_and_self_tuned():
    # points on a line: 0, 1, 2 and 10, 11
    z = np.array([[0.0], [1.0], [2.0], [10.0], [11.0]])
    a = knn_affinity(z, n_neighbors=1)
    assert np.allclose(a, a.T) and np.all(np.diag(a) == 0)
    # 1-NN: 0-1, 1-0 (or 1-2), 2-1, 3-4, 4-3; no edge across the gap
    assert a[0, 1] > 0 and a[1, 2] > 0 and a[3, 4] > 0
    assert a[2, 3] == 0 and a[0, 2] == 0
    # sigma_i = distance to the 1st neighbour = 1 everywhere, so exp(-1 / 1)
    assert a[3, 4] == pytest.approx(np.exp(-1.0))


def test_spectral_partition_of_two_cliques_with_a_weak_bridge():
    # two 4-cliques joined by one weak edge: the Fiedler cut separates them
    a = np.zeros((8, 8))
    a[:4, :4] = 1.0
    a[4:, 4:] = 1.0
    np.fill_diagonal(a, 0.0)
    a[3, 4] = a[4, 3] = 0.05
    labels = spectral_partition(a, 2, seed=0)
    assert _same_partition(labels, [0, 0, 0, 0, 1, 1, 1, 1])
    # two exactly disconnected blocks have eigenvalue 1 twice, then a gap
    a[3, 4] = a[4, 3] = 0.0
    _, values = spectral_embedding(a, 2)
    assert values[0] == pytest.approx(1.0) and values[1] == pytest.approx(1.0)
    assert values[2] < 0.0  # a 4-clique's normalised adjacency has eigenvalues 1 and -1/3


def test_spectral_partition_is_seeded_and_k1_is_trivial():
    rng = np.random.default_rng(0)
    z = np.concatenate([rng.normal(0, 0.1, (10, 3)), rng.normal(3, 0.1, (10, 3))])
    a = knn_affinity(z, 5)
    assert np.array_equal(spectral_partition(a, 2, seed=4), spectral_partition(a, 2, seed=4))
    assert np.all(spectral_partition(a, 1) == 0)
    with pytest.raises(ValueError):
        spectral_partition(a, 21)


def _blob_sequences(n_categories, per_category, masks_per_sequence, dim=16, spread=0.15, seed=0):
    """Masks around category centres; each sequence = masks_per_sequence masks of one category."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(n_categories, dim)) * 3
    feats, seq, cat = [], [], []
    s = 0
    for c in range(n_categories):
        for _ in range(per_category):
            obj = centres[c] + rng.normal(0, spread * 3, dim)
            feats.append(obj + rng.normal(0, spread, (masks_per_sequence, dim)))
            seq += [s] * masks_per_sequence
            cat += [c] * masks_per_sequence
            s += 1
    return np.concatenate(feats).astype(np.float32), np.array(seq), np.array(cat)


def test_sequence_partition_gives_every_mask_its_sequence_label_and_recovers_blobs():
    feats, seq, cat = _blob_sequences(4, 12, 5)
    labels = sequence_partition(feats, seq, 4, seed=0)
    assert labels.shape == seq.shape
    for s in np.unique(seq):
        assert len(set(labels[seq == s])) == 1
    assert _same_partition(labels, cat)


def test_sequence_partition_uses_the_graph_when_asked():
    # descriptors carry no information (all sequences identical up to noise); W holds two blocks
    rng = np.random.default_rng(1)
    feats = rng.normal(0, 1e-3, (40, 4)).astype(np.float32) + 1.0
    seq = np.repeat(np.arange(20), 2)
    w = np.zeros((20, 20))
    w[:10, :10] = 1.0
    w[10:, 10:] = 1.0
    np.fill_diagonal(w, 0.0)
    labels = sequence_partition(feats, seq, 2, seed=0, graph_weights=w,
                                params=PartitionParams(n_neighbors=2, graph_weight=100.0))
    assert _same_partition(labels, np.repeat([0, 1], 20))


def test_estimate_categories_counts_blobs():
    for k in (3, 5):
        feats, seq, _ = _blob_sequences(k, 10, 4, seed=k)
        estimate, scores = estimate_categories(feats, seq, seed=0)
        assert estimate == k
        assert min(scores) == 3 and max(scores) == min(20, len(np.unique(seq)) // 6)
        assert scores[k] == pytest.approx(1.0)


def test_clustering_stability_is_one_for_separated_blobs_and_seeded():
    rng = np.random.default_rng(2)
    z = np.concatenate([rng.normal(c * 10, 0.1, (15, 2)) for c in range(3)])
    assert clustering_stability(z, 3, seed=0) == pytest.approx(1.0)
    assert clustering_stability(z, 5, seed=1) == clustering_stability(z, 5, seed=1)


def test_run_methods_estimates_k_when_asked():
    from rws.evaluate import MaskSet, run_methods
    feats, seq, cat = _blob_sequences(3, 10, 4, seed=7)
    n = len(seq)
    masks = MaskSet(feats, seq, seq.copy(), np.tile(np.arange(4), n // 4), cat, seq + 1,
                    np.zeros((n, 48, 48, 3), np.uint8), [f"s{i}" for i in range(30)], [f"v{i}" for i in range(30)])
    estimated = []
    scores, _, _ = run_methods(masks, "auto", seeds=[0, 1], methods=["kmeans", "features-sequence-spectral"],
                               estimated=estimated)
    assert estimated == [3, 3]
    assert scores["features-sequence-spectral"]["acc"]["mean"] == 100.0


def test_label_masks_is_one_seam_for_both_labellings():
    from services.grapher.labels import category_labels, label_masks
    feats, seq, cat = _blob_sequences(3, 6, 4, seed=3)
    per_mask = label_masks(feats, seq, 3, seed=0, method="mask-kmeans")
    assert np.array_equal(per_mask, category_labels(feats, 3, seed=0))
    by_sequence = label_masks(feats, seq, 3, seed=0)            # the default: sequence-spectral
    assert all(len(set(by_sequence[seq == s])) == 1 for s in np.unique(seq))   # one label per sequence
    assert _same_partition(by_sequence, cat)
    with pytest.raises(ValueError, match="unknown labelling"):
        label_masks(feats, seq, 3, method="dbscan")


def test_a_lone_stable_count_loses_to_a_broad_stable_range():
    # constant ARIs: no standard error. Smoothed with weights 1, 2, 1 (2, 1 and 1, 2 at the ends):
    # 3: (2 * .5 + .95) / 3 = .65, 4: (.5 + 1.9 + .6) / 4 = .75, 5: (.95 + 1.2 + .85) / 4 = .75,
    # 6: (.6 + 1.7 + .85) / 4 = .7875, 7: (.85 + 1.7 + .85) / 4 = .85, 8: (.85 + 1.7 + .5) / 4 = .7625, 9: .6167
    stability = {3: .5, 4: .95, 5: .6, 6: .85, 7: .85, 8: .85, 9: .5}
    runs = {k: np.full(4, v) for k, v in stability.items()}
    assert max(stability, key=stability.get) == 4        # the raw maximum
    assert most_stable_count(runs) == 7


def test_the_largest_count_within_half_a_standard_error_of_the_most_stable_is_chosen():
    # 3 and 4 share a = [.9, .9, .7, .7]; 5 is b everywhere. Smoothed means: 3: mean(a) = .8 (the best),
    # 4: (3 * .8 + b) / 4, 5: (.8 + 2b) / 3. The best's smoothed ARIs are a: std(ddof=1) = sqrt(.04 / 3),
    # standard error .057735, so half of it puts the bar at .8 - .028868 = .771132
    a = np.array([.9, .9, .7, .7])
    runs = {3: a, 4: a, 5: np.full(4, .75)}      # 4: .7875 clears the bar, 5: .76667 does not
    assert most_stable_count(runs) == 4
    assert most_stable_count(runs, margin=1.0) == 5      # the bar at .742265
    runs[5] = np.full(4, .76)                    # 5: .77333 now clears it (and 4, .79, is still below 3)
    assert most_stable_count(runs) == 5
    # perfectly stable candidates have no error: the largest of those the smoothing leaves perfect wins
    assert most_stable_count({3: np.ones(4), 4: np.ones(4), 5: np.ones(4), 6: np.full(4, .5)}) == 4


def test_joint_embedding_by_hand():
    embeddings = np.array([[0.0], [2.0]], np.float32)        # centred: -1, 1; mean squared norm 1
    mid = np.array([[0.0, 3.0], [4.0, 3.0]], np.float32)    # centred: (-2, 0), (2, 0); mean squared norm 4
    np.testing.assert_allclose(joint_embedding(embeddings, mid, 0.5), [[-1.0, -0.5, 0.0], [1.0, 0.5, 0.0]])
    # no mid-level column, or a weight of 0: the embeddings as they are
    np.testing.assert_array_equal(joint_embedding(embeddings, mid[:, :0]), embeddings)
    np.testing.assert_array_equal(joint_embedding(embeddings, mid, 0.0), embeddings)
    with pytest.raises(ValueError, match="weight"):
        joint_embedding(embeddings, mid, -1.0)
    with pytest.raises(ValueError, match="n_masks = 2"):
        joint_embedding(embeddings, mid[:1])
    with pytest.raises(ValueError, match="NaN"):
        joint_embedding(embeddings, np.array([[np.nan], [1.0]]))


def test_the_partition_reads_the_mid_level_columns_where_the_embeddings_carry_no_category():
    # the embeddings are noise around one point; the mid-level columns hold two categories of 10 sequences
    rng = np.random.default_rng(3)
    seq = np.repeat(np.arange(20), 10)
    category = (seq >= 10).astype(np.int64)
    embeddings = rng.normal(0, 1, (200, 6)).astype(np.float32) + 5.0
    mid = (rng.normal(0, 0.3, (200, 3)) + 2.0 * category[:, None]).astype(np.float32)
    joined = sequence_partition(embeddings, seq, 2, seed=0, params=PartitionParams(n_neighbors=5), mid_level=mid)
    assert _same_partition(joined, category)
    alone = sequence_partition(embeddings, seq, 2, seed=0, params=PartitionParams(n_neighbors=5, mid_level_weight=0),
                               mid_level=mid)
    assert not _same_partition(alone, category)
    np.testing.assert_array_equal(alone, sequence_partition(embeddings, seq, 2, seed=0,
                                                            params=PartitionParams(n_neighbors=5)))


def test_split_mid_level_follows_the_extractors_layout():
    lite0 = np.arange(2 * 1392, dtype=np.float32).reshape(2, 1392)
    phi, mid = split_mid_level(lite0, "efficientnet-lite0")
    assert phi.shape == (2, 1280) and mid.shape == (2, 112) and mid[0, 0] == 1280.0
    phi, mid = split_mid_level(lite0[:, :1280], "efficientnet-lite0")     # from before the mid-level columns
    assert phi.shape == (2, 1280) and mid.shape == (2, 0)
    phi, mid = split_mid_level(lite0[:, :77], "hog-color")                # an extractor with none
    assert phi.shape == (2, 77) and mid.shape == (2, 0)
    with pytest.raises(ValueError, match="not 1300"):
        split_mid_level(lite0[:, :1300], "efficientnet-lite0")
