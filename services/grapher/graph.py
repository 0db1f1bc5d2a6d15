"""The similarity graph over mask sequences (paper, section "Similarity Graph Construction").

Inputs everywhere are ``features`` (n_masks, d) float and ``sequence_index``
(n_masks,) int in [0, n_sequences): which sequence each mask belongs to.

- W+ (:func:`shared_cluster_counts`): masks of all sequences are clustered into
  many global k-means clusters; W+(i, j) counts the pairs of masks, one from
  each sequence, that fall in the same cluster. With per-sequence cluster
  histograms H (n_sequences, k) that is exactly H @ H.T, so no loop over pairs.
- W- (:func:`viewpoint_distance`): each sequence is reduced to a few viewpoint
  centroids by k-means; W-(i, j) is the cost of the optimal one-to-one
  assignment between the two centroid sets.
- W = max(lambda * W+ - W-, 0) (:func:`combine`), then the row-stochastic T and
  its H-step power (:func:`walk_distribution`).
"""
from __future__ import annotations

import functools
import itertools
import math

import numpy as np
import torch
from scipy import sparse
from scipy.optimize import linear_sum_assignment
from sklearn.cluster import KMeans

from common.validation import check_features


def global_clusters(features: np.ndarray, n_clusters: int = 500, seed: int = 0,
                    max_fit_samples: int = 10000, max_iter: int = 30) -> np.ndarray:
    """Cluster id (n_masks,) of every mask among ``n_clusters`` global k-means clusters.

    k is capped at the number of distinct masks. Above ``max_fit_samples``
    masks the centroids are fitted on a seeded random subset and every mask is
    then assigned to its nearest centroid, which keeps 200,000 masks tractable.
    """
    features = check_features(features)
    n = len(features)
    sample = global_fit_sample(n, seed, max_fit_samples)
    km = fit_global_kmeans(features if sample is None else features[sample], n_clusters, n, seed, max_iter)
    if sample is None:
        return km.labels_.astype(np.int64)
    return _nearest_centroid(features, km.cluster_centers_)


def global_fit_sample(n_masks: int, seed: int = 0, max_fit_samples: int = 10000) -> np.ndarray | None:
    """The masks :func:`global_clusters` fits its k-means on: None (all of them) up to ``max_fit_samples``
    masks, else ``max_fit_samples`` indices drawn without replacement by a generator seeded with ``seed``,
    in the order drawn (the order of the fit rows, which the random k-means start depends on)."""
    if n_masks <= max_fit_samples:
        return None
    return np.random.default_rng(seed).choice(n_masks, max_fit_samples, replace=False)


def fit_global_kmeans(fit: np.ndarray, n_clusters: int, n_masks: int, seed: int = 0, max_iter: int = 30) -> KMeans:
    """The global k-means of :func:`global_clusters` fitted on ``fit`` (its fit sample of ``n_masks`` masks)."""
    k = max(1, min(int(n_clusters), n_masks))
    # random starts: k-means++ seeding of 500 centres costs minutes on two cores, and
    # with this many small clusters a random start loses little
    return KMeans(n_clusters=k, init="random", n_init=1, max_iter=max_iter, random_state=seed).fit(fit)


def _nearest_centroid(features: np.ndarray, centroids: np.ndarray, chunk: int = 16384) -> np.ndarray:
    c = torch.from_numpy(np.ascontiguousarray(centroids, dtype=np.float32))
    out = np.empty(len(features), dtype=np.int64)
    for start in range(0, len(features), chunk):
        x = torch.from_numpy(np.ascontiguousarray(features[start:start + chunk], dtype=np.float32))
        out[start:start + chunk] = torch.cdist(x, c).argmin(dim=1).numpy()
    return out


def cluster_histograms(cluster_ids: np.ndarray, sequence_index: np.ndarray, n_sequences: int,
                       n_clusters: int) -> sparse.csr_matrix:
    """Sparse (n_sequences, n_clusters) matrix: masks of each sequence per global cluster."""
    ones = np.ones(len(cluster_ids), dtype=np.float64)
    return sparse.csr_matrix((ones, (sequence_index, cluster_ids)), shape=(n_sequences, n_clusters))


