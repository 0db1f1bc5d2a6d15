"""Sequence-level category partition and an estimate of the number of categories K.

Every mask of one tracked sequence shows the same object, so it must get the
same category. The paper clusters masks one by one (k-means on Gamma(Phi)),
which lets the masks of one sequence land in different clusters and lets
the many views of one object outweigh everything else. Here the sequences
are clustered instead, and each mask inherits its sequence's label:

1. :func:`sequence_descriptors`: each mask's embedding e_i (Gamma(Phi), or
   Phi itself) is centred on the mean over all masks and L2-normalised,
   x_i = (e_i - mean) / ||e_i - mean||; a sequence S is described by
   z_S = mean_{i in S} x_i / ||mean_{i in S} x_i||. The centring removes
   the component every mask shares (a CNN's pooled features are all
   positive), the two normalisations make the descriptor a direction, so
   long sequences and bright images do not dominate (cosine geometry, as
   the pretrained features are compared).
2. :func:`knn_affinity`: a symmetric k-nearest-neighbour Gaussian affinity
   with local scaling (Zelnik-Manor & Perona, NIPS 2004):
   A_ij = exp(-d_ij^2 / (sigma_i sigma_j)) if j is among the k nearest of i
   or i among those of j, else 0; sigma_i = distance of i to its k-th
   neighbour. Local scaling adapts the kernel width to the density around
   each sequence, so there is no global bandwidth to set. Optionally the
   normalised sequence graph W / max(W) is added (``graph_weight``).
3. :func:`spectral_partition`: normalised spectral clustering (Ng, Jordan &
   Weiss, NIPS 2001): the K leading eigenvectors of D^-1/2 A D^-1/2, rows
   L2-normalised, k-means with ``n_init`` seeded restarts.

:func:`estimate_categories` picks K by clustering stability (Ben-Hur,
Elisseeff & Guyon, PSB 2002; Lange et al., Neural Computation 2004): for
each candidate K, pairs of random 80 % subsamples of the sequences are
clustered by k-means and the two partitions compared on the sequences they
share (adjusted Rand index); K with the highest mean ARI is returned. A
real category structure is reproduced by independent subsamples; splitting
a category (K too large) or merging two (K too small) is arbitrary and
changes from subsample to subsample. It runs on the sequence descriptors of
the generic features Phi, not of the trained Gamma: Gamma is trained to
pull the views of one object together, so in Gamma space single instances
become tight, stable clusters and every stability or eigengap criterion
there counts instances rather than categories (measured: 9-20 on data
with 5 categories). K = 2 is excluded from the candidates by default
(``min_categories=3``), because the ARI of a two-way split is
systematically high whenever the data have one dominant direction of
variation (brightness, size), which says nothing about categories.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import eigh
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score

from common.validation import check_features
from services.grapher.params import PartitionParams


def _l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def sequence_descriptors(embeddings: np.ndarray, sequence_index: np.ndarray,
                         n_sequences: int | None = None) -> np.ndarray:
    """(n_sequences, d) unit descriptors z_S = normalised mean of the centred, normalised mask embeddings."""
    x = check_features(embeddings, "embeddings").astype(np.float64)
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    if sequence_index.shape != (len(x),):
        raise ValueError(f"sequence_index must have one entry per mask ({len(x)}), got {sequence_index.shape}")
    n_sequences = int(sequence_index.max()) + 1 if n_sequences is None else int(n_sequences)
    counts = np.bincount(sequence_index, minlength=n_sequences)
    if np.any(counts == 0):
        raise ValueError("every sequence index in [0, n_sequences) needs at least one mask")
    x = _l2(x - x.mean(axis=0))
    sums = np.zeros((n_sequences, x.shape[1]))
    np.add.at(sums, sequence_index, x)
    return _l2(sums / counts[:, None])


def knn_affinity(descriptors: np.ndarray, n_neighbors: int = 10) -> np.ndarray:
    """(n, n) symmetric self-tuning kNN Gaussian affinity (zero diagonal), see the module docstring."""
    z = np.asarray(descriptors, dtype=np.float64)
    n = len(z)
    if n < 2:
        raise ValueError("an affinity needs at least 2 items")
    k = int(min(max(n_neighbors, 1), n - 1))
    sq = np.sum(z * z, axis=1)
    d = np.sqrt(np.maximum(sq[:, None] + sq[None, :] - 2 * z @ z.T, 0.0))
    np.fill_diagonal(d, 0.0)
    order = np.argsort(d + np.diag(np.full(n, np.inf)), axis=1, kind="stable")  # self last
    sigma = np.maximum(d[np.arange(n), order[:, k - 1]], 1e-12)
    near = np.zeros((n, n), dtype=bool)
    near[np.repeat(np.arange(n), k), order[:, :k].ravel()] = True
    near |= near.T
    a = np.where(near, np.exp(-d ** 2 / np.outer(sigma, sigma)), 0.0)
    np.fill_diagonal(a, 0.0)
    return a


def spectral_embedding(affinity: np.ndarray, n_components: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows, eigenvalues): the ``n_components`` leading eigenvectors of D^-1/2 A D^-1/2 with rows
    L2-normalised, and all eigenvalues in decreasing order. An item with no edge gets degree 1."""
    a = np.asarray(affinity, dtype=np.float64)
    a = (a + a.T) / 2
    degree = a.sum(axis=1)
    inv = 1.0 / np.sqrt(np.where(degree > 0, degree, 1.0))
    values, vectors = eigh(inv[:, None] * a * inv[None, :])
    values, vectors = values[::-1], vectors[:, ::-1]
    return _l2(vectors[:, :n_components]), values


