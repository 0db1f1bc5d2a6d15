"""Build the whole sequence graph from mask features: the grapher's one entry point."""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from common.validation import check_features
from scipy import sparse

from services.grapher.graph import (SparseWalk, auto_lambda, auto_lambda_sparse, cluster_histograms, combine,
                                    combine_sparse, global_clusters, neighbor_candidates, pair_shared_cluster_counts,
                                    pair_viewpoint_distance, sequence_descriptors, shared_cluster_candidates,
                                    shared_cluster_counts, sparse_pair_graph, sparse_transition_matrix,
                                    transition_matrix, viewpoint_centroids, viewpoint_distance, walk_distribution)
from services.grapher.params import GraphParams  # noqa: F401  (its home is params.py: no torch to import it)


@dataclass
class SequenceGraph:
    """W+, W-, W and T^H over n sequences, and the lambda used.

    Dense graphs hold (n, n) float64 arrays. Sparse graphs (:attr:`sparse`) hold W+, W- and W as (n, n)
    csr matrices (W+ and W- on the candidate pairs, W only where it is > 0) and, instead of T^H, a
    :class:`~services.grapher.graph.SparseWalk` that random_walk_triplets draws from the same way.
    """

    similarity: np.ndarray | sparse.csr_matrix
    distance: np.ndarray | sparse.csr_matrix
    weights: np.ndarray | sparse.csr_matrix
    walk: np.ndarray | SparseWalk
    lam: float

    @property
    def sparse(self) -> bool:
        return isinstance(self.walk, SparseWalk)

    def with_binary(self, binary: bool, horizon: int) -> "SequenceGraph":
        """The same W+ and W- recombined as a binary or weighted graph."""
        if self.sparse:
            weights = combine_sparse(self.similarity, self.distance, self.lam, binary=binary)
            return SequenceGraph(self.similarity, self.distance, weights,
                                 SparseWalk(sparse_transition_matrix(weights), horizon), self.lam)
        weights = combine(self.similarity, self.distance, self.lam, binary=binary)
        return SequenceGraph(self.similarity, self.distance, weights,
                             walk_distribution(transition_matrix(weights), horizon), self.lam)


def build_graph(features: np.ndarray, sequence_index: np.ndarray, params: GraphParams = GraphParams(),
                seed: int = 0, timings: dict | None = None) -> SequenceGraph:
    """The graph over the sequences of ``features`` (n_masks, d).

    ``sequence_index`` (n_masks,) gives each mask's sequence in [0, n_sequences);
    every sequence needs at least one mask. ``params.backend`` picks the dense or the sparse graph
    (:func:`use_sparse`); the global clusters and viewpoint centroids are the same in both. ``timings``,
    if given, receives the seconds of each step of the sparse path (benches).
    """
    features = check_features(features)
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    if sequence_index.shape != (len(features),):
        raise ValueError(f"sequence_index must have one entry per mask ({len(features)}), "
                         f"got shape {sequence_index.shape}")
    n_sequences = int(sequence_index.max()) + 1
    if n_sequences < 2:
        raise ValueError(f"a graph needs at least 2 sequences, got {n_sequences}")
    if np.any(np.bincount(sequence_index, minlength=n_sequences) == 0):
        raise ValueError("every sequence index in [0, n_sequences) needs at least one mask")
    clock = _Clock(timings)
    clusters = global_clusters(features, global_cluster_count(len(features), params), seed=seed)
    histograms = cluster_histograms(clusters, sequence_index, n_sequences, int(clusters.max()) + 1)
    if use_sparse(n_sequences, params):
        clock("global k-means")
        centroids = viewpoint_centroids(features, sequence_index, n_sequences, params.n_viewpoints, seed=seed)
        clock("viewpoint k-means")
        if params.candidates == "neighbors":
            rows, cols = neighbor_candidates(sequence_descriptors(features, sequence_index, n_sequences),
                                             params.max_candidates or 64)
        else:
            rows, cols = shared_cluster_candidates(histograms, params.plus_normalization, params.max_candidates)
        clock("candidate pairs")
        graph = sparse_graph(histograms, centroids, rows, cols, params, clock)
        return graph
    similarity = shared_cluster_counts(histograms, params.plus_normalization)
    centroids = viewpoint_centroids(features, sequence_index, n_sequences, params.n_viewpoints, seed=seed)
    distance = viewpoint_distance(centroids, params.minus_reduction)
    return combine_graph(similarity, distance, params)


