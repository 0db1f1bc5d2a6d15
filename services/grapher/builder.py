"""Build the whole sequence graph from mask features: the grapher's one entry point."""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from common.validation import check_features
from scipy import sparse

from services.grapher.graph import (SparseWalk, _nearest_centroid, auto_lambda, auto_lambda_sparse,
                                    cluster_histograms, combine, combine_sparse, fit_global_kmeans, global_clusters,
                                    global_fit_sample, neighbor_candidates, pair_shared_cluster_counts,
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
    if given, receives the seconds of each step (benches; the sparse path has the most steps).
    :func:`build_graph_from_blocks` builds the same graph from features read in blocks of whole sequences.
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
    clock("global k-means")
    centroids = viewpoint_centroids(features, sequence_index, n_sequences, params.n_viewpoints, seed=seed)
    clock("viewpoint k-means")
    descriptors = (sequence_descriptors(features, sequence_index, n_sequences)
                   if _needs_descriptors(n_sequences, params) else None)   # timed with the candidate pairs
    return graph_from_summaries(histograms, centroids, descriptors, params, clock)


def graph_from_summaries(histograms: sparse.spmatrix, centroids: np.ndarray, descriptors: np.ndarray | None,
                         params: GraphParams, clock: "_Clock | None" = None) -> SequenceGraph:
    """The graph from what the features are reduced to: the (n_sequences, k) global cluster histograms, the
    (n_sequences, n_viewpoints, d) viewpoint centroids and, for neighbour candidates on the sparse path
    (:func:`_needs_descriptors`), the (n_sequences, d) sequence descriptors (else None). The common tail of
    :func:`build_graph` and :func:`build_graph_from_blocks`."""
    clock = clock or _Clock(None)
    n_sequences = histograms.shape[0]
    if use_sparse(n_sequences, params):
        if params.candidates == "neighbors":
            rows, cols = neighbor_candidates(descriptors, params.max_candidates or 64)
        else:
            rows, cols = shared_cluster_candidates(histograms, params.plus_normalization, params.max_candidates)
        clock("candidate pairs")
        return sparse_graph(histograms, centroids, rows, cols, params, clock)
    similarity = shared_cluster_counts(histograms, params.plus_normalization)
    distance = viewpoint_distance(centroids, params.minus_reduction)
    graph = combine_graph(similarity, distance, params)
    clock("W+, W-, lambda, W, T^H")
    return graph


def agreement_graph(phi_graph: SequenceGraph, mid_graph: SequenceGraph, horizon: int) -> SequenceGraph:
    """The graph both features agree on (GraphParams.columns "agreement"): W = sqrt(W_phi W_mid), elementwise,
    and its walk; W+, W- and lambda are phi's, for the record. Both graphs must be over the same sequences and
    both dense or both sparse (as build_graph makes them for one n)."""
    if phi_graph.weights.shape != mid_graph.weights.shape or phi_graph.sparse != mid_graph.sparse:
        raise ValueError(f"the two graphs differ: {phi_graph.weights.shape} {'sparse' if phi_graph.sparse else 'dense'}"
                         f" and {mid_graph.weights.shape} {'sparse' if mid_graph.sparse else 'dense'}")
    if phi_graph.sparse:
        weights = sparse.csr_matrix(phi_graph.weights.multiply(mid_graph.weights)).sqrt()
        weights.eliminate_zeros()
        walk = SparseWalk(sparse_transition_matrix(weights), horizon)
    else:
        weights = np.sqrt(phi_graph.weights * mid_graph.weights)
        walk = walk_distribution(transition_matrix(weights), horizon)
    return SequenceGraph(phi_graph.similarity, phi_graph.distance, weights, walk, phi_graph.lam)


def ours_graph(phi_graph: SequenceGraph, mid_level: np.ndarray, sequence_index: np.ndarray, params: GraphParams,
               seed: int = 0) -> SequenceGraph:
    """The graph of ours' triplets: ``phi_graph`` itself (build_graph of phi) where params.columns is "phi" or
    the masks have no mid-level columns, else its agreement with the graph built the same way on ``mid_level``
    (n_masks, m)."""
    if params.columns == "phi" or mid_level is None or np.shape(mid_level)[1] == 0:
        return phi_graph
    return agreement_graph(phi_graph, build_graph(mid_level, sequence_index, params, seed=seed), params.horizon)


def _needs_descriptors(n_sequences: int, params: GraphParams) -> bool:
    return use_sparse(n_sequences, params) and params.candidates == "neighbors"


def block_seed(seed: int, block: int) -> int:
    """The seed of block ``block``'s viewpoint k-means in :func:`build_graph_from_blocks`: ``seed + block``
    (block 0 gets ``seed`` itself, so that a one-block build equals :func:`build_graph`)."""
    return int(seed) + int(block)


@dataclass
class GraphSummaries:
    """What :func:`summarize_blocks` reduces the features to: each mask's global cluster id and (global)
    sequence, the (n_sequences, k) cluster histograms, the (n_sequences, n_viewpoints, d) viewpoint centroids
    and the (n_sequences, d) sequence descriptors (None unless neighbour candidates need them)."""

    clusters: np.ndarray
    sequence_index: np.ndarray
    histograms: sparse.csr_matrix
    centroids: np.ndarray
    descriptors: np.ndarray | None


def build_graph_from_blocks(read_block: Callable[[int], tuple[np.ndarray, np.ndarray]], block_sizes: Sequence[int],
                            params: GraphParams = GraphParams(), seed: int = 0, timings: dict | None = None,
                            max_fit_samples: int = 10000) -> SequenceGraph:
    """The graph of :func:`build_graph` over features that arrive in blocks of whole sequences, never all at once:
    :func:`summarize_blocks`, then the same tail as build_graph (:func:`graph_from_summaries`)."""
    clock = _Clock(timings)
    summaries = summarize_blocks(read_block, block_sizes, params, seed, clock, max_fit_samples)
    return graph_from_summaries(summaries.histograms, summaries.centroids, summaries.descriptors, params, clock)


def summarize_blocks(read_block: Callable[[int], tuple[np.ndarray, np.ndarray]], block_sizes: Sequence[int],
                     params: GraphParams = GraphParams(), seed: int = 0, timings: "dict | _Clock | None" = None,
                     max_fit_samples: int = 10000) -> GraphSummaries:
    """The :class:`GraphSummaries` of features that arrive in blocks of whole sequences, never all at once.

    ``read_block(b)`` returns block b's ``(features (m_b, d), local_sequence_index (m_b,))``, local indices in
    [0, n_b) with a mask for each (a per-video feature cache, a generator); ``block_sizes[b]`` is m_b, block b's
    number of masks (rows), known before reading it. Block b's sequences are the graph's sequences
    ``n_0 + ... + n_{b-1}`` onwards and its masks the masks ``m_0 + ... + m_{b-1}`` onwards, so the graph is
    the one of :func:`build_graph` on the blocks concatenated, in two passes over the blocks (each is read
    twice, one at a time):

    1. the global k-means' fit sample: the same masks, drawn by the same rule and seed as
       :func:`~services.grapher.graph.global_clusters` (at most ``max_fit_samples`` of all the masks), so its
       centroids are the single-array ones;
    2. per block: every mask's nearest centroid (the cluster histograms), the viewpoint centroids of the
       block's sequences and, for neighbour candidates, their descriptors.

    Only the cluster ids (one int64 per mask), the (n_sequences, n_viewpoints, d) viewpoint centroids and one
    block's features are held. The global cluster ids and histograms equal the single-array ones. The
    viewpoint k-means, though, is seeded per call and batches its sequences by length, so block b's centroids
    are those of ``viewpoint_centroids`` on that block alone with seed :func:`block_seed` (seed + b): with one
    block the graph equals :func:`build_graph`'s bit for bit, with several it is an equally valid draw of the
    viewpoint k-means' random starts. ``timings`` also gets "read blocks", the seconds spent in ``read_block``.
    A block that is empty, not finite, of another dimension than block 0 or whose sequence index is
    inconsistent raises ValueError naming the block.
    """
    sizes = [int(m) for m in block_sizes]
    if not sizes:
        raise ValueError("build_graph_from_blocks needs at least one block")
    for b, m in enumerate(sizes):
        if m <= 0:
            raise ValueError(f"block {b}: block_sizes must be positive numbers of masks, got {m}")
    starts = np.concatenate([[0], np.cumsum(sizes)])
    n_masks = int(starts[-1])
    clock = timings if isinstance(timings, _Clock) else _Clock(timings)

    def read(b: int, dim: int | None, n_block_sequences: int | None) -> tuple[np.ndarray, np.ndarray, int]:
        features, local = read_block(b)
        clock("read blocks")
        features = check_features(features, name=f"block {b} features")
        if len(features) != sizes[b]:
            raise ValueError(f"block {b}: block_sizes[{b}] is {sizes[b]} masks, the block has {len(features)}")
        if dim is not None and features.shape[1] != dim:
            raise ValueError(f"block {b}: features are {features.shape[1]}-d, block 0's are {dim}-d")
        local = np.asarray(local)
        if local.shape != (len(features),) or not np.issubdtype(local.dtype, np.integer):
            raise ValueError(f"block {b}: the sequence index must be {len(features)} integers (one per mask), "
                             f"got shape {local.shape} of {local.dtype}")
        local = local.astype(np.int64, copy=False)
        if local.min() < 0:
            raise ValueError(f"block {b}: negative sequence index {int(local.min())}")
        n_b = int(local.max()) + 1
        if np.any(np.bincount(local, minlength=n_b) == 0):
            raise ValueError(f"block {b}: every local sequence index in [0, {n_b}) needs at least one mask")
        if n_block_sequences is not None and n_b != n_block_sequences:
            raise ValueError(f"block {b}: {n_b} sequences on the second read, {n_block_sequences} on the first")
        return features, local, n_b

    # pass 1: the fit sample (sample[i] is the global mask index of fit row i, in the order drawn)
    sample = global_fit_sample(n_masks, seed, max_fit_samples)
    fit_rows, block_sequences, dim = [], [], None
    fit = None
    for b in range(len(sizes)):
        features, _, n_b = read(b, dim, None)
        if dim is None:
            dim = features.shape[1]
            fit = None if sample is None else np.empty((len(sample), dim), dtype=np.float32)
        block_sequences.append(n_b)
        if sample is None:
            fit_rows.append(features)
        else:
            rows = np.flatnonzero((sample >= starts[b]) & (sample < starts[b + 1]))
            fit[rows] = features[sample[rows] - starts[b]]
        del features
        clock("global k-means")
    n_sequences = sum(block_sequences)
    if n_sequences < 2:
        raise ValueError(f"a graph needs at least 2 sequences, got {n_sequences}")
    if sample is None:
        fit = np.concatenate(fit_rows)
        del fit_rows
    km = fit_global_kmeans(fit, global_cluster_count(n_masks, params), n_masks, seed)
    del fit
    clock("global k-means")

    # pass 2: cluster ids, viewpoint centroids and descriptors, block by block
    sequence_starts = np.concatenate([[0], np.cumsum(block_sequences)])
    clusters = km.labels_.astype(np.int64) if sample is None else np.empty(n_masks, dtype=np.int64)
    sequence_index = np.empty(n_masks, dtype=np.int64)
    centroids = np.empty((n_sequences, params.n_viewpoints, dim), dtype=np.float32)
    descriptors = np.empty((n_sequences, dim), dtype=np.float32) if _needs_descriptors(n_sequences, params) else None
    for b in range(len(sizes)):
        features, local, n_b = read(b, dim, block_sequences[b])
        masks, sequences = slice(starts[b], starts[b + 1]), slice(sequence_starts[b], sequence_starts[b + 1])
        sequence_index[masks] = sequence_starts[b] + local
        if sample is not None:
            clusters[masks] = _nearest_centroid(features, km.cluster_centers_)
        clock("global k-means")
        centroids[sequences] = viewpoint_centroids(features, local, n_b, params.n_viewpoints,
                                                   seed=block_seed(seed, b))
        clock("viewpoint k-means")
        if descriptors is not None:
            descriptors[sequences] = sequence_descriptors(features, local, n_b)
            clock("candidate pairs")
        del features
    histograms = cluster_histograms(clusters, sequence_index, n_sequences, int(clusters.max()) + 1)
    clock("global k-means")
    return GraphSummaries(clusters, sequence_index, histograms, centroids, descriptors)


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
