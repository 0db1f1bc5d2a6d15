import dataclasses

import numpy as np
import pytest
from scipy import sparse

from services.grapher.builder import GraphParams, build_graph, use_sparse
from services.grapher.graph import (SparseWalk, auto_lambda, auto_lambda_sparse, cluster_histograms, combine,
                                    extend_pair_graph, lambda_from_row_ratios, row_ratio_statistics, sparse_pair_graph,
                                    global_clusters, negative_distribution, neighbor_candidates,
                                    pair_viewpoint_distance, sequence_descriptors, shared_cluster_candidates,
                                    shared_cluster_counts, sparse_transition_matrix, transition_matrix,
                                    viewpoint_centroids, viewpoint_distance, walk_distribution)


def test_shared_cluster_counts_by_hand():
    # sequence 0: clusters [0, 0, 1]; sequence 1: [0, 1, 1]; sequence 2: [2]
    clusters = np.array([0, 0, 1, 0, 1, 1, 2])
    seqs = np.array([0, 0, 0, 1, 1, 1, 2])
    h = cluster_histograms(clusters, seqs, 3, 3)
    w = shared_cluster_counts(h)
    # pairs (0,1) sharing a cluster: cluster 0: 2*1, cluster 1: 1*2 -> 4
    assert w[0, 1] == 4 and w[1, 0] == 4
    assert w[0, 2] == 0 and w[2, 2] == 1
    assert w[0, 0] == 2 * 2 + 1 * 1
    frac = shared_cluster_counts(h, "fraction")
    assert frac[0, 1] == pytest.approx(4 / 9)


def test_shared_counts_match_brute_force():
    rng = np.random.default_rng(0)
    clusters = rng.integers(0, 7, 60)
    seqs = np.sort(rng.integers(0, 5, 60))
    w = shared_cluster_counts(cluster_histograms(clusters, seqs, 5, 7))
    brute = np.zeros((5, 5))
    for a in range(60):
        for b in range(60):
            brute[seqs[a], seqs[b]] += clusters[a] == clusters[b]
    assert np.array_equal(w, brute)


def test_viewpoint_distance_is_zero_for_permuted_centroids():
    rng = np.random.default_rng(1)
    c = rng.normal(size=(5, 16)).astype(np.float32)
    centroids = np.stack([c, c[[3, 1, 4, 0, 2]], c + 1.0])
    w = viewpoint_distance(centroids)
    assert w[0, 1] == pytest.approx(0.0, abs=1e-4)
    # shifting every centroid by the all-ones vector costs sqrt(16) = 4 per viewpoint
    assert w[0, 2] == pytest.approx(5 * 4.0, rel=1e-4)
    assert viewpoint_distance(centroids, reduction="mean")[0, 2] == pytest.approx(4.0, rel=1e-4)


def test_viewpoint_distance_matches_hungarian_for_many_viewpoints():
    from scipy.optimize import linear_sum_assignment
    from scipy.spatial.distance import cdist
    rng = np.random.default_rng(2)
    centroids = rng.normal(size=(4, 5, 8)).astype(np.float32)
    fast = viewpoint_distance(centroids)
    big = np.concatenate([centroids, centroids[:, :3] + 10], axis=1)  # 8 viewpoints: Hungarian path
    slow = viewpoint_distance(big)
    for i in range(4):
        for j in range(4):
            d = cdist(centroids[i], centroids[j])
            r, c = linear_sum_assignment(d)
            if i != j:
                assert fast[i, j] == pytest.approx(d[r, c].sum(), rel=1e-4)
            d8 = cdist(big[i], big[j])
            r, c = linear_sum_assignment(d8)
            assert slow[i, j] == pytest.approx(0.0 if i == j else d8[r, c].sum(), rel=1e-4, abs=1e-4)


def test_viewpoint_centroids_short_sequence_repeats_its_masks():
    features = np.arange(12, dtype=np.float32).reshape(6, 2)
    seqs = np.array([0, 0, 0, 0, 0, 1])  # sequence 1 has a single mask
    c = viewpoint_centroids(features, seqs, 2, n_viewpoints=3)
    assert c.shape == (2, 3, 2)
    assert np.all(c[1] == features[5])