def use_sparse(n_sequences: int, params: GraphParams) -> bool:
    """Whether ``params`` make a graph of ``n_sequences`` sparse: backend 'sparse', or 'auto' above
    dense_max_sequences (the dense path is kept up to it: exact on every pair, and its results are the ones
    the README's tables were made with; see params.DENSE_MAX_SEQUENCES for the measured times)."""
    if params.backend not in ("auto", "dense", "sparse"):
        raise ValueError(f"backend must be 'auto', 'dense' or 'sparse', got {params.backend!r}")
    return params.backend == "sparse" or (params.backend == "auto" and n_sequences > params.dense_max_sequences)


class _Clock:
    """Seconds since the previous call, by step name, into a dict (or nowhere)."""

    def __init__(self, timings: dict | None):
        self.timings, self.last = timings, time.perf_counter()

    def __call__(self, step: str) -> None:
        now = time.perf_counter()
        if self.timings is not None:
            self.timings[step] = self.timings.get(step, 0.0) + now - self.last
        self.last = now


def sparse_graph(histograms: sparse.spmatrix, centroids: np.ndarray, rows: np.ndarray, cols: np.ndarray,
                 params: GraphParams, clock: _Clock | None = None) -> SequenceGraph:
    """The sparse graph on the candidate pairs (rows[p] < cols[p]): W+ and W- for those pairs only.

    Pairs whose W+ is 0 (possible for neighbour candidates) are dropped: W is 0 there anyway.
    """
    clock = clock or _Clock(None)
    n = histograms.shape[0]
    plus = pair_shared_cluster_counts(histograms, rows, cols, params.plus_normalization)
    keep = plus > 0
    rows, cols, plus = rows[keep], cols[keep], plus[keep]
    clock("W+ on candidates")
    minus = pair_viewpoint_distance(centroids, rows, cols, params.minus_reduction)
    clock("W- on candidates")
    similarity, distance = sparse_pair_graph(rows, cols, plus, minus, n)
    graph = combine_graph(similarity, distance, params)
    clock("lambda, W, T")
    return graph


def global_cluster_count(n_masks: int, params: GraphParams) -> int:
    """k of the global k-means for ``n_masks`` masks: n_global_clusters, capped at n_masks / min_masks_per_cluster."""
    return max(2, min(params.n_global_clusters, int(n_masks / params.min_masks_per_cluster)))


def resolve_lambda(similarity: np.ndarray, distance: np.ndarray, params: GraphParams,
                   known_auto_lambda: float | None = None) -> float:
    """The lambda of ``params``: the fixed value, or the one auto_lambda picks for this W+ and W- (given as
    ``known_auto_lambda`` by a caller that keeps it up to date, the live graph)."""
    if params.lam == "auto":
        pick = auto_lambda_sparse if sparse.issparse(similarity) else auto_lambda
        lam = pick(similarity, distance, params.target_degree) if known_auto_lambda is None else known_auto_lambda
        return lam if np.isfinite(lam) else 1.0  # no two sequences share a cluster: every weight is 0 anyway
    if isinstance(params.lam, (int, float)) and params.lam > 0:
        return float(params.lam)
    raise ValueError(f"lam must be a positive number or 'auto', got {params.lam!r}")


def combine_graph(similarity: np.ndarray, distance: np.ndarray, params: GraphParams,
                  known_auto_lambda: float | None = None) -> SequenceGraph:
    """W, T^H and lambda from W+ and W- (also what the live grapher calls on its incremental W+ and W-,
    with the auto lambda it keeps up to date).

    Sparse W+ and W- (one common csr pattern) give a sparse graph."""
    lam = resolve_lambda(similarity, distance, params, known_auto_lambda)
    if sparse.issparse(similarity):
        weights = combine_sparse(similarity, distance, lam, binary=params.binary)
        return SequenceGraph(similarity, distance, weights,
                             SparseWalk(sparse_transition_matrix(weights), params.horizon), lam)
    weights = combine(similarity, distance, lam, binary=params.binary)
    walk = walk_distribution(transition_matrix(weights), params.horizon)
    return SequenceGraph(similarity, distance, weights, walk, lam)