def spectral_partition(affinity: np.ndarray, n_categories: int, seed: int = 0, n_init: int = 10) -> np.ndarray:
    """(n,) label in [0, n_categories) of each item by normalised spectral clustering (Ng-Jordan-Weiss)."""
    n = len(affinity)
    if not 1 <= n_categories <= n:
        raise ValueError(f"cannot form {n_categories} categories from {n} sequences")
    if n_categories == 1:
        return np.zeros(n, dtype=np.int64)
    rows, _ = spectral_embedding(affinity, n_categories)
    return KMeans(n_clusters=n_categories, n_init=n_init, random_state=seed).fit_predict(rows).astype(np.int64)


def sequence_partition(embeddings: np.ndarray, sequence_index: np.ndarray, n_categories: int, seed: int = 0,
                       graph_weights: np.ndarray | None = None, params: PartitionParams = PartitionParams()
                       ) -> np.ndarray:
    """(n_masks,) category of every mask: its sequence's label from spectral clustering of the sequences.

    ``embeddings`` (n_masks, d) are Gamma(Phi) (or Phi); ``graph_weights`` the
    sequence graph W (n_sequences, n_sequences), used when params.graph_weight > 0.
    """
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    z = sequence_descriptors(embeddings, sequence_index)
    affinity = knn_affinity(z, params.n_neighbors)
    if params.graph_weight > 0 and graph_weights is not None:
        w = np.asarray(graph_weights, dtype=np.float64)
        if w.shape != affinity.shape:
            raise ValueError(f"graph weights {w.shape} do not match {len(z)} sequences")
        if w.max() > 0:
            affinity = affinity + params.graph_weight * w / w.max()
    return spectral_partition(affinity, n_categories, seed, params.n_init)[sequence_index]


def clustering_stability(descriptors: np.ndarray, n_categories: int, seed: int = 0, n_pairs: int = 10,
                         fraction: float = 0.8, n_init: int = 3) -> float:
    """Mean ARI between k-means partitions of ``n_pairs`` pairs of random subsamples, on their overlap."""
    z = np.asarray(descriptors, dtype=np.float64)
    n = len(z)
    size = max(n_categories + 1, int(round(fraction * n)))
    if size > n:
        raise ValueError(f"too few items ({n}) to test {n_categories} categories")
    rng = np.random.default_rng(seed)
    scores = []
    for b in range(n_pairs):
        first, second = rng.choice(n, size, replace=False), rng.choice(n, size, replace=False)
        shared = np.intersect1d(first, second)
        a = KMeans(n_categories, n_init=n_init, random_state=seed * 1000 + 2 * b).fit(z[first]).predict(z[shared])
        c = KMeans(n_categories, n_init=n_init, random_state=seed * 1000 + 2 * b + 1).fit(z[second]).predict(
            z[shared])
        scores.append(adjusted_rand_score(a, c))
    return float(np.mean(scores))


def estimate_categories(features: np.ndarray, sequence_index: np.ndarray, seed: int = 0,
                        min_categories: int = 3, max_categories: int | None = None, n_pairs: int = 20,
                        pca_dim: int = 64) -> tuple[int, dict[int, float]]:
    """(K, {candidate K: stability}): the number of categories by clustering stability.

    ``features`` (n_masks, d) are the generic features Phi; the sequences'
    descriptors (:func:`sequence_descriptors`) are projected on their top
    ``pca_dim`` principal axes (an exact rotation when n_sequences <= pca_dim;
    it only makes the many k-means runs cheap) and
    K = argmax over [min_categories, max_categories] of
    :func:`clustering_stability` (ties: the smaller K), each from
    ``n_pairs`` = 20 subsample pairs (10 left the curve noisy enough to jump
    to 18 on fruits360 for one seed). max_categories defaults to
    min(20, n_sequences // 6) (at least 2): a category should hold at least
    ~6 sequences (two or more objects seen in a few videos each); above
    that, the videos of one object form clusters as stable as categories and
    the criterion starts counting objects.
    """
    z = sequence_descriptors(features, sequence_index)
    n = len(z)
    if n < 3:
        raise ValueError(f"too few sequences ({n}) to estimate a number of categories")
    top = max(2, min(20, n // 6)) if max_categories is None else int(max_categories)
    top = min(top, n - 1)
    low = int(min(max(min_categories, 1), top))
    centred = z - z.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    z = centred @ vt[:min(pca_dim, len(vt))].T
    scores = {k: (clustering_stability(z, k, seed, n_pairs) if k > 1 else 0.0) for k in range(low, top + 1)}
    best = max(scores, key=lambda k: (scores[k], -k))
    return int(best), scores
