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

Steps 2 and 3 are dense in the number of sequences n (an n x n affinity, a
full eigendecomposition: O(n^2) memory, O(n^3) time). Above
``PartitionParams.dense_partition_max_sequences`` (2,000) the same affinity is
built as a sparse matrix from an exact k-nearest-neighbour search
(:func:`sparse_knn_affinity`, scikit-learn's NearestNeighbors) and only its K
leading eigenvectors are computed (scipy's block solver ``lobpcg``), then
k-means on the n x K rows as before: O(n k) memory. Below the threshold
nothing changed.

:func:`estimate_categories` picks K by clustering stability (Ben-Hur,
Elisseeff & Guyon, PSB 2002; Lange et al., Neural Computation 2004): for
each candidate K, pairs of random 80 % subsamples of the sequences are
clustered by k-means and the two partitions compared on the sequences they
share (adjusted Rand index). A real category structure is reproduced by
independent subsamples, and splitting a category (K too large) is arbitrary
and changes from subsample to subsample; merging two similar categories (K
too small) is often as reproducible as keeping them apart, since the same two
merge every time. Each candidate's ARIs are first averaged with those of its
neighbours K - 1 and K + 1 (weights 1, 2, 1, pair by pair): the curve is flat
and noisy near the true K, and a single K that stands out (two similar
categories merged the same way every time, or a lucky split) is then no
longer chosen over a broad stable range. The K returned is the largest whose
smoothed mean is within half a standard error (over the subsample pairs) of
the highest. It runs on the sequence descriptors of
the generic features Phi, not of the trained Gamma: Gamma is trained to
pull the views of one object together, so in Gamma space single instances
become tight, stable clusters and every stability or eigengap criterion
there counts instances rather than categories (measured: 9-20 on data
with 5 categories). Above ``max_sequences`` (1,000) sequences it runs on a
seeded random subset of them, so its cost is bounded in n. K = 2 is
excluded from the candidates by default (``min_categories=3``), because
the ARI of a two-way split is systematically high whenever the data have
one dominant direction of variation (brightness, size), which says nothing
about categories.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.linalg import eigh
from scipy.sparse.linalg import lobpcg
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score
from sklearn.neighbors import NearestNeighbors

from common.descriptors import SHAPE_COLUMNS
from common.validation import check_features
from services.grapher.params import PartitionParams

DESCRIPTOR_BLOCK = 1 << 16       # masks per block in sequence_descriptors (memory only: the result is the same)
# estimate_categories clusters at most this many sequences (a seeded random subset above it): each of its
# 2 x n_pairs x 18 k-means runs then costs the same at 100,000 sequences as at 1,000; the README's data sets
# (150-550 sequences) are far below, so their estimates are unchanged
STABILITY_MAX_SEQUENCES = 1000
# most_stable_count: the largest K within this many standard errors of the most stable (smoothed) K; 0.5 against
# 1.0 (and against no smoothing) on seven development sets, the README's "Finding K" has the figures
STABILITY_MARGIN = 0.5
# LOBPCG on the sparse normalised affinity: residual tolerance (1e-6 stalled near 1e-6 on the bench's mixture)
# and iterations (a few dozen sufficed; an unconverged result is returned with scipy's warning)
EIGEN_TOL = 1e-5
EIGEN_MAX_ITER = 500


def _l2(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)


def sequence_descriptors(embeddings: np.ndarray, sequence_index: np.ndarray,
                         n_sequences: int | None = None) -> np.ndarray:
    """(n_sequences, d) unit descriptors z_S = normalised mean of the centred, normalised mask embeddings."""
    x = check_features(embeddings, "embeddings")
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    if sequence_index.shape != (len(x),):
        raise ValueError(f"sequence_index must have one entry per mask ({len(x)}), got {sequence_index.shape}")
    n_sequences = int(sequence_index.max()) + 1 if n_sequences is None else int(n_sequences)
    counts = np.bincount(sequence_index, minlength=n_sequences)
    if np.any(counts == 0):
        raise ValueError("every sequence index in [0, n_sequences) needs at least one mask")
    # x_i in blocks of masks, so that the float64 copies stay small next to the features (at 3 million masks
    # of 128-d, whole-array temporaries were 3 GB each); the same operations row by row as on the whole
    # array, and np.add.at adds in mask order either way, so the result is the same bit for bit
    mean = x.mean(axis=0, dtype=np.float64)
    sums = np.zeros((n_sequences, x.shape[1]))
    for start in range(0, len(x), DESCRIPTOR_BLOCK):
        block = slice(start, start + DESCRIPTOR_BLOCK)
        np.add.at(sums, sequence_index[block], _l2(x[block].astype(np.float64) - mean))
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


def sparse_knn_affinity(descriptors: np.ndarray, n_neighbors: int = 10) -> sparse.csr_matrix:
    """:func:`knn_affinity` as an (n, n) csr matrix, from an exact neighbour search: O(n k) memory.

    The k nearest of each item come from scikit-learn's NearestNeighbors (brute force in blocks, a bounded
    heap per row, no n x n array); distances to equidistant neighbours may differ from the dense formula's
    in the last bits, so a tie at the k-th neighbour can be broken the other way."""
    z = np.asarray(descriptors, dtype=np.float64)
    n = len(z)
    if n < 2:
        raise ValueError("an affinity needs at least 2 items")
    k = int(min(max(n_neighbors, 1), n - 1))
    distance, near = NearestNeighbors(n_neighbors=k).fit(z).kneighbors()   # no query: each item not its own
    sigma = np.maximum(distance[:, k - 1], 1e-12)
    rows, cols = np.repeat(np.arange(n), k), near.ravel()
    a = sparse.csr_matrix((np.exp(-distance.ravel() ** 2 / (sigma[rows] * sigma[cols])), (rows, cols)),
                          shape=(n, n))
    return a.maximum(a.T).tocsr()   # j among i's k or i among j's: the value is symmetric


def spectral_embedding(affinity: np.ndarray | sparse.spmatrix, n_components: int,
                       seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(rows, eigenvalues): the ``n_components`` leading eigenvectors of D^-1/2 A D^-1/2 with rows
    L2-normalised, and the eigenvalues in decreasing order: all of them (scipy's dense eigh) for a dense
    affinity; for a sparse one, only the leading ``n_components``, by scipy's LOBPCG from a block drawn with
    ``seed`` (O(n k) memory). A block method, because K well-separated categories make K disconnected parts
    of the kNN graph, i.e. the eigenvalue 1 K times, and a single-vector Lanczos (scipy eigsh) finds only some
    of a repeated eigenvalue's vectors (11 of 20 on the bench's mixture). An item with no edge gets degree 1."""
    if sparse.issparse(affinity):
        a = sparse.csr_matrix(affinity, dtype=np.float64)
        a = (a + a.T) / 2
        degree = np.asarray(a.sum(axis=1)).ravel()
        inv = sparse.diags(1.0 / np.sqrt(np.where(degree > 0, degree, 1.0)))
        start = np.random.default_rng(seed).normal(size=(a.shape[0], n_components))
        values, vectors = lobpcg((inv @ a @ inv).tocsr(), start, largest=True, tol=EIGEN_TOL,
                                 maxiter=EIGEN_MAX_ITER)
        order = np.argsort(values)[::-1]
        return _l2(vectors[:, order]), values[order]
    a = np.asarray(affinity, dtype=np.float64)
    a = (a + a.T) / 2
    degree = a.sum(axis=1)
    inv = 1.0 / np.sqrt(np.where(degree > 0, degree, 1.0))
    values, vectors = eigh(inv[:, None] * a * inv[None, :])
    values, vectors = values[::-1], vectors[:, ::-1]
    return _l2(vectors[:, :n_components]), values


def spectral_partition(affinity: np.ndarray | sparse.spmatrix, n_categories: int, seed: int = 0,
                       n_init: int = 10) -> np.ndarray:
    """(n,) label in [0, n_categories) of each item by normalised spectral clustering (Ng-Jordan-Weiss);
    ``affinity`` dense or sparse (see :func:`spectral_embedding`)."""
    n = affinity.shape[0]
    if not 1 <= n_categories <= n:
        raise ValueError(f"cannot form {n_categories} categories from {n} sequences")
    if n_categories == 1:
        return np.zeros(n, dtype=np.int64)
    rows, _ = spectral_embedding(affinity, n_categories, seed)
    return KMeans(n_clusters=n_categories, n_init=n_init, random_state=seed).fit_predict(rows).astype(np.int64)


def _unit_scaled(x: np.ndarray) -> np.ndarray:
    """``x`` centred on its mean row and divided by the root of its rows' mean squared norm (float64)."""
    x = np.asarray(x, dtype=np.float64)
    x = x - x.mean(axis=0)
    return x / max(float(np.sqrt(np.mean(np.sum(x * x, axis=1)))), 1e-12)


def joint_embedding(embeddings: np.ndarray, mid_level: np.ndarray, weight: float = 1.0,
                    shape: np.ndarray | None = None, shape_weight: float = 0.0) -> np.ndarray:
    """(n, d + m [+ s]) float32 [u(embeddings), weight u(mid_level)[, shape_weight u(shape)]], u centring a part
    and scaling it to unit mean squared norm: each part weighs the same whatever its width and scale (Gamma's 128
    columns, Phi's 1280, the mid-level 112, the 11 depth-shape values). A part with no column or weight 0 is left
    out; where both are, ``embeddings`` unchanged. ``shape`` are filled depth-shape values
    (:func:`filled_shape`), not the wire's columns with their flag.

    Why: Gamma (trained to pull one object's views together) and Phi (the last layer, trained for ImageNet's
    classes) both describe what the object is taken for; the mean of an earlier stage's map describes its parts
    and surface, which separates similar categories that the last layer confuses. On fruits360 it raises the
    leave-one-instance-out 1-NN accuracy of sequence descriptors from 68.2 (Phi) to 75.8 (README). Depth says
    what colour cannot: a plate and a bowl seen from above, a can and a mug of one colour (README)."""
    embeddings = check_features(embeddings, "embeddings")
    parts = []
    for name, said, columns, w in (("mid_level", "mid-level", mid_level, weight),
                                   ("shape", "depth-shape", shape, shape_weight)):
        if columns is None:
            continue
        columns = np.asarray(columns)
        if columns.ndim != 2 or len(columns) != len(embeddings):
            raise ValueError(f"{name} must be (n_masks, m) with n_masks = {len(embeddings)}, got {columns.shape}")
        if columns.shape[1] == 0 or w == 0:
            continue
        if not 0 < w < np.inf:
            raise ValueError(f"the {said} weight must be finite and >= 0, got {w!r}")
        parts.append(w * _unit_scaled(check_features(columns, name)))
    if not parts:
        return embeddings
    return np.concatenate([_unit_scaled(embeddings)] + parts, axis=1).astype(np.float32)


def filled_shape(shape: np.ndarray, sequence_index: np.ndarray) -> np.ndarray | None:
    """(n_masks, SHAPE_COLUMNS - 1) depth-shape values of every mask from the columns ``shape`` (flag first,
    common.descriptors), or None where no mask was described (no depth: the partition goes on without them).

    A mask that was not described (too few depth pixels) takes the mean of the described masks of its
    sequence (the same object), so it adds nothing its sequence's other masks do not say, or of all
    described masks where its sequence has none, so it sits at the centre of the values."""
    shape = np.asarray(shape, dtype=np.float64)
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    if shape.ndim != 2 or shape.shape[1] != SHAPE_COLUMNS or len(shape) != len(sequence_index):
        raise ValueError(f"depth-shape columns must be (n_masks, {SHAPE_COLUMNS}) with n_masks = "
                         f"{len(sequence_index)}, got {shape.shape}")
    if not np.all(np.isfinite(shape)):
        raise ValueError("depth-shape columns hold NaN or infinite values")
    described = shape[:, 0] > 0.5
    if not described.any():
        return None
    values = shape[:, 1:].copy()
    if described.all():
        return values
    n_sequences = int(sequence_index.max()) + 1
    sums = np.zeros((n_sequences, values.shape[1]))
    np.add.at(sums, sequence_index[described], values[described])
    counts = np.bincount(sequence_index[described], minlength=n_sequences)
    means = np.where(counts[:, None] > 0, sums / np.maximum(counts, 1)[:, None], values[described].mean(axis=0))
    values[~described] = means[sequence_index[~described]]
    return values


def sequence_partition(embeddings: np.ndarray, sequence_index: np.ndarray, n_categories: int, seed: int = 0,
                       graph_weights: np.ndarray | None = None, params: PartitionParams = PartitionParams(),
                       mid_level: np.ndarray | None = None, shape: np.ndarray | None = None) -> np.ndarray:
    """(n_masks,) category of every mask: its sequence's label from spectral clustering of the sequences.

    ``embeddings`` (n_masks, d) are Gamma(Phi) (or Phi); ``mid_level``
    (n_masks, m) the featurizer's mid-level columns, joined to them with
    params.mid_level_weight (:func:`joint_embedding`) where given; ``shape``
    (n_masks, SHAPE_COLUMNS) each mask's depth-shape columns, filled
    (:func:`filled_shape`) and joined with params.shape_weight where any mask
    was described;
    ``graph_weights`` the
    sequence graph W (n_sequences, n_sequences; dense or sparse), used when
    params.graph_weight > 0. Up to params.dense_partition_max_sequences sequences the
    affinity is the dense :func:`knn_affinity` with a full eigendecomposition;
    above, the sparse :func:`sparse_knn_affinity` with its leading eigenvectors
    only, so no n x n array is made.
    """
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    values = (filled_shape(shape, sequence_index)
              if shape is not None and np.shape(shape)[1] and params.shape_weight > 0 else None)
    if mid_level is not None or values is not None:
        embeddings = joint_embedding(embeddings, mid_level, params.mid_level_weight, values, params.shape_weight)
    z = sequence_descriptors(embeddings, sequence_index)
    dense = len(z) <= params.dense_partition_max_sequences
    affinity = knn_affinity(z, params.n_neighbors) if dense else sparse_knn_affinity(z, params.n_neighbors)
    if params.graph_weight > 0 and graph_weights is not None:
        if dense:
            w = graph_weights.toarray() if sparse.issparse(graph_weights) else graph_weights
            w = np.asarray(w, dtype=np.float64)
        else:
            w = sparse.csr_matrix(graph_weights, dtype=np.float64)
        if w.shape != affinity.shape:
            raise ValueError(f"graph weights {w.shape} do not match {len(z)} sequences")
        if w.max() > 0:
            affinity = affinity + params.graph_weight * w / w.max()
    return spectral_partition(affinity, n_categories, seed, params.n_init)[sequence_index]


def clustering_stability(descriptors: np.ndarray, n_categories: int, seed: int = 0, n_pairs: int = 10,
                         fraction: float = 0.8, n_init: int = 3) -> float:
    """Mean ARI between k-means partitions of ``n_pairs`` pairs of random subsamples, on their overlap."""
    return float(np.mean(stability_runs(descriptors, n_categories, seed, n_pairs, fraction, n_init)))


def stability_runs(descriptors: np.ndarray, n_categories: int, seed: int = 0, n_pairs: int = 10,
                   fraction: float = 0.8, n_init: int = 3) -> np.ndarray:
    """(n_pairs,) the ARI of each subsample pair behind :func:`clustering_stability`."""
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
    return np.array(scores)


def most_stable_count(runs: dict[int, np.ndarray], margin: float = STABILITY_MARGIN) -> int:
    """K from each candidate's per-pair ARIs (the same subsample pairs for every K).

    Each candidate's ARIs are averaged pair by pair with its neighbours' (K - 1 and K + 1 where they are
    candidates; weights 1, 2, 1, renormalised at the ends of the range). Returns the largest K whose smoothed
    mean is within ``margin`` standard errors (of the most stable K's smoothed ARIs) of the highest. Merging
    two similar categories is as reproducible as keeping them apart, splitting one is not: among candidates
    the subsamples cannot tell apart, the largest merges nothing. The smoothing keeps one K that stands out
    of a flat, noisy curve from winning alone (see the module docstring)."""
    counts = sorted(runs)
    smoothed = {}
    for k in counts:
        weighted = [(w, np.asarray(runs[j], dtype=np.float64)) for j, w in ((k - 1, 1.0), (k, 2.0), (k + 1, 1.0))
                    if j in runs]
        smoothed[k] = sum(w * r for w, r in weighted) / sum(w for w, _ in weighted)
    means = {k: float(np.mean(v)) for k, v in smoothed.items()}
    best = max(counts, key=lambda k: (means[k], -k))
    spread = smoothed[best]
    error = float(spread.std(ddof=1) / np.sqrt(len(spread))) if len(spread) > 1 else 0.0
    return int(max(k for k in counts if means[k] >= means[best] - margin * error))


def estimate_categories(features: np.ndarray, sequence_index: np.ndarray, seed: int = 0,
                        min_categories: int = 3, max_categories: int | None = None, n_pairs: int = 20,
                        pca_dim: int = 64, max_sequences: int = STABILITY_MAX_SEQUENCES
                        ) -> tuple[int, dict[int, float]]:
    """(K, {candidate K: stability}): the number of categories by clustering stability.

    ``features`` (n_masks, d) are the generic features Phi; the sequences'
    descriptors (:func:`sequence_descriptors`) are projected on their top
    ``pca_dim`` principal axes (an exact rotation when n_sequences <= pca_dim;
    it only makes the many k-means runs cheap) and
    K = the largest candidate in [min_categories, max_categories] whose
    :func:`clustering_stability`, smoothed over neighbouring K, is within half
    a standard error of the highest (:func:`most_stable_count`), each from
    ``n_pairs`` = 20 subsample pairs (10 left the curve noisy enough to jump
    to 18 on fruits360 for one seed). max_categories defaults to
    min(20, n_sequences // 6) (at least 2): a category should hold at least
    ~6 sequences (two or more objects seen in a few videos each); above
    that, the videos of one object form clusters as stable as categories and
    the criterion starts counting objects. Above ``max_sequences`` sequences
    the criterion runs on a seeded random subset of that many (the
    descriptors themselves are of all masks): the subsamples' size, and so
    the cost, stay bounded in n.
    """
    z = sequence_descriptors(features, sequence_index)
    if len(z) > max_sequences:
        z = z[np.sort(np.random.default_rng(seed).choice(len(z), max_sequences, replace=False))]
    n = len(z)
    if n < 3:
        raise ValueError(f"too few sequences ({n}) to estimate a number of categories")
    top = max(2, min(20, n // 6)) if max_categories is None else int(max_categories)
    top = min(top, n - 1)
    low = int(min(max(min_categories, 1), top))
    centred = z - z.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    z = centred @ vt[:min(pca_dim, len(vt))].T
    runs = {k: (stability_runs(z, k, seed, n_pairs) if k > 1 else np.zeros(n_pairs)) for k in range(low, top + 1)}
    return most_stable_count(runs), {k: float(np.mean(v)) for k, v in runs.items()}