def test_combine_and_transition_rows():
    plus = np.array([[9.0, 4, 0], [4, 9, 1], [0, 1, 9]])
    minus = np.array([[0.0, 1, 5], [1, 0, 3], [5, 3, 0]])
    w = combine(plus, minus, lam=0.5)
    assert w[0, 1] == pytest.approx(1.0) and w[1, 2] == 0.0 and w[0, 0] == 0.0
    t = transition_matrix(w)
    assert np.allclose(t.sum(axis=1), 1.0)
    assert t[2, 2] == 1.0  # isolated sequence keeps a self-loop
    th = walk_distribution(t, 3)
    assert np.allclose(th.sum(axis=1), 1.0)
    assert np.allclose(th, t @ t @ t)
    assert np.array_equal(combine(plus, minus, 0.5, binary=True), (w > 0).astype(float))


def test_negative_distribution_sums_to_one_and_skips_anchor():
    t = transition_matrix(np.array([[0, 2.0, 1, 0], [2, 0, 0, 1], [1, 0, 0, 1], [0, 1, 1, 0]]))
    neg = negative_distribution(walk_distribution(t, 2))
    assert np.allclose(neg.sum(axis=1), 1.0)
    assert np.all(np.diag(neg) == 0.0)
    assert np.all(neg >= 0)


def test_auto_lambda_gives_target_degree():
    rng = np.random.default_rng(3)
    plus = rng.integers(1, 20, size=(30, 30)).astype(float)
    plus = plus + plus.T
    minus = rng.random((30, 30)) * 10
    minus = minus + minus.T
    lam = auto_lambda(plus, minus, target_degree=4)
    degree = (combine(plus, minus, lam) > 0).sum(axis=1)
    assert np.median(degree) == 4


def test_global_clusters_subsampled_fit_is_seeded_and_separates_blobs():
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(0, 0.1, (300, 4)), rng.normal(5, 0.1, (300, 4))]).astype(np.float32)
    a = global_clusters(x, n_clusters=2, seed=0, max_fit_samples=100)
    b = global_clusters(x, n_clusters=2, seed=0, max_fit_samples=100)
    assert np.array_equal(a, b)
    assert len(set(a[:300])) == 1 and len(set(a[300:])) == 1 and a[0] != a[-1]


def test_nan_features_are_refused_with_a_message():
    x = np.ones((4, 3), np.float32)
    x[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        global_clusters(x, 2)


def test_viewpoint_distance_new_rows_match_the_full_matrix():
    rng = np.random.default_rng(5)
    centroids = rng.normal(size=(9, 5, 6)).astype(np.float32)
    full = viewpoint_distance(centroids)
    rows = viewpoint_distance(centroids[6:], others=centroids)
    assert rows.shape == (3, 9)
    # torch.cdist takes the fast matrix-product path, exact to about 1e-3 here
    assert np.allclose(rows, full[6:], atol=5e-3)


def test_two_linked_sequences_have_no_negative_and_say_so():
    walk = walk_distribution(transition_matrix(np.array([[0.0, 1.0], [1.0, 0.0]])), 3)
    with pytest.raises(ValueError, match="no negative can be drawn for 2 of 2 sequences"):
        negative_distribution(walk)


# ---------------------------------------------------------------- the sparse graph

def _mixture(n=60, frames=6, d=8, seed=0):
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(4, d)) * 3
    offsets = centres[np.arange(n) % 4] + rng.normal(size=(n, d))
    features = (np.repeat(offsets, frames, axis=0) + rng.normal(size=(n * frames, d))).astype(np.float32)
    return features, np.repeat(np.arange(n), frames)


SMALL = GraphParams(n_global_clusters=24, min_masks_per_cluster=8.0, n_viewpoints=3)


def test_shared_cluster_candidates_are_the_nonzeros_of_w_plus():
    features, seqs = _mixture()
    clusters = global_clusters(features, 24, seed=0)
    h = cluster_histograms(clusters, seqs, 60, int(clusters.max()) + 1)
    dense = shared_cluster_counts(h, "fraction")
    rows, cols = shared_cluster_candidates(h, "fraction", block_rows=7)   # blocks of rows: same pairs
    expected = np.argwhere(np.triu(dense > 0, k=1))
    assert np.array_equal(np.stack([rows, cols], axis=1), expected)
    # top m: every sequence keeps its m largest W+ (ties to the lower index), the set stays symmetric
    rows, cols = shared_cluster_candidates(h, "fraction", max_per_row=3)
    pairs = set(zip(rows.tolist(), cols.tolist()))
    off = dense.copy()
    np.fill_diagonal(off, -1)
    for i in range(60):
        order = np.lexsort((np.arange(60), -off[i]))
        for j in order[:3]:
            if off[i, j] > 0:
                assert (min(i, j), max(i, j)) in pairs
    assert len(pairs) <= 60 * 3


