"""Category labels from embedded masks: the one seam every final clusterer fits.

``label_masks(embeddings, sequence_index, K, seed, method)`` gives every mask
a category in [0, K). The methods (:data:`LABELLINGS`):

- ``sequence-spectral`` (the default): the sequences are partitioned by
  spectral clustering of their descriptors (services.grapher.partition) and
  every mask takes its sequence's label: the masks of one tracked sequence
  are one object. Dense up to PartitionParams.dense_partition_max_sequences
  sequences; above, a sparse kNN graph and its leading eigenvectors only.
- ``mask-kmeans`` (the paper's): k-means with K clusters on the masks, one
  by one.

Offline (rws eval) and live (the grapher) both call it.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import KMeans

from common.validation import check_features
from services.grapher.params import PartitionParams


def category_labels(embeddings: np.ndarray, n_categories: int, seed: int = 0, n_init: int = 10) -> np.ndarray:
    """(n,) cluster id in [0, n_categories) of every embedded mask.

    Raises ValueError when there are fewer masks than categories.
    """
    embeddings = check_features(embeddings, "embeddings")
    if n_categories < 1:
        raise ValueError(f"the number of categories must be >= 1, got {n_categories}")
    if n_categories > len(embeddings):
        raise ValueError(f"cannot form {n_categories} categories from {len(embeddings)} masks")
    km = KMeans(n_clusters=n_categories, n_init=n_init, random_state=seed).fit(embeddings)
    return km.labels_.astype(np.int64)


def sequence_labels(mask_labels: np.ndarray, sequence_index: np.ndarray, n_sequences: int) -> np.ndarray:
    """(n_sequences,) majority label of each sequence's masks (ties: the smallest id; -1 if empty)."""
    mask_labels = np.asarray(mask_labels)
    n_labels = int(mask_labels.max()) + 1 if len(mask_labels) else 1
    votes = np.zeros((n_sequences, n_labels), dtype=np.int64)
    np.add.at(votes, (np.asarray(sequence_index), mask_labels), 1)
    return np.where(votes.sum(axis=1) > 0, votes.argmax(axis=1), -1)


def stable_relabel(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Rename the clusters of ``current`` so they agree best with ``previous``.

    Both are labels of the same items (previous may hold -1 for items it did
    not know). The renaming maximises the number of items keeping their
    label (Hungarian matching on the overlap table); clusters left unmatched
    get ids not used by the matched ones.
    """
    previous, current = np.asarray(previous), np.asarray(current)
    known = previous >= 0
    n_new = int(current.max()) + 1 if len(current) else 0
    n_old = int(previous[known].max()) + 1 if known.any() else 0
    overlap = np.zeros((n_new, max(n_old, 1)), dtype=np.int64)
    np.add.at(overlap, (current[known], previous[known]), 1)
    rows, cols = linear_sum_assignment(-overlap)
    mapping = {int(r): int(c) for r, c in zip(rows, cols) if overlap[r, c] > 0}
    free = (i for i in range(n_new + n_old) if i not in set(mapping.values()))
    for cluster in range(n_new):
        if cluster not in mapping:
            mapping[cluster] = next(free)
    # one lookup table, not a Python loop over the items (3 million masks at 100,000 sequences)
    return np.array([mapping[c] for c in range(n_new)], dtype=np.int64)[current.astype(np.int64)]


LABELLINGS = ("sequence-spectral", "mask-kmeans")


def label_masks(embeddings: np.ndarray, sequence_index: np.ndarray, n_categories: int, seed: int = 0,
                method: str = "sequence-spectral", n_init: int = 10, partition: PartitionParams = PartitionParams(),
                graph_weights: np.ndarray | None = None, mid_level: np.ndarray | None = None,
                shape: np.ndarray | None = None) -> np.ndarray:
    """(n_masks,) category of every embedded mask by one of :data:`LABELLINGS` (see the module docstring).

    ``n_init`` is mask-kmeans's number of restarts; ``partition``,
    ``graph_weights`` (the sequence graph W, used when partition.graph_weight
    > 0), ``mid_level`` (the featurizer's mid-level columns of each mask,
    joined to the embeddings, partition.mid_level_weight) and ``shape`` (each
    mask's depth-shape columns, partition.shape_weight) are sequence-spectral's.
    """
    if method == "mask-kmeans":
        return category_labels(embeddings, n_categories, seed=seed, n_init=n_init)
    if method == "sequence-spectral":
        from services.grapher.partition import sequence_partition
        return sequence_partition(embeddings, sequence_index, n_categories, seed, graph_weights, partition, mid_level,
                                  shape)
    raise ValueError(f"unknown labelling {method!r}; choose from {', '.join(LABELLINGS)}")