def shared_cluster_counts(histograms: sparse.spmatrix, normalization: str = "count",
                          others: sparse.spmatrix | None = None) -> np.ndarray:
    """W+ (n_sequences, n_sequences) from per-sequence cluster histograms.

    normalization:
      - ``"count"`` (the paper): the number of same-cluster mask pairs, H @ H.T.
      - ``"fraction"``: that count divided by n_i * n_j, the fraction of all
        cross pairs that share a cluster, so long sequences do not dominate.
    The paper does not say whether W+ is length-normalised; it is a parameter.
    ``others`` (m, k) histograms give the (n, m) block against another set
    instead, so an incremental graph computes only new rows and columns.
    """
    right = histograms if others is None else others
    counts = np.asarray((histograms @ right.T).todense(), dtype=np.float64)
    if normalization == "count":
        return counts
    if normalization == "fraction":
        lengths = np.asarray(histograms.sum(axis=1)).ravel()
        right_lengths = np.asarray(right.sum(axis=1)).ravel()
        return counts / np.maximum(np.outer(lengths, right_lengths), 1.0)
    raise ValueError(f"normalization must be 'count' or 'fraction', got {normalization!r}")


def viewpoint_centroids(features: np.ndarray, sequence_index: np.ndarray, n_sequences: int,
                        n_viewpoints: int = 5, seed: int = 0, max_iter: int = 30,
                        chunk: int = 256) -> np.ndarray:
    """(n_sequences, n_viewpoints, d) viewpoint centroids of every sequence.

    Each sequence's masks are clustered by k-means (k-means++ start, Lloyd
    iterations, seeded) into ``n_viewpoints`` centroids. Thousands of tiny
    k-means problems are solved together as one padded batch in torch, since
    one scikit-learn call per sequence costs tens of milliseconds of overhead
    each. A sequence with no more distinct masks than ``n_viewpoints`` keeps
    its masks as centroids, repeated in turn, so that every sequence is
    compared with the same number of viewpoints.
    """
    features = check_features(features)
    sequence_index = np.asarray(sequence_index, dtype=np.int64)
    order = np.argsort(sequence_index, kind="stable")
    bounds = np.searchsorted(sequence_index[order], np.arange(n_sequences + 1))
    lengths = np.diff(bounds)
    if np.any(lengths == 0):
        raise ValueError(f"sequence {int(np.argmax(lengths == 0))} has no masks")
    out = np.zeros((n_sequences, n_viewpoints, features.shape[1]), dtype=np.float32)
    clustered = []
    for s in range(n_sequences):
        x = features[order[bounds[s]:bounds[s + 1]]]
        if lengths[s] <= n_viewpoints:
            out[s] = x[np.arange(n_viewpoints) % len(x)]
        else:
            clustered.append(s)
    generator = torch.Generator().manual_seed(int(seed))
    clustered = np.array(clustered, dtype=np.int64)[np.argsort(lengths[clustered], kind="stable")]
    for start in range(0, len(clustered), chunk):
        group = clustered[start:start + chunk]
        width = int(lengths[group].max())
        x = torch.zeros(len(group), width, features.shape[1])
        valid = torch.zeros(len(group), width, dtype=torch.bool)
        for row, s in enumerate(group):
            x[row, :lengths[s]] = torch.from_numpy(features[order[bounds[s]:bounds[s + 1]]])
            valid[row, :lengths[s]] = True
        out[group] = _batched_kmeans(x, valid, n_viewpoints, max_iter, generator).numpy()
    return out


def _batched_kmeans(x: torch.Tensor, valid: torch.Tensor, k: int, max_iter: int,
                    generator: torch.Generator) -> torch.Tensor:
    """k-means on each row of a padded batch: x (B, L, d), valid (B, L) -> centroids (B, k, d)."""
    batch = torch.arange(len(x))
    weights = valid.float()
    # k-means++: each next centre drawn with probability proportional to the squared
    # distance to the nearest centre chosen so far (padding has probability 0)
    first = torch.multinomial(weights, 1, generator=generator).squeeze(1)
    centres = [x[batch, first]]
    nearest = torch.cdist(x, centres[0][:, None]).squeeze(-1).square() * weights
    for _ in range(1, k):
        probs = torch.where(nearest.sum(1, keepdim=True) > 0, nearest, weights)
        pick = torch.multinomial(probs, 1, generator=generator).squeeze(1)
        centres.append(x[batch, pick])
        nearest = torch.minimum(nearest, torch.cdist(x, centres[-1][:, None]).squeeze(-1).square() * weights)
    c = torch.stack(centres, dim=1)
    assignment = None
    for _ in range(max_iter):
        new_assignment = torch.cdist(x, c).argmin(-1)
        if assignment is not None and torch.equal(new_assignment, assignment):
            break
        assignment = new_assignment
        onehot = torch.nn.functional.one_hot(assignment, k).float() * weights[..., None]  # (B, L, k)
        counts = onehot.sum(1)  # (B, k)
        sums = onehot.transpose(1, 2) @ x  # (B, k, d)
        c = torch.where(counts[..., None] > 0, sums / counts.clamp_min(1)[..., None], c)
    return c