def test_pair_viewpoint_distance_matches_the_dense_matrix():
    rng = np.random.default_rng(6)
    for v in (3, 8):   # permutations, then the Hungarian path
        centroids = rng.normal(size=(12, v, 5)).astype(np.float32)
        full = viewpoint_distance(centroids, "mean")
        rows, cols = np.triu_indices(12, k=1)
        pairs = pair_viewpoint_distance(centroids, rows, cols, "mean", batch=10)
        assert np.allclose(pairs, full[rows, cols], rtol=1e-5, atol=1e-5)


def test_sparse_w_equals_dense_w_on_the_candidate_pairs():
    features, seqs = _mixture()
    dense = build_graph(features, seqs, SMALL, seed=0)
    sparse_graph = build_graph(features, seqs, dataclasses.replace(SMALL, backend="sparse", max_candidates=0), seed=0)
    assert not dense.sparse and sparse_graph.sparse
    plus = sparse_graph.similarity
    # the candidates are exactly the off-diagonal pairs with W+ > 0, and W+ is equal there bit for bit
    off = ~np.eye(60, dtype=bool)
    assert np.array_equal(plus.toarray() > 0, (dense.similarity > 0) & off)
    rows, cols = plus.nonzero()
    assert np.array_equal(plus.toarray()[rows, cols], dense.similarity[rows, cols])
    # W- to float32 round-off (the dense path runs torch.cdist in float32), lambda likewise
    assert np.allclose(sparse_graph.distance.toarray()[rows, cols], dense.distance[rows, cols], rtol=1e-5, atol=1e-6)
    assert sparse_graph.lam == pytest.approx(dense.lam, rel=1e-5)
    w = sparse_graph.weights.toarray()
    assert np.allclose(w, dense.weights, rtol=0, atol=1e-5 * dense.weights.max())
    assert np.all(dense.weights[plus.toarray() == 0] == 0)   # W is 0 wherever W+ is: no edge lost
    # on the same W- values the sparse lambda is the dense one exactly (same definition over the same ratios)
    d = sparse.csr_matrix((dense.distance[rows, cols], (rows, cols)), shape=plus.shape)
    assert auto_lambda_sparse(plus, d, SMALL.target_degree) == auto_lambda(dense.similarity, dense.distance,
                                                                           SMALL.target_degree)
    # the sparse walk's rows are T^H
    assert np.allclose(sparse_graph.walk.toarray(), dense.walk, atol=1e-5)
    binary = sparse_graph.with_binary(True, 3)
    assert np.array_equal(binary.weights.toarray(), (w > 0).astype(float))


def test_sparse_walk_rows_are_the_dense_power():
    rng = np.random.default_rng(7)
    w = rng.random((25, 25)) * (rng.random((25, 25)) < 0.15)
    w = np.triu(w, 1) + np.triu(w, 1).T
    t = transition_matrix(w)
    walk = SparseWalk(sparse_transition_matrix(sparse.csr_matrix(w)), 3)
    assert np.allclose(walk.transition.toarray(), t, rtol=0, atol=1e-15)   # row sums in another order
    assert np.allclose(walk.rows(np.array([4, 0, 4])).toarray(), walk_distribution(t, 3)[[4, 0, 4]], atol=1e-15)


def test_pairs_appended_to_a_pair_graph_give_the_graph_of_all_pairs():
    rng = np.random.default_rng(3)
    n_old, n = 30, 45
    every = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if rng.random() < 0.2])
    old = every[:, 1] < n_old   # the live graph's order: each later pair has a new sequence at its high end
    plus, minus = rng.random(len(every)), rng.random(len(every))
    plus[::7] = 0.0   # explicit zeros stay in the pattern, as in sparse_pair_graph
    base = sparse_pair_graph(every[old, 0], every[old, 1], plus[old], minus[old], n_old)
    grown = extend_pair_graph(*base, every[~old, 0], every[~old, 1], plus[~old], minus[~old], n)
    whole = sparse_pair_graph(every[:, 0], every[:, 1], plus, minus, n)
    for got, want in zip(grown, whole):
        assert got.shape == (n, n)
        assert np.array_equal(got.indptr, want.indptr) and np.array_equal(got.indices, want.indices)
        assert np.array_equal(got.data, want.data)
    with pytest.raises(ValueError, match="at or above 30"):
        extend_pair_graph(*base, np.array([1]), np.array([2]), np.ones(1), np.ones(1), n)


