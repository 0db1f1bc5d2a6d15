"""build_graph_from_blocks: the graph from features read in blocks of whole sequences (builder.py)."""
import dataclasses

import numpy as np
import pytest
from scipy import sparse

from services.grapher.builder import (GraphParams, block_seed, build_graph, build_graph_from_blocks,
                                      global_cluster_count, summarize_blocks)
from services.grapher.graph import cluster_histograms, global_clusters, sequence_descriptors, viewpoint_centroids

SMALL = GraphParams(n_global_clusters=24, min_masks_per_cluster=8.0, n_viewpoints=3)


def _categories(n_sequences=60, frames=10, dim=8, categories=4, seed=0, spread=20.0):
    """Well-separated categories: (features, sequence_index, category of each sequence); sequences of
    varying lengths (some no longer than n_viewpoints)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(categories, dim)) * spread
    category = rng.integers(0, categories, n_sequences)
    lengths = rng.integers(2, frames + 1, n_sequences)
    sequence_index = np.repeat(np.arange(n_sequences), lengths)
    features = (centres[category][sequence_index] + rng.normal(size=(n_sequences, dim))[sequence_index]
                + 0.5 * rng.normal(size=(len(sequence_index), dim))).astype(np.float32)
    return features, sequence_index, category


def _blocks(features, sequence_index, cuts):
    """read_block and block_sizes splitting the sequences at ``cuts`` (sequence numbers)."""
    bounds = np.searchsorted(sequence_index, [0, *cuts, sequence_index.max() + 1])
    first = [int(sequence_index[bounds[b]]) for b in range(len(bounds) - 1)]

    def read(b):
        rows = slice(bounds[b], bounds[b + 1])
        return features[rows], sequence_index[rows] - first[b]
    return read, [int(bounds[b + 1] - bounds[b]) for b in range(len(bounds) - 1)]


def _assert_same_graph(a, b):
    assert a.sparse == b.sparse and a.lam == b.lam
    for name in ("similarity", "distance", "weights"):
        x, y = getattr(a, name), getattr(b, name)
        if a.sparse:
            assert (x != y).nnz == 0 and np.array_equal(x.indptr, y.indptr) and np.array_equal(x.indices, y.indices)
        else:
            assert np.array_equal(x, y), name
    if a.sparse:
        assert a.walk.horizon == b.walk.horizon and (a.walk.transition != b.walk.transition).nnz == 0
    else:
        assert np.array_equal(a.walk, b.walk)


@pytest.mark.parametrize("params", [SMALL, dataclasses.replace(SMALL, backend="sparse"),
                                    dataclasses.replace(SMALL, backend="sparse", candidates="neighbors",
                                                        max_candidates=8)],
                         ids=["dense", "sparse", "sparse-neighbors"])
def test_one_block_equals_build_graph(params):
    features, seqs, _ = _categories()
    read, sizes = _blocks(features, seqs, [])
    timings = {}
    blocked = build_graph_from_blocks(read, sizes, params, seed=3, timings=timings)
    _assert_same_graph(blocked, build_graph(features, seqs, params, seed=3))
    assert {"read blocks", "global k-means", "viewpoint k-means"} <= set(timings)


def test_one_block_equals_build_graph_with_a_fit_sample():
    # more than global_clusters' 10,000 fit masks: the sampled fit and the nearest-centroid assignment
    features, seqs, _ = _categories(n_sequences=1100, frames=17, dim=6, categories=6, seed=1)
    assert len(features) > 10000
    params = dataclasses.replace(SMALL, backend="sparse")
    read, sizes = _blocks(features, seqs, [])
    _assert_same_graph(build_graph_from_blocks(read, sizes, params, seed=2), build_graph(features, seqs, params, seed=2))


@pytest.mark.parametrize("max_fit_samples", [10000, 150])   # the whole set fitted / a fit sample drawn
def test_several_blocks_have_the_single_array_clusters_and_per_block_centroids(max_fit_samples):
    features, seqs, _ = _categories(n_sequences=50)
    cuts = [7, 8, 30]   # a block of one sequence too
    read, sizes = _blocks(features, seqs, cuts)
    params = dataclasses.replace(SMALL, backend="sparse", candidates="neighbors", max_candidates=6)
    got = summarize_blocks(read, sizes, params, seed=5, max_fit_samples=max_fit_samples)
    clusters = global_clusters(features, global_cluster_count(len(features), params), seed=5,
                               max_fit_samples=max_fit_samples)
    assert np.array_equal(got.clusters, clusters)
    assert np.array_equal(got.sequence_index, seqs)
    expected = cluster_histograms(clusters, seqs, 50, int(clusters.max()) + 1)
    assert got.histograms.shape == expected.shape and (got.histograms != expected).nnz == 0
    for b in range(len(sizes)):
        block_features, local = read(b)
        n_b = int(local.max()) + 1
        first = int(seqs[sum(sizes[:b])])
        centroids = viewpoint_centroids(block_features, local, n_b, params.n_viewpoints, seed=block_seed(5, b))
        assert np.array_equal(got.centroids[first:first + n_b], centroids)
        assert np.array_equal(got.descriptors[first:first + n_b], sequence_descriptors(block_features, local, n_b))
    assert block_seed(5, 0) == 5


@pytest.mark.parametrize("backend", ["dense", "sparse"])
def test_several_blocks_join_only_same_category_sequences(backend):
    features, seqs, category = _categories(n_sequences=80, categories=4, seed=4)
    read, sizes = _blocks(features, seqs, [20, 41, 60])
    graph = build_graph_from_blocks(read, sizes, dataclasses.replace(SMALL, backend=backend), seed=0)
    rows, cols = sparse.csr_matrix(graph.weights).nonzero()
    assert len(rows) > 80
    assert np.all(category[rows] == category[cols])
    # edges cross block boundaries (W- compares centroids from different blocks)
    block_of = np.searchsorted([20, 41, 60], np.arange(80), side="right")
    assert np.any(block_of[rows] != block_of[cols])


def _bad(features, seqs, b, change):
    read, sizes = _blocks(features, seqs, [10, 20, 30])

    def bad_read(i):
        f, s = read(i)
        return change(f.copy(), s.copy(), sizes) if i == b else (f, s)
    return bad_read, sizes


def test_bad_blocks_raise_value_errors_naming_the_block():
    features, seqs, _ = _categories(n_sequences=40)

    def nan(f, s, sizes):
        f[3, 1] = np.nan
        return f, s
    read, sizes = _bad(features, seqs, 1, nan)
    with pytest.raises(ValueError, match=r"block 1 features: 1 of .* NaN"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _bad(features, seqs, 2, lambda f, s, sizes: (f[:, :5], s))
    with pytest.raises(ValueError, match=r"block 2: features are 5-d, block 0's are 8-d"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _bad(features, seqs, 3, lambda f, s, sizes: (f[:0], s[:0]))
    with pytest.raises(ValueError, match=r"block 3 features: expected a non-empty"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _bad(features, seqs, 1, lambda f, s, sizes: (f[:-1], s[:-1]))
    with pytest.raises(ValueError, match=r"block 1: block_sizes\[1\] is \d+ masks, the block has"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _bad(features, seqs, 2, lambda f, s, sizes: (f, np.where(s == 0, 1, s)))
    with pytest.raises(ValueError, match=r"block 2: every local sequence index in \[0, \d+\) needs at least one"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _bad(features, seqs, 0, lambda f, s, sizes: (f, s - 1))
    with pytest.raises(ValueError, match=r"block 0: negative sequence index"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _bad(features, seqs, 1, lambda f, s, sizes: (f, s[:-1]))
    with pytest.raises(ValueError, match=r"block 1: the sequence index must be"):
        build_graph_from_blocks(read, sizes, SMALL)
    read, sizes = _blocks(features, seqs, [10])
    with pytest.raises(ValueError, match=r"block 1: block_sizes must be positive"):
        build_graph_from_blocks(read, [sizes[0], 0, sizes[1]], SMALL)
    with pytest.raises(ValueError, match="at least one block"):
        build_graph_from_blocks(read, [], SMALL)
    with pytest.raises(ValueError, match="at least 2 sequences"):
        build_graph_from_blocks(lambda b: (features[:5], np.zeros(5, dtype=np.int64)), [5], SMALL)


def test_a_block_that_changes_between_the_passes_is_refused():
    features, seqs, _ = _categories(n_sequences=40)
    read, sizes = _blocks(features, seqs, [10, 20])
    calls = []

    def flaky(b):
        calls.append(b)
        f, s = read(b)
        if b == 1 and calls.count(1) == 2:   # the second pass sees one sequence fewer (merged into another)
            s = np.where(s == s.max(), 0, s)
        return f, s
    with pytest.raises(ValueError, match=r"block 1: \d+ sequences on the second read, \d+ on the first"):
        build_graph_from_blocks(flaky, sizes, SMALL)


def test_the_bench_mixture_in_blocks_is_the_whole_mixture(load_bench):
    bench = load_bench("bench_graph_scale")
    n, frames, dim = 700, 30, 4
    features, seqs = bench.mixture(n, frames, dim, seed=3)
    plan = bench.block_plan(n, 300, frames)   # 300 rounds to a multiple of mixture's step (136 at 30 frames)
    assert all(m % bench.mixture_step(frames) == 0 for _, m in plan[:-1])
    assert sum(m for _, m in plan) == n and [s for s, _ in plan] == list(np.cumsum([0] + [m for _, m in plan[:-1]]))
    rows = [bench.mixture(m, frames, dim, seed=3, first=start) for start, m in plan]
    assert np.array_equal(np.concatenate([f for f, _ in rows]), features)
    assert all(np.array_equal(s, np.repeat(np.arange(m), frames)) for (_, s), (_, m) in zip(rows, plan))