def viewpoint_distance(centroids: np.ndarray, reduction: str = "sum", others: np.ndarray | None = None,
                       chunk: int = 128) -> np.ndarray:
    """W- between centroid sets: the optimal-assignment distance.

    ``centroids`` (n, v, d) and optionally ``others`` (m, v, d) (default: the
    same set); returns (n, m). W-(i, j) = min over one-to-one matchings of the
    summed L2 distances between matched centroids of i and j
    (``reduction="mean"`` divides by v; the paper writes a sum). Solved
    exactly: for up to 7 viewpoints by the minimum over all permutations at
    once (vectorised over pairs, far faster than millions of small Hungarian
    calls), above that with scipy's linear_sum_assignment per pair. Passing
    ``others`` lets an incremental graph compute only new rows and columns.
    """
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    same = others is None
    a = torch.from_numpy(np.ascontiguousarray(centroids, dtype=np.float32))
    b = a if same else torch.from_numpy(np.ascontiguousarray(others, dtype=np.float32))
    n, v, d = a.shape
    m = b.shape[0]
    if b.shape[1:] != (v, d):
        raise ValueError(f"centroid sets differ in shape: {tuple(a.shape)} and {tuple(b.shape)}")
    flat = b.reshape(m * v, d)
    out = np.zeros((n, m), dtype=np.float64)
    if v <= 7:
        # column p of `selection` marks the v cells (r, perm_p[r]) of a v x v cost
        # matrix, so flattened costs @ selection gives every permutation's total
        perms = list(itertools.permutations(range(v)))
        selection = torch.zeros(v * v, len(perms))
        for p, perm in enumerate(perms):
            selection[[r * v + perm[r] for r in range(v)], p] = 1.0
        for start in range(0, n, chunk):
            block = a[start:start + chunk].reshape(-1, d)
            dist = torch.cdist(block, flat).reshape(-1, v, m, v).permute(0, 2, 1, 3)  # (b, m, v, v)
            costs = dist.reshape(-1, v * v) @ selection
            out[start:start + chunk] = costs.min(-1).values.reshape(-1, m).double().numpy()
    else:
        for i in range(n):
            pair = torch.cdist(a[i], flat).reshape(v, m, v).permute(1, 0, 2).numpy()
            for j in range(m):
                rows, cols = linear_sum_assignment(pair[j])
                out[i, j] = pair[j][rows, cols].sum()
    if same:
        out = np.minimum(out, out.T)  # float round-off aside the matrix is symmetric
        np.fill_diagonal(out, 0.0)
    return out / v if reduction == "mean" else out


def combine(similarity: np.ndarray, distance: np.ndarray, lam: float, binary: bool = False) -> np.ndarray:
    """W = max(lam * W+ - W-, 0) with a zero diagonal; ``binary`` keeps only W > 0 as 1.

    The diagonal is zeroed because a sequence's similarity with itself says
    nothing about other sequences and would otherwise dominate its row of T.
    """
    weights = np.maximum(lam * similarity - distance, 0.0)
    np.fill_diagonal(weights, 0.0)
    if binary:
        weights = (weights > 0).astype(np.float64)
    return weights


def auto_lambda(similarity: np.ndarray, distance: np.ndarray, target_degree: float = 5.0) -> float:
    """A lambda at which a typical sequence has ``target_degree`` neighbours.

    An edge (i, j) exists when lam * W+ > W-, i.e. lam > W-/W+. Each row
    with at least ``target_degree`` sequences sharing a cluster with it
    proposes its ``target_degree``-th smallest ratio; the median proposal is
    returned, so the graph's density does not depend on the feature scale.
    Rows with fewer such sequences (W+ is sparse) then connect to all of them
    that the median lambda admits. If no row has that many, each row's
    largest ratio is proposed instead. Returns inf if no two sequences share
    a cluster.
    """
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(similarity > 0, distance / similarity, np.inf)
    np.fill_diagonal(ratio, np.inf)
    ordered = np.sort(ratio, axis=1)
    n_finite = np.isfinite(ordered).sum(axis=1)
    kth = max(int(math.ceil(target_degree)), 1)
    if np.any(n_finite >= kth):
        proposals = ordered[n_finite >= kth, kth - 1]
    elif np.any(n_finite > 0):
        proposals = ordered[n_finite > 0, n_finite[n_finite > 0] - 1]
    else:
        return float("inf")
    return float(max(np.median(proposals), 1e-12) * (1 + 1e-9))