def test_row_ratio_statistics_by_hand():
    # ratios W-/W+: row 0 2/1, 1/1, 9/3 (sorted 1, 2, 3); rows 1 and 2 one each, their pair (1, 2) has W+ = 0
    plus, minus = sparse_pair_graph(np.array([0, 0, 0, 1]), np.array([1, 2, 3, 2]), np.array([1.0, 1, 3, 0]),
                                    np.array([2.0, 1, 9, 5]), 4)
    kth, largest = row_ratio_statistics(plus, minus, target_degree=1.5)   # k = 2
    assert kth[0] == 2.0 and np.all(np.isnan(kth[1:]))
    assert np.array_equal(largest, [3.0, 2.0, 1.0, 3.0])
    assert lambda_from_row_ratios(kth, largest) == pytest.approx(2.0)
    assert lambda_from_row_ratios(np.full(4, np.nan), largest) == pytest.approx(2.5)   # median of the largest
    assert lambda_from_row_ratios(np.full(2, np.nan), np.full(2, np.nan)) == float("inf")
    assert auto_lambda_sparse(plus, minus, 1.5) == lambda_from_row_ratios(kth, largest)


def test_a_sequence_without_edges_walks_to_itself():
    w = sparse.csr_matrix(np.array([[0, 2, 0], [2, 0, 0], [0, 0, 0]], float))
    t = sparse_transition_matrix(w)
    assert np.array_equal(t.toarray(), [[0, 1, 0], [1, 0, 0], [0, 0, 1]])
    assert np.array_equal(w.toarray()[2], [0, 0, 0])   # the input is left as it was


def test_the_backend_is_chosen_by_size():
    params = GraphParams(dense_max_sequences=100)
    assert not use_sparse(100, params) and use_sparse(101, params)
    assert use_sparse(5, dataclasses.replace(params, backend="sparse"))
    assert not use_sparse(10 ** 6, dataclasses.replace(params, backend="dense"))
    assert not use_sparse(1000, GraphParams()) and use_sparse(1001, GraphParams())


def test_neighbor_candidates_keep_the_nearest_sequences():
    features, seqs = _mixture()
    desc = sequence_descriptors(features, seqs, 60)
    assert np.allclose(desc[5], features[seqs == 5].mean(axis=0), atol=1e-5)
    rows, cols = neighbor_candidates(desc, 4)
    d = ((desc[:, None] - desc[None]) ** 2).sum(-1)
    np.fill_diagonal(d, np.inf)
    pairs = set(zip(rows.tolist(), cols.tolist()))
    assert all((min(i, j), max(i, j)) in pairs for i in range(60) for j in np.argsort(d[i])[:3])
    graph = build_graph(features, seqs, dataclasses.replace(SMALL, backend="sparse", candidates="neighbors",
                                                            max_candidates=4), seed=0)
    assert graph.sparse and graph.similarity.nnz <= 2 * len(rows) and graph.similarity.data.min() > 0


def test_every_method_runs_on_a_sparse_graph():
    """rws eval's methods take the sparse graph as they are (random walks, the baselines, the partition)."""
    from rws.evaluate import METHODS, MaskSet, MethodParams, run_methods
    from services.trainer.projection import TrainParams
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 16)) * 4
    sequence = np.repeat(np.arange(27), 6)          # 3 categories x 3 instances x 3 videos, 6 frames each
    instance = sequence // 3
    category = instance // 3
    offsets = rng.normal(size=(9, 16))
    features = (centres[category] + offsets[instance] + 0.3 * rng.normal(size=(len(sequence), 16))).astype(np.float32)
    n = len(sequence)
    masks = MaskSet(features, sequence, sequence.copy(), np.tile(np.arange(6), 27), category, instance + 1,
                    np.zeros((n, 48, 48, 3), np.uint8), [f"s{k}" for k in range(27)], [f"v{k}" for k in range(27)])
    params = MethodParams(n_triplets=600, train=TrainParams(epochs=1),
                          graph=dataclasses.replace(GraphParams(), backend="sparse"))
    skipped: dict = {}
    scores, _, graph = run_methods(masks, 3, seeds=[0], params=params, skipped=skipped)
    assert graph.sparse and not skipped and set(scores) == set(METHODS)
    assert scores["kmeans"]["acc"]["mean"] == 100.0
