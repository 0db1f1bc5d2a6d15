"""The sequence graph kept up to date as sequences arrive, for the live grapher (no Zenoh here).

The offline builder (services.grapher.builder) computes everything from all
masks at once. Here sequences come one batch at a time, and each update
costs only the new rows and columns:

- global clusters (behind W+): the first batch is clustered with the same
  ``global_clusters`` and number of clusters as offline; later masks are assigned to the nearest
  existing centroid, and the clustering is refitted on all masks whenever
  their number has grown by ``refit_growth`` since the last fit (a refit
  recomputes W+ from the new histograms: a sparse product, no distances).
  Right after a refit, W+ equals the offline W+ on the same masks.
- W+ rows/columns of new sequences: their histograms against all
  (``shared_cluster_counts(..., others=)``).
- viewpoint centroids of a new sequence: the same per-sequence k-means as
  offline; W- rows/columns: ``viewpoint_distance(new, others=all)``.
- lambda, W and T^H (``combine_graph``) are derived when triplets are
  sampled, since they change with every new sequence anyway; on the dense
  graph T^H is an n x n matrix power, O(n^3).

Above ``params.dense_max_sequences`` sequences (or with ``backend="sparse"``) the
graph is sparse, as offline (services.grapher.builder.use_sparse): W+ and W- are
kept only for candidate pairs, as a list of unordered pairs, and no n x n array
exists. A new sequence then costs a query of the inverted index cluster ->
(sequence, count) (its W+ with every sequence sharing a cluster with it, so
proportional to those, not to n x n), its top ``max_candidates`` partners, and
W- for those pairs only. Old sequences do not re-rank their partners when a new
one arrives (the offline top-m is symmetric over all pairs); a refit recomputes
the candidate pairs exactly as offline on the new clusters, computing W- only for
pairs it did not have. Triplets are then drawn from the sparse walk
(sampling.random_walk_triplets on a SparseWalk). ``neighbors`` candidates are an
offline option only: the live graph always uses shared clusters.

Category labels: embed every mask with the latest projection, label the masks
with the offline ``label_masks`` (by default the sequence partition of rws
eval's default method: each mask takes its sequence's label), majority per
sequence, and rename the clusters to agree best with the previous refresh
(``stable_relabel``), so a category id keeps its meaning. The live grapher
splits this in two: ``partition_labels`` on ``label_inputs()`` (arrays fixed when
the refresh starts, so it may run off the worker thread while sequences are
added) and ``install_labels`` (the renaming, on the worker thread). Above
PartitionParams.dense_partition_max_sequences sequences that partition is sparse
too (a kNN graph from a neighbour search, its K leading eigenvectors by scipy
lobpcg, k-means on the n x K rows): no n x n array (README, "The graph at scale").
"""
from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, replace

import numpy as np
from scipy import sparse

from common.descriptors import SHAPE_COLUMNS
from common.store import GrowableRows
from common.types import Triplets
from common.validation import check_features
from services.grapher.builder import (GraphParams, SequenceGraph, agreement_graph, combine_graph,
                                      global_cluster_count, use_sparse)
from services.grapher.graph import (_nearest_centroid, _top_per_row, cluster_histograms, extend_pair_graph,
                                    global_clusters, lambda_from_row_ratios, pair_shared_cluster_counts,
                                    pair_viewpoint_distance, row_ratio_statistics, shared_cluster_candidates,
                                    shared_cluster_counts, sparse_pair_graph, viewpoint_centroids, viewpoint_distance)
from services.grapher.labels import label_masks, sequence_labels, stable_relabel
from services.grapher.sampling import mask_triplets, partial_tracks, random_walk_triplets, without_partial_tracks

# 2: the sparse graph's pair list; 3: the mid-level columns; 4: the graph on them (GraphParams.columns
# "agreement"), rebuilt from the mid-level columns when an older state is read
STATE_VERSION = 5     # 5: the masks' depth-shape columns
READABLE_VERSIONS = (1, 2, 3, 4, 5)
AGREEMENT_PREFIX = "agreement_"    # the mid-level graph's arrays in a saved state