def transition_matrix(weights: np.ndarray) -> np.ndarray:
    """Row-normalised T. A sequence with no edge gets a self-loop (probability 1),
    so a walk from it stays put instead of dividing by zero."""
    weights = np.asarray(weights, dtype=np.float64)
    rows = weights.sum(axis=1)
    isolated = rows <= 0
    t = weights / np.where(isolated, 1.0, rows)[:, None]
    t[isolated, isolated] = 1.0
    return t


def walk_distribution(transition: np.ndarray, horizon: int) -> np.ndarray:
    """T^H: row S is the distribution of where an H-step walk from S ends."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    return np.linalg.matrix_power(np.asarray(transition, dtype=np.float64), int(horizon))


def negative_distribution(walk: np.ndarray) -> np.ndarray:
    """The paper's complement (1 - T^H(S, .)) / sum, with the anchor's own sequence
    given no mass: a sequence is never its own negative. Rows sum to one."""
    comp = 1.0 - np.asarray(walk, dtype=np.float64)
    np.fill_diagonal(comp, 0.0)
    comp = np.clip(comp, 0.0, None)
    rows = comp.sum(axis=1, keepdims=True)
    if np.any(rows <= 0):
        empty = np.flatnonzero(rows[:, 0] <= 0)
        raise ValueError(f"no negative can be drawn for {len(empty)} of {len(comp)} sequences: the walk from them "
                         "reaches every other sequence for certain (too few sequences, or all of them linked)")
    return comp / rows


# ---------------------------------------------------------------- the sparse graph
#
# Above a few thousand sequences the n x n arrays above do not fit (80 GB each at 100,000 sequences) and W-
# for every pair dominates the time. W is 0 wherever W+ is (W = max(lambda W+ - W-, 0) with W- >= 0), so the
# sparse graph computes W+ and W- only on candidate pairs: pairs that share a global cluster (optionally each
# sequence's top m of them by W+), or nearest neighbours by mean feature. Both W+ and W- are csr matrices with
# the same pattern (the candidate pairs, symmetric, no diagonal), explicit zeros kept.

def _csr(rows: np.ndarray, cols: np.ndarray, values: np.ndarray, n: int) -> sparse.csr_matrix:
    """An (n, n) csr matrix of the given entries (no duplicates), sorted, explicit zeros kept."""
    # a stable sort of the flat key row * n + col is lexsort((cols, rows)) to the element, 2.2x faster at 11
    # million entries (the key fits an int64 for any n below 3 * 10^9)
    order = np.argsort(np.asarray(rows, dtype=np.int64) * n + np.asarray(cols, dtype=np.int64), kind="stable")
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=n))]).astype(np.int64)
    return sparse.csr_matrix((np.asarray(values, dtype=np.float64)[order], cols[order].astype(np.int64), indptr),
                             shape=(n, n))


def _symmetric_pairs(rows: np.ndarray, cols: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The unordered pairs (i < j) of the given entries, each once, diagonal dropped; sorted by (i, j)."""
    lo, hi = np.minimum(rows, cols).astype(np.int64), np.maximum(rows, cols).astype(np.int64)
    keep = lo != hi
    keys = np.sort(lo[keep] * n + hi[keep])
    keys = keys[np.concatenate([[True], keys[1:] != keys[:-1]])] if len(keys) else keys
    return keys // n, keys % n


def _normalised_counts(counts: np.ndarray, rows: np.ndarray, cols: np.ndarray, lengths: np.ndarray,
                       normalization: str) -> np.ndarray:
    if normalization == "count":
        return counts
    if normalization == "fraction":
        return counts / np.maximum(lengths[rows] * lengths[cols], 1.0)
    raise ValueError(f"normalization must be 'count' or 'fraction', got {normalization!r}")


def _top_per_row(rows: np.ndarray, values: np.ndarray, m: int, n_rows: int, chunk: int = 256) -> np.ndarray:
    """Mask of the entries kept when each row keeps its ``m`` largest values, the lower column first among
    ties; entries come grouped by row (``rows`` non-decreasing), columns increasing within a row.

    Each row's m-th largest value t is found by np.partition on rows padded to the longest (``chunk`` rows
    at a time, so the padding stays small), then the row keeps its values above t and, in column order,
    as many equal to t as fill m: the same selection as sorting each row, in linear time.
    """
    keep = np.zeros(len(rows), dtype=bool)
    counts = np.bincount(rows, minlength=n_rows)
    starts = np.concatenate([[0], np.cumsum(counts)])
    for first in range(0, n_rows, chunk):
        last = min(first + chunk, n_rows)
        lo, hi = starts[first], starts[last]
        if hi - lo == 0:
            continue
        local = rows[lo:hi] - first
        position = np.arange(lo, hi) - starts[rows[lo:hi]]
        padded = np.full((last - first, max(int(counts[first:last].max()), m)), -np.inf)
        padded[local, position] = values[lo:hi]
        threshold = -np.partition(-padded, m - 1, axis=1)[:, m - 1]   # -inf for a row of m or fewer
        v, t = values[lo:hi], threshold[local]
        above, equal = v > t, v == t
        n_above = np.bincount(local, weights=above, minlength=last - first)
        equal_before = np.concatenate([[0], np.cumsum(equal)])
        equal_rank = equal_before[1:] - equal_before[starts[rows[lo:hi]] - lo]
        keep[lo:hi] = above | (equal & (equal_rank <= (m - n_above)[local]))
    return keep


def shared_cluster_candidates(histograms: sparse.spmatrix, normalization: str = "count", max_per_row: int = 0,
                              block_rows: int = 2048) -> tuple[np.ndarray, np.ndarray]:
    """Candidate pairs (i < j) sharing a global cluster: the nonzeros of W+ = H @ H.T, off the diagonal.

    H @ H.T is formed as a scipy.sparse product, ``block_rows`` rows at a time (never densified, and a
    block's product is dropped once its pairs are taken, so memory is the candidate list, not W+'s full
    pattern). ``max_per_row`` > 0 keeps only each sequence's top m partners by W+ (ties broken by the lower
    index), and a pair is a candidate when either end keeps it, so the set stays symmetric.
    """
    h = sparse.csr_matrix(histograms, dtype=np.float64)
    n = h.shape[0]
    lengths = np.asarray(h.sum(axis=1)).ravel()
    right = h.T.tocsc()
    rows_out, cols_out = [], []
    for start in range(0, n, block_rows):
        block = (h[start:start + block_rows] @ right).tocsr()
        block.sort_indices()
        r = np.repeat(np.arange(block.shape[0]), np.diff(block.indptr)) + start
        c = block.indices.astype(np.int64)
        off = r != c
        r, c, v = r[off], c[off], block.data[off]
        if max_per_row > 0:
            keep = _top_per_row(r - start, _normalised_counts(v, r, c, lengths, normalization), max_per_row,
                                block.shape[0])
            r, c = r[keep], c[keep]
        rows_out.append(r)
        cols_out.append(c)
    rows = np.concatenate(rows_out) if rows_out else np.zeros(0, np.int64)
    cols = np.concatenate(cols_out) if cols_out else np.zeros(0, np.int64)
    return _symmetric_pairs(rows, cols, n)


def neighbor_candidates(descriptors: np.ndarray, n_neighbors: int) -> tuple[np.ndarray, np.ndarray]:
    """Candidate pairs (i < j): each sequence with its ``n_neighbors`` nearest others by descriptor (L2).

    scikit-learn's exact NearestNeighbors, not an approximate index (hnswlib, faiss-cpu): it is already a
    dependency, exact (so the candidates do not depend on an index's build order or random levels) and
    deterministic, and its brute-force search is blocked BLAS: 100,000 128-d descriptors, 64 neighbours
    each, took 160 s on one thread of this machine (others' jobs running), about the cost of the
    shared-cluster candidates at that size. An approximate index would pay off for larger or
    higher-dimensional sets (the search is O(n^2 d)), at the price of a compiled dependency and of
    candidates that depend on the index's build order.
    """
    from sklearn.neighbors import NearestNeighbors
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    n = len(x)
    k = min(int(n_neighbors) + 1, n)
    index = NearestNeighbors(n_neighbors=k, algorithm="brute").fit(x)
    _, neighbours = index.kneighbors(x)
    rows = np.repeat(np.arange(n), k)
    return _symmetric_pairs(rows, neighbours.ravel(), n)


def sequence_descriptors(features: np.ndarray, sequence_index: np.ndarray, n_sequences: int) -> np.ndarray:
    """(n_sequences, d) mean feature of each sequence (for neighbour candidates)."""
    members = sparse.csr_matrix((np.ones(len(sequence_index)), (sequence_index, np.arange(len(sequence_index)))),
                                shape=(n_sequences, len(sequence_index)))
    sums = np.asarray(members @ features, dtype=np.float64)
    return (sums / np.bincount(sequence_index, minlength=n_sequences)[:, None]).astype(np.float32)