class _Square:
    """A growable symmetric (n, n) float64 matrix (capacity grows by a quarter: these are the big arrays)."""

    def __init__(self, data: np.ndarray | None = None):
        self._data = np.zeros((0, 0)) if data is None else np.asarray(data, dtype=np.float64)
        self.n = len(self._data)

    def grow(self, m: int) -> None:
        need = self.n + m
        if need > len(self._data):
            size = max(need, len(self._data) + len(self._data) // 4, 16)
            bigger = np.zeros((size, size))
            bigger[:self.n, :self.n] = self._data[:self.n, :self.n]
            self._data = bigger
        self.n = need

    def set_rows(self, start: int, rows: np.ndarray) -> None:
        """Rows start.. (and, by symmetry, the same columns) from an (m, n) block."""
        self._data[start:self.n, :self.n] = rows
        self._data[:self.n, start:self.n] = rows.T

    def replace(self, full: np.ndarray) -> None:
        self._data[:self.n, :self.n] = full

    @property
    def view(self) -> np.ndarray:
        return self._data[:self.n, :self.n]


class _Pairs:
    """W+ and W- of the sparse graph: unordered candidate pairs (i < j), in growable arrays.

    The csr W+ and W- and each row's lambda statistics are kept between calls and brought up to date from
    the pairs appended since (extend_pair_graph; the rows those pairs touch): at 100,000 sequences and 5.6
    million pairs, sorting every pair again for each triplet batch took most of its 15-23 s."""

    def __init__(self, rows=None, cols=None, plus=None, minus=None):
        self.rows = GrowableRows((), np.int64, rows)
        self.cols = GrowableRows((), np.int64, cols)
        self.plus = GrowableRows((), np.float64, plus)
        self.minus = GrowableRows((), np.float64, minus)
        self._built: tuple[int, int, sparse.csr_matrix, sparse.csr_matrix] | None = None   # (n, pairs, W+, W-)
        self._ratios: tuple[int, int, float, np.ndarray, np.ndarray] | None = None  # (n, pairs, degree, stats)

    def append(self, rows, cols, plus, minus) -> None:
        for store, values in ((self.rows, rows), (self.cols, cols), (self.plus, plus), (self.minus, minus)):
            store.append(values)

    def __len__(self) -> int:
        return self.rows.n

    def matrices(self, n: int) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
        """Symmetric csr W+ and W- of all pairs (sparse_pair_graph's, bit for bit); callers must not change them."""
        built = self._built
        if built is not None and built[:2] == (n, len(self)):
            return built[2], built[3]
        fresh = slice(built[1], len(self)) if built is not None and built[0] <= n else None
        if fresh is not None and np.all(self.cols.view[fresh] >= built[0]):
            plus, minus = extend_pair_graph(built[2], built[3], self.rows.view[fresh], self.cols.view[fresh],
                                            self.plus.view[fresh], self.minus.view[fresh], n)
        else:
            plus, minus = sparse_pair_graph(self.rows.view, self.cols.view, self.plus.view, self.minus.view, n)
        self._built = (n, len(self), plus, minus)
        return plus, minus

    def ratio_statistics(self, n: int, target_degree: float) -> tuple[np.ndarray, np.ndarray]:
        """row_ratio_statistics of matrices(n), recomputed only for the rows of pairs appended since the last call."""
        plus, minus = self.matrices(n)
        kept = self._ratios
        if kept is None or kept[2] != target_degree or kept[0] > n or kept[1] > len(self):
            stats = row_ratio_statistics(plus, minus, target_degree)
        else:
            fresh = slice(kept[1], len(self))
            touched = np.unique(np.concatenate([self.rows.view[fresh], self.cols.view[fresh]]))
            stats = tuple(np.concatenate([old, np.full(n - kept[0], np.nan)]) for old in kept[3:])
            for whole, part in zip(stats, row_ratio_statistics(plus[touched], minus[touched], target_degree)):
                whole[touched] = part
        self._ratios = (n, len(self), target_degree, *stats)
        return stats


class _InvertedIndex:
    """Global cluster -> the sequences with masks in it and how many: the columns of the histograms H."""

    def __init__(self, n_clusters: int):
        self.sequences = [GrowableRows((), np.int64) for _ in range(n_clusters)]
        self.counts = [GrowableRows((), np.float64) for _ in range(n_clusters)]

    @classmethod
    def of(cls, histograms: sparse.spmatrix) -> "_InvertedIndex":
        columns = sparse.csc_matrix(histograms)
        index = cls(columns.shape[1])
        for c in range(columns.shape[1]):
            span = slice(columns.indptr[c], columns.indptr[c + 1])
            index.sequences[c].append(columns.indices[span].astype(np.int64))
            index.counts[c].append(columns.data[span])
        return index

    def add(self, rows: np.ndarray, clusters: np.ndarray, counts: np.ndarray) -> None:
        """Histogram entries (rows[p], clusters[p]) = counts[p] of new sequences."""
        order = np.argsort(clusters, kind="stable")
        rows, clusters, counts = rows[order], clusters[order], counts[order]
        bounds = np.flatnonzero(np.diff(clusters)) + 1
        for r, c, v in zip(np.split(rows, bounds), np.split(clusters, bounds), np.split(counts, bounds)):
            self.sequences[int(c[0])].append(r)
            self.counts[int(c[0])].append(v)

    def shared_counts(self, rows: np.ndarray, clusters: np.ndarray,
                      counts: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(row, partner, W+ count) for every partner sharing a cluster with the given histogram entries."""
        left, right, value = [], [], []
        for r, c, v in zip(rows, clusters, counts):
            partners = self.sequences[int(c)].view
            left.append(np.full(len(partners), r, dtype=np.int64))
            right.append(partners)
            value.append(v * self.counts[int(c)].view)
        if not left:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)
        left, right, value = np.concatenate(left), np.concatenate(right), np.concatenate(value)
        keys, inverse = np.unique(left * (int(right.max()) + 1) + right, return_inverse=True)
        span = int(right.max()) + 1
        return keys // span, keys % span, np.bincount(inverse, weights=value)


@dataclass
class SequenceLabels:
    """One label refresh: the category of every mask and every sequence."""

    mask_labels: np.ndarray      # (n_masks,) int64, in arrival order
    sequence_labels: np.ndarray  # (n_sequences,) int64


@dataclass(frozen=True)
class LabelInputs:
    """What a label refresh reads, as the graph stood when it started.

    Views, not copies (the features are 1.5 GB at 100,000 sequences): a
    GrowableRows only writes rows past its length, and when it reallocates the
    old buffer stays with the views holding it, so these rows never change
    while add() or refit() run beside the refresh.
    """

    features: np.ndarray        # (n_masks, d) float32: Phi
    mask_sequence: np.ndarray   # (n_masks,) int64
    n_sequences: int
    mid_level: np.ndarray | None = None    # (n_masks, m) float32, the featurizer's mid-level columns
    shape: np.ndarray | None = None        # (n_masks, SHAPE_COLUMNS) float32, the depth-shape columns


def partition_labels(embeddings: np.ndarray, mask_sequence: np.ndarray, n_sequences: int, n_categories: int,
                     seed: int, n_init: int = 10, method: str = "sequence-spectral",
                     mid_level: np.ndarray | None = None, shape: np.ndarray | None = None) -> SequenceLabels:
    """K categories of the embedded masks (``method``: one of labels.LABELLINGS, as offline; the sequence
    partition joins ``mid_level`` and the depth-shape columns ``shape`` to the embeddings, as offline) and each
    sequence's majority, in the labeller's own ids. Reads only its arguments, so it may run on another thread."""
    masks = label_masks(embeddings, mask_sequence, n_categories, seed, method, n_init=n_init, mid_level=mid_level,
                        shape=shape)
    return SequenceLabels(masks, sequence_labels(masks, mask_sequence, n_sequences))


def checked_shape(shape: np.ndarray | None, n_masks: int, sequence_id: str) -> np.ndarray | None:
    """(n_masks, SHAPE_COLUMNS) float32 depth-shape columns of one sequence, None where none came (None or no
    column); ValueError naming the sequence for a wrong shape, a value that is not finite or a flag not 0 or 1."""
    if shape is None:
        return None
    shape = np.asarray(shape, dtype=np.float32)
    if shape.shape == (n_masks, 0):
        return None
    if shape.shape != (n_masks, SHAPE_COLUMNS):
        raise ValueError(f"sequence {sequence_id}: {shape.shape} depth-shape columns for {n_masks} masks")
    if not np.all(np.isfinite(shape)) or not np.isin(shape[:, 0], (0.0, 1.0)).all():
        raise ValueError(f"sequence {sequence_id}: depth-shape columns not finite, or a flag not 0 or 1")
    return shape


class IncrementalGraph:
    """Sequences, their mask features and the graph over them, updated one batch at a time.

    Parameters: the offline ``GraphParams``; ``refit_growth`` (refit the global
    clusters when the masks grew by this fraction since the last fit);
    ``seed`` for every k-means.
    """

    def __init__(self, params: GraphParams = GraphParams(), refit_growth: float = 0.25, seed: int = 0):
        if refit_growth <= 0:
            raise ValueError(f"refit_growth must be positive, got {refit_growth}")
        self.params, self.refit_growth, self.seed = params, float(refit_growth), int(seed)
        self.sequence_ids: list[str] = []
        self.camera_ids: list[str] = []
        self.video_ids: list[str] = []
        self._row: dict[str, int] = {}
        self._features: GrowableRows | None = None          # (n_masks, d) float32: Phi
        self._mid_level: GrowableRows | None = None         # (n_masks, m) float32: only the partition reads it
        # (n_masks, 12) depth-shape columns, the partition's too; None until a sequence comes with them (data
        # without depth, the mid-level graph), zero rows ("not described") for the masks that came without
        self._shape: GrowableRows | None = None
        self._mask_sequence = GrowableRows((), np.int64)    # (n_masks,) sequence row of each mask
        self._lengths = GrowableRows((), np.int64)          # (n_sequences,) masks per sequence
        self._cluster = GrowableRows((), np.int64)          # (n_masks,) global cluster of each mask
        self._centroids: np.ndarray | None = None    # (k, d) global cluster centroids
        self._fitted_masks = 0
        self._histograms: sparse.csr_matrix | None = None
        self._viewpoints: GrowableRows | None = None        # (n_sequences, v, d)
        self._plus = _Square()
        self._minus = _Square()
        self._pairs: _Pairs | None = None            # the sparse graph's W+ and W- (None while dense)
        self._index: _InvertedIndex | None = None    # cluster -> sequences, for the sparse graph's new rows
        self.refits = 0
        self.labels: SequenceLabels | None = None
        # GraphParams.columns "agreement": the same graph kept on the mid-level columns, joined with this one's W
        # where triplets are drawn (builder.agreement_graph); it refits on the same schedule, as the masks are the same
        self._mid_graph = (IncrementalGraph(replace(params, columns="phi"), refit_growth, seed)
                           if params.columns == "agreement" else None)

    # ------------------------------------------------------------ sizes and lookups

    @property
    def n_sequences(self) -> int:
        return len(self.sequence_ids)

    @property
    def n_masks(self) -> int:
        return self._mask_sequence.n

    @property
    def dim(self) -> int | None:
        return None if self._features is None else self._features.view.shape[1]

    def __contains__(self, sequence_id: str) -> bool:
        return sequence_id in self._row

    @property
    def masks_since_fit(self) -> int:
        """Masks assigned to the global clusters without having been part of their fit."""
        return self.n_masks - self._fitted_masks

    @property
    def features(self) -> np.ndarray:
        return self._features.view if self._features is not None else np.zeros((0, 0), np.float32)

    @property
    def mid_level(self) -> np.ndarray:
        """(n_masks, m) mid-level columns of the masks (m = 0 where the featurizer sent none)."""
        return self._mid_level.view if self._mid_level is not None else np.zeros((self.n_masks, 0), np.float32)

    @property
    def shape(self) -> np.ndarray:
        """(n_masks, SHAPE_COLUMNS) depth-shape columns of the masks (all 0 for those sent without them), or
        (n_masks, 0) while none came with any."""
        return self._shape.view if self._shape is not None else np.zeros((self.n_masks, 0), np.float32)

    @property
    def mask_sequence(self) -> np.ndarray:
        return self._mask_sequence.view

    @property
    def mask_counts(self) -> np.ndarray:
        return self._lengths.view

    @property
    def cluster_ids(self) -> np.ndarray:
        return self._cluster.view

    @property
    def viewpoints(self) -> np.ndarray:
        """(n_sequences, v, d) viewpoint centroids behind W-."""
        return self._viewpoints.view if self._viewpoints is not None else np.zeros((0, 0, 0), np.float32)

    @property
    def is_sparse(self) -> bool:
        return self._pairs is not None

    @property
    def similarity(self) -> np.ndarray | sparse.csr_matrix:
        """W+: (n, n) float64, or csr on the candidate pairs when the graph is sparse."""
        return self._pairs.matrices(self.n_sequences)[0] if self.is_sparse else self._plus.view

    @property
    def distance(self) -> np.ndarray | sparse.csr_matrix:
        """W-: (n, n) float64, or csr on the candidate pairs when the graph is sparse."""
        return self._pairs.matrices(self.n_sequences)[1] if self.is_sparse else self._minus.view

    # ------------------------------------------------------------ updates

    def add(self, items: list[tuple]) -> int:
        """Add sequences given as (sequence_id, camera_id, video_id, features (n_i, d)[, mid_level (n_i, m)[,
        shape (n_i, SHAPE_COLUMNS)]]).

        ``features`` are Phi, which the graph is built on; ``mid_level`` the
        featurizer's mid-level columns (common.descriptors) and ``shape`` the
        masks' depth-shape columns, both kept for the partition only (none:
        m = 0; no shape: zero rows, "not described"). Sequences already known are skipped (a
        replay after a restart). Returns how many were added. Raises
        ValueError for features that are not finite or not of the graph's
        dimensions.
        """
        fresh, seen = [], set()
        for sequence_id, camera_id, video_id, features, *rest in items:
            if sequence_id in self._row or sequence_id in seen:
                continue
            features = check_features(features, f"features of sequence {sequence_id}")
            mid = np.zeros((len(features), 0), np.float32) if not rest or rest[0] is None else np.asarray(rest[0])
            shape = checked_shape(rest[1] if len(rest) > 1 else None, len(features), sequence_id)
            if mid.ndim != 2 or len(mid) != len(features):
                raise ValueError(f"sequence {sequence_id}: {mid.shape} mid-level columns for {len(features)} masks")
            if mid.shape[1]:
                mid = check_features(mid, f"mid-level columns of sequence {sequence_id}")
            dims = (features.shape[1], mid.shape[1])
            if self.dim is not None and dims != (self.dim, self.mid_level.shape[1]):
                raise ValueError(f"sequence {sequence_id}: features have {dims[0]} dimensions and {dims[1]} "
                                 f"mid-level columns, the graph has {self.dim} and {self.mid_level.shape[1]}")
            if fresh and dims != (fresh[0][3].shape[1], fresh[0][4].shape[1]):
                raise ValueError(f"sequence {sequence_id}: features differ in dimension within one batch")
            seen.add(sequence_id)
            fresh.append((sequence_id, camera_id, video_id, features, mid.astype(np.float32, copy=False), shape))
        if not fresh:
            return 0
        start = self.n_sequences
        new_features = np.concatenate([f for *_, f, _, _ in fresh])
        lengths = np.array([len(f) for *_, f, _, _ in fresh], dtype=np.int64)
        local_sequence = np.repeat(np.arange(len(fresh)), lengths)
        if self._features is None:
            self._features = GrowableRows((new_features.shape[1],), np.float32)
            self._mid_level = GrowableRows((fresh[0][4].shape[1],), np.float32)
            self._viewpoints = GrowableRows((self.params.n_viewpoints, new_features.shape[1]), np.float32)
        for sequence_id, camera_id, video_id, *_ in fresh:
            self._row[sequence_id] = len(self.sequence_ids)
            self.sequence_ids.append(sequence_id)
            self.camera_ids.append(camera_id)
            self.video_ids.append(video_id)
        self._features.append(new_features)
        self._mid_level.append(np.concatenate([m for *_, m, _ in fresh]))
        if self._shape is None and any(shape is not None for *_, shape in fresh):
            self._shape = GrowableRows((SHAPE_COLUMNS,), np.float32,
                                       np.zeros((self.n_masks, SHAPE_COLUMNS), np.float32))
        if self._shape is not None:
            self._shape.append(np.concatenate([np.zeros((len(f), SHAPE_COLUMNS), np.float32) if shape is None
                                               else shape for *_, f, _, shape in fresh]))
        self._mask_sequence.append(local_sequence + start)
        self._lengths.append(lengths)
        self._viewpoints.append(viewpoint_centroids(new_features, local_sequence, len(fresh),
                                                    self.params.n_viewpoints, seed=self.seed))
        if self._mid_graph is not None and fresh[0][4].shape[1]:
            self._mid_graph.add([(sequence_id, camera_id, video_id, mid)
                                 for sequence_id, camera_id, video_id, _, mid, _ in fresh])
        if self.is_sparse or use_sparse(self.n_sequences, self.params):
            self._add_sparse(start, new_features, local_sequence, len(fresh))
            return len(fresh)
        self._plus.grow(len(fresh))
        self._minus.grow(len(fresh))
        distance = viewpoint_distance(self._viewpoints.view[start:], self.params.minus_reduction,
                                      others=self._viewpoints.view)
        block = distance[:, start:]
        distance[:, start:] = np.minimum(block, block.T)  # as the full matrix: symmetric, zero diagonal
        distance[np.arange(len(fresh)), start + np.arange(len(fresh))] = 0.0
        self._minus.set_rows(start, distance)
        if self._centroids is None or self.n_masks >= self._fitted_masks * (1 + self.refit_growth):
            self._refit_own()
        else:
            ids = _nearest_centroid(new_features, self._centroids)
            self._cluster.append(ids)
            rows = cluster_histograms(ids, local_sequence, len(fresh), len(self._centroids))
            self._histograms = sparse.vstack([self._histograms, rows], format="csr")
            self._plus.set_rows(start, shared_cluster_counts(rows, self.params.plus_normalization,
                                                             others=self._histograms))
        return len(fresh)

    def refit(self) -> None:
        """Cluster all masks afresh (as offline) and recompute W+ from the new histograms (of the mid-level
        graph too)."""
        self._refit_own()
        if self._mid_graph is not None and self._mid_graph.n_sequences:
            self._mid_graph.refit()

    def _refit_own(self) -> None:
        ids = global_clusters(self.features, global_cluster_count(self.n_masks, self.params), seed=self.seed)
        k = int(ids.max()) + 1
        counts = np.bincount(ids, minlength=k).astype(np.float64)
        sums = np.zeros((k, self.dim))
        np.add.at(sums, ids, self.features)
        # the mean of each cluster's masks: where later masks are assigned
        self._centroids = (sums / np.maximum(counts, 1)[:, None]).astype(np.float32)
        self._cluster = GrowableRows((), np.int64, ids)
        self._fitted_masks = self.n_masks
        self._histograms = cluster_histograms(ids, self.mask_sequence, self.n_sequences, k)
        if self.is_sparse or use_sparse(self.n_sequences, self.params):
            self._sparse_from_histograms()
        else:
            self._plus.replace(shared_cluster_counts(self._histograms, self.params.plus_normalization))
        self.refits += 1

    # ------------------------------------------------------------ the sparse graph

    def _sparse_from_histograms(self) -> None:
        """Candidate pairs, W+ and W- from the current histograms, as offline; W- is reused where known
        (from the previous pair list, or from the dense W- when the graph turns sparse)."""
        p = self.params
        rows, cols = shared_cluster_candidates(self._histograms, p.plus_normalization, p.max_candidates)
        plus = pair_shared_cluster_counts(self._histograms, rows, cols, p.plus_normalization)
        minus = np.full(len(rows), np.nan)
        if self.is_sparse and len(self._pairs):
            n = self.n_sequences
            old_keys = self._pairs.rows.view * n + self._pairs.cols.view
            order = np.argsort(old_keys)
            at = np.minimum(np.searchsorted(old_keys[order], rows * n + cols), len(order) - 1)
            known = old_keys[order][at] == rows * n + cols
            minus[known] = self._pairs.minus.view[order[at[known]]]
        elif not self.is_sparse and self._minus.n:
            old = rows < self._minus.n
            old &= cols < self._minus.n
            minus[old] = self._minus.view[rows[old], cols[old]]
        missing = np.isnan(minus)
        minus[missing] = pair_viewpoint_distance(self.viewpoints, rows[missing], cols[missing], p.minus_reduction)
        self._pairs = _Pairs(rows, cols, plus, minus)
        self._index = _InvertedIndex.of(self._histograms)
        self._plus, self._minus = _Square(), _Square()   # the dense arrays are gone for good

    def _add_sparse(self, start: int, new_features: np.ndarray, local_sequence: np.ndarray, m: int) -> None:
        """add() on the sparse graph: new sequences' candidate pairs and their W+ and W- only."""
        if self._centroids is None or self.n_masks >= self._fitted_masks * (1 + self.refit_growth):
            self._refit_own()   # sparse from here on
            return
        if not self.is_sparse:   # the graph has just grown past dense_max_sequences: turn sparse
            self._sparse_from_histograms()   # the histograms of the sequences before this batch
        ids = _nearest_centroid(new_features, self._centroids)
        self._cluster.append(ids)
        self._histograms = None   # the inverted index stands in for H until the next refit
        rows = cluster_histograms(ids, local_sequence, m, len(self._centroids)).tocoo()
        seq, clusters, counts = rows.row.astype(np.int64) + start, rows.col.astype(np.int64), rows.data
        self._index.add(seq, clusters, counts)
        left, right, value = self._index.shared_counts(seq, clusters, counts)
        off = left != right
        left, right, value = left[off], right[off], value[off]
        if self.params.plus_normalization == "fraction":
            lengths = self.mask_counts
            value = value / np.maximum(lengths[left].astype(np.float64) * lengths[right], 1.0)
        if self.params.max_candidates > 0:   # entries come sorted by (left, right): the offline selection
            keep = _top_per_row(left - start, value, self.params.max_candidates, m)
            left, right, value = left[keep], right[keep], value[keep]
        # unordered pairs, once: a pair of two new sequences may come from both ends
        lo, hi = np.minimum(left, right), np.maximum(left, right)
        keys, first = np.unique(lo * self.n_sequences + hi, return_index=True)
        lo, hi, value = keys // self.n_sequences, keys % self.n_sequences, value[first]
        minus = pair_viewpoint_distance(self.viewpoints, lo, hi, self.params.minus_reduction)
        self._pairs.append(lo, hi, value, minus)

    # ------------------------------------------------------------ walks and labels

    def graph(self) -> SequenceGraph:
        """lambda, W and T^H of the current W+ and W- (the offline combine step); with the mid-level graph
        (GraphParams.columns "agreement", the featurizer sending the columns), the two graphs' agreement, as
        offline (builder.ours_graph)."""
        own = self._own_graph()
        if self._mid_graph is not None and self._mid_graph.n_sequences == self.n_sequences:
            return agreement_graph(own, self._mid_graph._own_graph(), self.params.horizon)
        return own

    def _own_graph(self) -> SequenceGraph:
        if self.n_sequences < 2:
            raise ValueError(f"a graph needs at least 2 sequences, got {self.n_sequences}")
        if self.is_sparse:
            n = self.n_sequences
            auto = (lambda_from_row_ratios(*self._pairs.ratio_statistics(n, self.params.target_degree))
                    if self.params.lam == "auto" else None)
            return combine_graph(*self._pairs.matrices(n), self.params, known_auto_lambda=auto)
        return combine_graph(self.similarity, self.distance, self.params)

    def sample_triplets(self, n_triplets: int, seed: int, positive_self: bool = True) -> tuple[Triplets, Triplets]:
        """(sequence triplets, mask triplets) from random walks on the current graph, as offline (ours: partial
        tracks are neither anchor nor positive, see GraphParams.partial_track_share)."""
        graph = self.graph()
        sequences = random_walk_triplets(graph.walk, graph.weights, n_triplets, seed, positive_self)
        sequences = without_partial_tracks(sequences, partial_tracks(self.mask_counts, self.params.partial_track_share))
        return sequences, mask_triplets(sequences, self.mask_sequence, seed=seed)

    def mask_offsets(self, masks: np.ndarray) -> np.ndarray:
        """(m, 2) rows [sequence row, offset within the sequence] of mask indices."""
        masks = np.asarray(masks, dtype=np.int64)
        starts = np.concatenate([[0], np.cumsum(self.mask_counts)[:-1]]).astype(np.int64)
        rows = self.mask_sequence[masks]
        return np.stack([rows, masks - starts[rows]], axis=1)

    def label_inputs(self) -> LabelInputs:
        """The masks and sequences as they stand, for a refresh that runs while the graph grows."""
        return LabelInputs(self.features, self.mask_sequence, self.n_sequences, self.mid_level, self.shape)

    def install_labels(self, fresh: SequenceLabels) -> SequenceLabels:
        """Make ``fresh`` (labels of the first len(fresh.sequence_labels) sequences) the current labels, renamed
        to agree with the previous refresh."""
        n = len(fresh.sequence_labels)
        previous = np.full(n, -1, dtype=np.int64)
        if self.labels is not None:
            previous[:len(self.labels.sequence_labels)] = self.labels.sequence_labels
        # masks do not vote (-1) but are renamed with the mapping the sequences choose
        renamed = stable_relabel(np.concatenate([previous, np.full(len(fresh.mask_labels), -1)]),
                                 np.concatenate([fresh.sequence_labels, fresh.mask_labels]))
        self.labels = SequenceLabels(renamed[n:], renamed[:n])
        return self.labels

    def relabel(self, embeddings: np.ndarray, n_categories: int, seed: int, n_init: int = 10,
                method: str = "sequence-spectral") -> SequenceLabels:
        """K categories from the embedded masks (``method``: one of labels.LABELLINGS, as offline), renamed to
        agree with the previous refresh: partition_labels then install_labels, at once."""
        if len(embeddings) != self.n_masks:
            raise ValueError(f"{len(embeddings)} embeddings for {self.n_masks} masks")
        return self.install_labels(partition_labels(embeddings, self.mask_sequence, self.n_sequences, n_categories,
                                                    seed, n_init, method, self.mid_level, self.shape))

    # ------------------------------------------------------------ persistence

    def save(self, path: str, extra: dict | None = None) -> None:
        """Write the whole state to ``path`` (npz, atomically); ``extra`` is JSON kept alongside."""
        meta, arrays = self._state(extra)
        if self._mid_graph is not None:
            meta["agreement"], mid_arrays = self._mid_graph._state(None)
            arrays.update({AGREEMENT_PREFIX + name: value for name, value in mid_arrays.items()})
        tmp = f"{path}.tmp.npz"
        np.savez(tmp, meta=json.dumps(meta), **arrays)
        os.replace(tmp, path)

    def _state(self, extra: dict | None) -> tuple[dict, dict]:
        meta = {"version": STATE_VERSION, "params": asdict(self.params), "refit_growth": self.refit_growth,
                "seed": self.seed, "sequence_ids": self.sequence_ids, "camera_ids": self.camera_ids,
                "video_ids": self.video_ids, "fitted_masks": self._fitted_masks, "refits": self.refits,
                "extra": extra or {}}
        empty = np.zeros(0)
        arrays = {"features": self.features, "mid_level": self.mid_level, "shape": self.shape,
                  "mask_sequence": self.mask_sequence, "lengths": self.mask_counts,
                  "cluster": self.cluster_ids,
                  "centroids": self._centroids if self._centroids is not None else empty,
                  "viewpoints": self.viewpoints,
                  "plus": empty if self.is_sparse else self.similarity,
                  "minus": empty if self.is_sparse else self.distance,
                  **({f"pairs_{name}": getattr(self._pairs, name).view for name in ("rows", "cols", "plus", "minus")}
                     if self.is_sparse else {}),
                  "mask_labels": self.labels.mask_labels if self.labels is not None else empty,
                  "sequence_labels": self.labels.sequence_labels if self.labels is not None else empty}
        return meta, arrays

    @classmethod
    def load(cls, path: str) -> tuple["IncrementalGraph", dict]:
        """The graph saved at ``path`` and its ``extra`` dict; ValueError if it is not one."""
        try:
            with np.load(path) as z:
                meta = json.loads(str(z["meta"]))
                arrays = {k: z[k] for k in z.files if k != "meta"}
        except (OSError, KeyError, ValueError) as exc:
            raise ValueError(f"{path}: not a readable grapher state ({exc})") from None
        if meta.get("version") not in READABLE_VERSIONS:
            raise ValueError(f"{path}: state version {meta.get('version')!r}, this build reads "
                             f"{', '.join(map(str, READABLE_VERSIONS))}")
        own = {k: v for k, v in arrays.items() if not k.startswith(AGREEMENT_PREFIX)}
        graph = cls._from_state(meta, own)
        if graph._mid_graph is not None and "agreement" in meta and len(own) < len(arrays):
            graph._mid_graph = cls._from_state(meta["agreement"], {k[len(AGREEMENT_PREFIX):]: v for k, v in arrays.items()
                                                                   if k.startswith(AGREEMENT_PREFIX)})
        elif graph._mid_graph is not None and graph.mid_level.shape[1]:   # saved before version 4: built afresh
            starts = np.concatenate([[0], np.cumsum(graph.mask_counts)]).astype(np.int64)
            graph._mid_graph.add([(sid, cam, vid, graph.mid_level[starts[i]:starts[i + 1]]) for i, (sid, cam, vid)
                                  in enumerate(zip(graph.sequence_ids, graph.camera_ids, graph.video_ids))])
        return graph, meta["extra"]

    @classmethod
    def _from_state(cls, meta: dict, arrays: dict) -> "IncrementalGraph":
        graph = cls(GraphParams(**meta["params"]), meta["refit_growth"], meta["seed"])
        graph.sequence_ids, graph.camera_ids, graph.video_ids = meta["sequence_ids"], meta["camera_ids"], meta["video_ids"]
        graph._row = {s: i for i, s in enumerate(graph.sequence_ids)}
        if graph.sequence_ids:
            graph._features = GrowableRows(arrays["features"].shape[1:], np.float32, arrays["features"])
            mid = arrays.get("mid_level", np.zeros((len(arrays["features"]), 0), np.float32))   # none before v3
            graph._mid_level = GrowableRows(mid.shape[1:], np.float32, mid)
            shape = arrays.get("shape")    # none before version 5, and (n, 0) while none came
            if shape is not None and shape.shape[1:] == (SHAPE_COLUMNS,):
                graph._shape = GrowableRows((SHAPE_COLUMNS,), np.float32, shape)
            graph._viewpoints = GrowableRows(arrays["viewpoints"].shape[1:], np.float32, arrays["viewpoints"])
            graph._mask_sequence = GrowableRows((), np.int64, arrays["mask_sequence"])
            graph._lengths = GrowableRows((), np.int64, arrays["lengths"])
            graph._cluster = GrowableRows((), np.int64, arrays["cluster"])
            graph._centroids = arrays["centroids"].astype(np.float32)
            graph._histograms = cluster_histograms(graph.cluster_ids, graph.mask_sequence, graph.n_sequences,
                                                   len(graph._centroids))
            if "pairs_rows" in arrays:
                graph._pairs = _Pairs(*(arrays[f"pairs_{name}"] for name in ("rows", "cols", "plus", "minus")))
                graph._index = _InvertedIndex.of(graph._histograms)
            else:
                graph._plus, graph._minus = _Square(arrays["plus"]), _Square(arrays["minus"])
        graph._fitted_masks, graph.refits = meta["fitted_masks"], meta["refits"]
        if len(arrays["sequence_labels"]):
            graph.labels = SequenceLabels(arrays["mask_labels"].astype(np.int64),
                                          arrays["sequence_labels"].astype(np.int64))
        return graph