def pair_shared_cluster_counts(histograms: sparse.spmatrix, rows: np.ndarray, cols: np.ndarray,
                               normalization: str = "count", others: sparse.spmatrix | None = None,
                               chunk: int = 262144) -> np.ndarray:
    """W+(rows[p], cols[p]) for each pair p (cols index ``others`` when given), as shared_cluster_counts."""
    left = sparse.csr_matrix(histograms, dtype=np.float64)
    right = left if others is None else sparse.csr_matrix(others, dtype=np.float64)
    out = np.empty(len(rows), dtype=np.float64)
    for start in range(0, len(rows), chunk):
        a, b = left[rows[start:start + chunk]], right[cols[start:start + chunk]]
        out[start:start + chunk] = np.asarray(a.multiply(b).sum(axis=1)).ravel()
    if normalization == "count":
        return out
    left_lengths = np.asarray(left.sum(axis=1)).ravel()
    right_lengths = np.asarray(right.sum(axis=1)).ravel()
    if normalization == "fraction":
        return out / np.maximum(left_lengths[rows] * right_lengths[cols], 1.0)
    raise ValueError(f"normalization must be 'count' or 'fraction', got {normalization!r}")


@functools.lru_cache(maxsize=8)
def _permutation_selection(v: int) -> torch.Tensor:
    """(v * v, v!) 0/1: column p marks the cells (r, perm_p[r]) of a flattened v x v cost matrix (not to be
    modified: cached)."""
    perms = list(itertools.permutations(range(v)))
    selection = torch.zeros(v * v, len(perms), dtype=torch.float64)
    for p, perm in enumerate(perms):
        selection[[r * v + perm[r] for r in range(v)], p] = 1.0
    return selection


def pair_viewpoint_distance(centroids: np.ndarray, rows: np.ndarray, cols: np.ndarray, reduction: str = "sum",
                            others: np.ndarray | None = None, batch: int = 8192) -> np.ndarray:
    """W-(rows[p], cols[p]) for each pair p only (cols index ``others`` when given), as viewpoint_distance.

    The pairs are grouped by their first sequence i: one matrix product gives the v x v centroid distances
    of i against all its partners (|a|^2 + |b|^2 - 2ab in float64; one product per sequence, as it is far
    faster than a batch of tiny v x v products), then the exact assignment for ``batch`` pairs at a time, by
    the minimum over all v! permutations for v <= 7 and linear_sum_assignment above. The dense
    viewpoint_distance works in float32 (torch.cdist), so the two agree to float32 round-off (about 1e-6
    relative), not bit for bit.
    """
    if reduction not in ("sum", "mean"):
        raise ValueError(f"reduction must be 'sum' or 'mean', got {reduction!r}")
    a_all = torch.from_numpy(np.ascontiguousarray(centroids, dtype=np.float32))
    b_all = a_all if others is None else torch.from_numpy(np.ascontiguousarray(others, dtype=np.float32))
    v, d = a_all.shape[1], a_all.shape[2]
    rows = np.asarray(rows, dtype=np.int64)
    cols = np.asarray(cols, dtype=np.int64)
    order = np.argsort(rows, kind="stable")
    selection = _permutation_selection(v) if v <= 7 else None
    out = np.empty(len(rows), dtype=np.float64)
    for start in range(0, len(rows), batch):
        chunk = order[start:start + batch]
        r, c = rows[chunk], cols[chunk]
        dist = torch.empty(len(chunk), v, v, dtype=torch.float64)
        bounds = np.concatenate([[0], np.flatnonzero(np.diff(r)) + 1, [len(r)]])
        for lo, hi in zip(bounds[:-1], bounds[1:]):
            a = a_all[int(r[lo])].double()                                  # (v, d)
            b = b_all[torch.from_numpy(c[lo:hi])].double().reshape(-1, d)   # (m v, d)
            squared = a.square().sum(1)[:, None] + b.square().sum(1)[None, :] - 2.0 * (a @ b.T)
            dist[lo:hi] = squared.clamp_min(0.0).sqrt().reshape(v, hi - lo, v).permute(1, 0, 2)
        if selection is not None:
            out[chunk] = (dist.reshape(-1, v * v) @ selection).min(-1).values.numpy()
        else:
            for p, pair in zip(chunk, dist.numpy()):
                i, j = linear_sum_assignment(pair)
                out[p] = pair[i, j].sum()
    return out / v if reduction == "mean" else out


def sparse_pair_graph(rows: np.ndarray, cols: np.ndarray, plus: np.ndarray, minus: np.ndarray,
                      n: int) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
    """Symmetric (n, n) csr W+ and W- with one common pattern from the unordered pairs (i < j)."""
    r = np.concatenate([rows, cols]).astype(np.int64)
    c = np.concatenate([cols, rows]).astype(np.int64)
    return _csr(r, c, np.concatenate([plus, plus]), n), _csr(r, c, np.concatenate([minus, minus]), n)


def extend_pair_graph(similarity: sparse.csr_matrix, distance: sparse.csr_matrix, rows: np.ndarray,
                      cols: np.ndarray, plus: np.ndarray, minus: np.ndarray,
                      n: int) -> tuple[sparse.csr_matrix, sparse.csr_matrix]:
    """sparse_pair_graph of the pairs behind ``similarity`` and ``distance`` (sorted csr, from sparse_pair_graph
    or this function) plus new unordered pairs (rows < cols), each with cols >= the old size: the same matrices,
    in O(entries) instead of a sort of all of them.

    Why no sort is needed: a new pair (i, j) lands in an old row i after every old entry of that row (old
    columns are below the old size, j is not), and the new rows hold only new pairs, sorted here among
    themselves. The live graph adds pairs only this way: every new pair has a new sequence at its high end."""
    old_n = similarity.shape[0]
    cols = np.asarray(cols, dtype=np.int64)
    if len(cols) and cols.min() < old_n:
        raise ValueError(f"a new pair must involve a sequence at or above {old_n}, got one below")
    fresh_plus, fresh_minus = sparse_pair_graph(np.asarray(rows, dtype=np.int64), cols, plus, minus, n)
    old_counts = np.zeros(n, dtype=np.int64)
    old_counts[:old_n] = np.diff(similarity.indptr)
    fresh_counts = np.diff(fresh_plus.indptr)
    indptr = np.concatenate([[0], np.cumsum(old_counts + fresh_counts)]).astype(np.int64)
    # each old entry moves right by the new entries of the rows above it; each new one sits after its row's old ones
    old_row = np.repeat(np.arange(old_n), old_counts[:old_n])
    old_at = np.arange(len(old_row)) + (indptr[old_row] - similarity.indptr[old_row])
    fresh_row = np.repeat(np.arange(n), fresh_counts)
    fresh_at = np.arange(len(fresh_row)) + (indptr[fresh_row] + old_counts[fresh_row] - fresh_plus.indptr[fresh_row])
    indices = np.empty(indptr[-1], dtype=np.int64)
    indices[old_at], indices[fresh_at] = similarity.indices, fresh_plus.indices

    def merged(old: sparse.csr_matrix, fresh: sparse.csr_matrix) -> sparse.csr_matrix:
        data = np.empty(indptr[-1])
        data[old_at], data[fresh_at] = old.data, fresh.data
        return sparse.csr_matrix((data, indices.copy(), indptr.copy()), shape=(n, n))   # nothing shared
    return merged(similarity, fresh_plus), merged(distance, fresh_minus)


def combine_sparse(similarity: sparse.csr_matrix, distance: sparse.csr_matrix, lam: float,
                   binary: bool = False) -> sparse.csr_matrix:
    """combine() on the candidate pattern: W = max(lam W+ - W-, 0) as csr with only W > 0 stored.

    ``similarity`` and ``distance`` share one pattern (sparse_pair_graph); the diagonal is never a
    candidate, and off the pattern W+ = 0, so W = 0 there exactly as in the dense combine.
    """
    weights = similarity.copy()
    weights.data = np.maximum(lam * similarity.data - distance.data, 0.0)
    if binary:
        weights.data = (weights.data > 0).astype(np.float64)
    weights.eliminate_zeros()
    return weights


def auto_lambda_sparse(similarity: sparse.csr_matrix, distance: sparse.csr_matrix,
                       target_degree: float = 5.0) -> float:
    """auto_lambda() over the candidate pairs.

    The dense definition looks at each row's ratios W-/W+ where W+ > 0, off the diagonal: with candidates
    = every pair sharing a cluster (max_candidates = 0) those are exactly the stored entries, so the value
    is the same (up to W-'s float32 round-off in the dense path). With a top-m limit each row proposes its
    kth smallest ratio among its candidates, which is at least the dense proposal: lambda can only grow,
    and a row has at most its candidates as neighbours.
    """
    return lambda_from_row_ratios(*row_ratio_statistics(similarity, distance, target_degree))


def row_ratio_statistics(similarity: sparse.csr_matrix, distance: sparse.csr_matrix,
                         target_degree: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
    """(kth, largest): per row of the candidate pattern, the kth smallest ratio W-/W+ over its entries with
    W+ > 0 (k = ceil(target_degree)) and the largest such ratio; NaN where a row has fewer than k (or no)
    such entries. What auto_lambda_sparse's median is taken over; rows are independent, so the live graph
    recomputes only the rows its new pairs touched (``similarity``, ``distance`` may be a block of rows)."""
    n = similarity.shape[0]
    rows = np.repeat(np.arange(n), np.diff(similarity.indptr))
    positive = similarity.data > 0
    rows = rows[positive]
    ratio = distance.data[positive] / similarity.data[positive]
    order = np.lexsort((ratio, rows))
    rows, ratio = rows[order], ratio[order]
    n_finite = np.bincount(rows, minlength=n)
    starts = np.concatenate([[0], np.cumsum(n_finite)[:-1]]).astype(np.int64)
    kth = max(int(math.ceil(target_degree)), 1)
    kth_ratio, largest = np.full(n, np.nan), np.full(n, np.nan)
    enough, some = n_finite >= kth, n_finite > 0
    kth_ratio[enough] = ratio[starts[enough] + kth - 1]
    largest[some] = ratio[starts[some] + n_finite[some] - 1]
    return kth_ratio, largest


def lambda_from_row_ratios(kth_ratio: np.ndarray, largest: np.ndarray) -> float:
    """lambda from row_ratio_statistics: the median of the rows' kth smallest ratios (of their largest where
    no row has k), just above it so that a row's kth neighbour is in; inf where no row has a ratio."""
    if np.any(np.isfinite(kth_ratio)):
        proposals = kth_ratio[np.isfinite(kth_ratio)]
    elif np.any(np.isfinite(largest)):
        proposals = largest[np.isfinite(largest)]
    else:
        return float("inf")
    return float(max(np.median(proposals), 1e-12) * (1 + 1e-9))


def sparse_transition_matrix(weights: sparse.csr_matrix) -> sparse.csr_matrix:
    """transition_matrix() as csr: rows of W normalised; a sequence with no edge gets a self-loop.

    Linear in the stored entries (no sort: ``weights`` keeps its pattern), as the live grapher forms it
    for every triplet batch."""
    weights = sparse.csr_matrix(weights, dtype=np.float64, copy=True)
    weights.sum_duplicates()   # canonical: sorted, no duplicates (a no-op for combine_sparse's output)
    n = weights.shape[0]
    sums = np.asarray(weights.sum(axis=1)).ravel()
    rows = np.repeat(np.arange(n), np.diff(weights.indptr))
    transition = sparse.csr_matrix((weights.data / np.where(sums <= 0, 1.0, sums)[rows], weights.indices,
                                    weights.indptr), shape=(n, n))
    isolated = np.flatnonzero(sums <= 0)
    if len(isolated):
        transition = (transition + _csr(isolated, isolated, np.ones(len(isolated)), n)).tocsr()
    return transition


class SparseWalk:
    """T^H without forming it: the sparse T and H; :meth:`rows` gives exact rows of T^H for a few sequences.

    The triplet sampler only needs T^H(S, .) for its anchors S: those rows are e_S T ... T, H sparse
    products of a (rows, n) block with T. A row of T^H has at most degree^H entries, so a block of a
    few thousand anchors stays small even where the whole T^H would not.
    """

    def __init__(self, transition: sparse.csr_matrix, horizon: int):
        if horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.transition = sparse.csr_matrix(transition, dtype=np.float64)
        self.horizon = int(horizon)

    @property
    def shape(self) -> tuple[int, int]:
        return self.transition.shape

    def __len__(self) -> int:
        return self.transition.shape[0]

    def rows(self, index: np.ndarray) -> sparse.csr_matrix:
        """(len(index), n) csr: the rows T^H(index, .), column indices sorted."""
        block = self.transition[np.asarray(index, dtype=np.int64)]
        for _ in range(self.horizon - 1):
            block = block @ self.transition
        block = sparse.csr_matrix(block)
        block.sum_duplicates()
        block.sort_indices()
        return block

    def toarray(self) -> np.ndarray:
        """The dense T^H (small graphs and tests only)."""
        return self.rows(np.arange(len(self))).toarray()
