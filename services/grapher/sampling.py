"""Triplet sampling: random walks on the sequence graph and the paper's baselines.

A sequence triplet (S, S+, S-) becomes a mask triplet (O, O+, O-) by drawing
one mask of each sequence. All samplers take a ``seed`` and are vectorised.
"""
from __future__ import annotations

import numpy as np
from scipy import sparse

from common.types import Triplets
from services.grapher.graph import SparseWalk, negative_distribution
from services.grapher.params import DENSE_MAX_SEQUENCES


def _draw_rows(probabilities: np.ndarray, rows: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One column index per entry of ``rows``, drawn from that row's distribution.

    Rows are normalised, their cumulative sums laid end to end with row r
    shifted by 2r (so the flat array increases), and all draws answered by one
    searchsorted: O(n^2 + draws log n) instead of a cumulative sum per draw.
    """
    p = np.asarray(probabilities, dtype=np.float64)
    n_rows, n_cols = p.shape
    cumulative = np.cumsum(p, axis=1)
    totals = cumulative[:, -1:]
    if np.any(totals <= 0):
        raise ValueError("cannot draw from a row with no probability mass")
    cumulative = cumulative / totals + 2.0 * np.arange(n_rows)[:, None]
    u = rng.random(len(rows)) + 2.0 * rows
    flat = np.searchsorted(cumulative.ravel(), u, side="right")
    return np.minimum(flat - rows * n_cols, n_cols - 1)


def confidence(weights: np.ndarray, anchor: np.ndarray, positive: np.ndarray,
               negative: np.ndarray) -> np.ndarray:
    """The paper's conf(O, O+, O-), in [0, 1]:

        min( (W(S,S+) - m) / (M - m), 1 - (W(S,S-) - m) / (M - m) )

    with m, M the min and max of W(S, S') over S' != S (the zeroed diagonal
    would otherwise always be the minimum). Choices where the paper is silent:
    a positive drawn from the anchor's own sequence counts as maximally similar
    (term 1, it is the same object); a row with M == m (an isolated sequence)
    has a similarity term of 0 for any other sequence.
    """
    weights = np.asarray(weights, dtype=np.float64)
    off = weights.copy()
    np.fill_diagonal(off, np.nan)
    lo = np.nanmin(off, axis=1) if len(weights) > 1 else np.zeros(len(weights))
    hi = np.nanmax(off, axis=1) if len(weights) > 1 else np.zeros(len(weights))
    span = (hi - lo)[anchor]
    safe = np.where(span > 0, span, 1.0)
    pos_term = np.where(span > 0, (weights[anchor, positive] - lo[anchor]) / safe, 0.0)
    pos_term = np.where(positive == anchor, 1.0, pos_term)
    neg_term = 1.0 - np.where(span > 0, (weights[anchor, negative] - lo[anchor]) / safe, 0.0)
    return np.clip(np.minimum(pos_term, neg_term), 0.0, 1.0)


def random_walk_triplets(walk: np.ndarray, weights: np.ndarray, n_triplets: int, seed: int = 0,
                         positive_self: bool = True) -> Triplets:
    """Sequence triplets from a walk distribution T^H (n, n) and the graph W (n, n).

    Anchors cycle over all sequences (each gets the same share); positives are
    drawn from T^H(S, .), negatives from the normalised complement (which never
    picks S). With ``positive_self=False`` the anchor's own sequence is taken
    out of the positive distribution (kept only for a sequence whose walk never
    leaves it); the paper does not say, so it is a parameter.
    """
    if isinstance(walk, SparseWalk):
        return _sparse_random_walk_triplets(walk, weights, n_triplets, seed, positive_self)
    walk = np.asarray(walk, dtype=np.float64)
    n = len(walk)
    if n < 2:
        raise ValueError(f"random-walk triplets need at least 2 sequences, got {n}")
    rng = np.random.default_rng(seed)
    anchor = rng.permutation(np.resize(np.arange(n), n_triplets))
    positive_probs = walk
    if not positive_self:
        positive_probs = walk.copy()
        np.fill_diagonal(positive_probs, 0.0)
        empty = positive_probs.sum(axis=1) <= 0
        positive_probs[empty, empty] = 1.0
    positive = _draw_rows(positive_probs, anchor, rng)
    negative = _draw_rows(negative_distribution(walk), anchor, rng)
    return Triplets(anchor, positive, negative, confidence(weights, anchor, positive, negative))


def partial_tracks(mask_counts: np.ndarray, share: float) -> np.ndarray:
    """(n,) True for each sequence with fewer masks than ``share`` times the median sequence's: a track the
    segmenter lost part of the way (0 marks none).

    Its viewpoint histogram covers only part of the object's views, so it shares global clusters with other
    categories by chance: on the Kinect turntable with automatic segmentation, the 27 such sequences of 159
    (share 2/3) took part in 69-82% of the graph's weight between categories, against 25-42% of all of it."""
    counts = np.asarray(mask_counts, dtype=np.float64)
    if not 0.0 <= share < 1.0:
        raise ValueError(f"the share of the median track length must be in [0, 1), got {share}")
    if share == 0.0 or len(counts) == 0:
        return np.zeros(len(counts), dtype=bool)
    return counts < share * np.median(counts)


def without_partial_tracks(triplets: Triplets, partial: np.ndarray) -> Triplets:
    """The sequence triplets whose anchor and positive are both whole tracks (see :func:`partial_tracks`); a
    partial track stays a negative, and is still embedded and labelled."""
    partial = np.asarray(partial, dtype=bool)
    keep = ~(partial[triplets.anchor] | partial[triplets.positive])
    if not keep.any():
        raise ValueError(f"every one of the {len(keep)} triplets has a partial track as anchor or positive")
    return Triplets(triplets.anchor[keep], triplets.positive[keep], triplets.negative[keep],
                    triplets.confidence[keep])


# ---------------------------------------------------------------- the same draws on a sparse graph
#
# The dense sampler draws each positive by inverting the cumulative sum of the row T^H(S, .) at a uniform u,
# and each negative likewise on the complement (1 - T^H(S, .)), the anchor given no mass. The sparse sampler
# consumes the same random numbers in the same order (anchor permutation, then one u per positive, then one
# per negative) and inverts the same cumulative distributions, computed from the sparse rows of T^H of the
# sampled anchors only: so it draws from the same distribution, and with the same seed it draws the same
# triplets up to floating-point round-off at the boundaries between two columns.

def _row_keys(block: sparse.csr_matrix) -> np.ndarray:
    """Flat int64 keys row * n + col of a csr block's stored entries (increasing when indices are sorted)."""
    n = block.shape[1]
    return np.repeat(np.arange(block.shape[0], dtype=np.int64), np.diff(block.indptr)) * n + block.indices


def _draw_sparse_rows(block: sparse.csr_matrix, local: np.ndarray, u: np.ndarray) -> np.ndarray:
    """_draw_rows on a csr block: one column per draw from row ``local[i]`` at uniform ``u[i]``."""
    counts = np.diff(block.indptr)
    if np.any(counts[local] == 0):
        raise ValueError("cannot draw from a row with no probability mass")
    rows = np.repeat(np.arange(block.shape[0]), counts)
    cumulative = np.cumsum(block.data)
    before = np.concatenate([[0.0], cumulative])[block.indptr[:-1]]
    within = cumulative - before[rows]
    totals = np.where(counts > 0, within[np.maximum(block.indptr[1:] - 1, 0)] if len(within) else 0.0, 0.0)
    if np.any(totals[local] <= 0):
        raise ValueError("cannot draw from a row with no probability mass")
    flat = within / np.where(totals > 0, totals, 1.0)[rows] + 2.0 * rows
    position = np.searchsorted(flat, u + 2.0 * local, side="right")
    position = np.minimum(position, block.indptr[local + 1] - 1)
    return block.indices[position].astype(np.int64)


def _draw_complement(deficit: sparse.csr_matrix, local: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Draws from rows with weights 1 - deficit(r, j) over all n columns (deficits sparse, in [0, 1]).

    The cumulative weight up to column j is F(j) = (j + 1) - D(j), D the cumulative deficit, which only
    changes at stored entries; the column drawn at u is the first j with F(j) > u F(n - 1), found by a
    vectorised binary search over j. Returns (columns, row totals F(n - 1) of each draw's row).
    """
    n = deficit.shape[1]
    keys = _row_keys(deficit)
    cumulative = np.concatenate([[0.0], np.cumsum(deficit.data)])
    start = deficit.indptr[local]

    def weight_through(j: np.ndarray) -> np.ndarray:
        end = np.searchsorted(keys, local * n + j, side="right")
        return (j + 1) - (cumulative[end] - cumulative[start])

    totals = weight_through(np.full(len(local), n - 1, dtype=np.int64))
    target = u * totals
    lo, hi = np.zeros(len(local), dtype=np.int64), np.full(len(local), n - 1, dtype=np.int64)
    while np.any(lo < hi):
        mid = (lo + hi) // 2
        above = weight_through(mid) > target
        hi = np.where(above, mid, hi)
        lo = np.where(above, lo, mid + 1)
    return lo, totals


def _sparse_weight_lookup(weights: sparse.csr_matrix, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """W(rows[i], cols[i]) of a csr matrix with sorted indices (0 where nothing is stored)."""
    keys = _row_keys(weights)
    wanted = rows.astype(np.int64) * weights.shape[1] + cols
    at = np.minimum(np.searchsorted(keys, wanted), max(len(keys) - 1, 0))
    found = (keys[at] == wanted) if len(keys) else np.zeros(len(wanted), bool)
    return np.where(found, weights.data[at] if len(keys) else 0.0, 0.0)


def sparse_confidence(weights: sparse.spmatrix, anchor: np.ndarray, positive: np.ndarray,
                      negative: np.ndarray) -> np.ndarray:
    """confidence() on a sparse W with no stored diagonal: a row's minimum over S' != S is 0 unless
    all n - 1 others are stored, its maximum the largest stored entry (W >= 0)."""
    w = sparse.csr_matrix(weights, dtype=np.float64)
    w.sum_duplicates()
    w.sort_indices()
    n = w.shape[0]
    counts = np.diff(w.indptr)
    rows = np.repeat(np.arange(n), counts)
    off = w.indices != rows
    off_counts = np.bincount(rows[off], minlength=n)
    hi = np.zeros(n)
    np.maximum.at(hi, rows[off], w.data[off])
    lo = np.zeros(n)
    full = np.flatnonzero(off_counts >= n - 1)
    if len(full):
        lo_full = np.full(n, np.inf)
        np.minimum.at(lo_full, rows[off], w.data[off])
        lo[full] = lo_full[full]
    span = (hi - lo)[anchor]
    safe = np.where(span > 0, span, 1.0)
    pos_term = np.where(span > 0, (_sparse_weight_lookup(w, anchor, positive) - lo[anchor]) / safe, 0.0)
    pos_term = np.where(positive == anchor, 1.0, pos_term)
    neg_term = 1.0 - np.where(span > 0, (_sparse_weight_lookup(w, anchor, negative) - lo[anchor]) / safe, 0.0)
    return np.clip(np.minimum(pos_term, neg_term), 0.0, 1.0)


def _without_diagonal(block: sparse.csr_matrix, anchors: np.ndarray) -> sparse.csr_matrix:
    """Rows of T^H with the anchor's own column removed; a row left empty gets the anchor back (mass 1)."""
    rows = np.repeat(np.arange(block.shape[0]), np.diff(block.indptr))
    cols = block.indices.astype(np.int64)
    keep = cols != anchors[rows]
    rows, cols, data = rows[keep], cols[keep], block.data[keep]
    data_sum = np.bincount(rows, weights=data, minlength=block.shape[0])
    empty = np.flatnonzero(data_sum <= 0)
    keep = data > 0
    rows = np.concatenate([rows[keep], empty])
    cols = np.concatenate([cols[keep], anchors[empty]])
    data = np.concatenate([data[keep], np.ones(len(empty))])
    order = np.lexsort((cols, rows))
    indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=block.shape[0]))])
    return sparse.csr_matrix((data[order], cols[order], indptr), shape=block.shape)


def _sparse_random_walk_triplets(walk: SparseWalk, weights: sparse.spmatrix, n_triplets: int, seed: int,
                                 positive_self: bool, block_anchors: int = 4096) -> Triplets:
    """random_walk_triplets on a SparseWalk: T^H rows computed for the drawn anchors only, a block at a time."""
    n = len(walk)
    if n < 2:
        raise ValueError(f"random-walk triplets need at least 2 sequences, got {n}")
    rng = np.random.default_rng(seed)
    anchor = rng.permutation(np.resize(np.arange(n), n_triplets))
    u_positive = rng.random(len(anchor))
    u_negative = rng.random(len(anchor))
    positive = np.empty(len(anchor), dtype=np.int64)
    negative = np.empty(len(anchor), dtype=np.int64)
    distinct, where = np.unique(anchor, return_inverse=True)
    no_negative = 0
    for start in range(0, len(distinct), block_anchors):
        anchors = distinct[start:start + block_anchors]
        members = np.flatnonzero((where >= start) & (where < start + len(anchors)))
        local = where[members] - start
        block = walk.rows(anchors)
        block.data = np.clip(block.data, 0.0, None)
        probs = block if positive_self else _without_diagonal(block, anchors)
        positive[members] = _draw_sparse_rows(probs, local, u_positive[members])
        # the complement's deficit: T^H(S, j) (capped at 1) for j != S, and 1 at S (never a negative)
        deficit = block.copy()
        deficit.data = np.minimum(deficit.data, 1.0)
        own = np.asarray(deficit[np.arange(len(anchors)), anchors]).ravel()
        deficit = (deficit + sparse.csr_matrix((1.0 - own, (np.arange(len(anchors)), anchors)),
                                               shape=deficit.shape)).tocsr()
        deficit.sort_indices()
        negative[members], totals = _draw_complement(deficit, local, u_negative[members])
        no_negative += len(np.unique(local[totals <= 0]))
    if no_negative:
        raise ValueError(f"no negative can be drawn for {no_negative} of {n} sequences: the walk from them "
                         "reaches every other sequence for certain (too few sequences, or all of them linked)")
    return Triplets(anchor, positive, negative, sparse_confidence(weights, anchor, positive, negative))


def transitive_triplets(adjacency: np.ndarray, video_of_sequence: np.ndarray, n_triplets: int,
                        seed: int = 0) -> Triplets:
    """Transitive-invariance baseline (Wang et al., ICCV 2017) on sequences.

    Positives are uniform among the sequences within two hops of the anchor in
    the graph ``adjacency`` (its neighbours and their neighbours: one
    transitive step), the anchor itself when it has none; negatives are uniform
    among sequences of other videos. Confidence is 1.
    """
    if sparse.issparse(adjacency):
        return _with_random_negatives(_sparse_two_hops(adjacency), video_of_sequence, n_triplets, seed)
    a = (np.asarray(adjacency) > 0).astype(np.float64)
    np.fill_diagonal(a, 0.0)
    reach = ((a + a @ a) > 0).astype(np.float64)
    np.fill_diagonal(reach, 0.0)
    lonely = reach.sum(axis=1) == 0
    reach[lonely, lonely] = 1.0
    return _with_random_negatives(reach, video_of_sequence, n_triplets, seed)


def _sparse_two_hops(adjacency: sparse.spmatrix) -> sparse.csr_matrix:
    """The transitive baseline's positives on a sparse graph: 1 within two hops (not the sequence itself),
    the sequence itself where it has none."""
    a = sparse.csr_matrix(adjacency, dtype=np.float64, copy=True)
    a.data = (a.data > 0).astype(np.float64)
    a.setdiag(0.0)
    a.eliminate_zeros()
    reach = (a + a @ a).tocsr()
    reach.setdiag(0.0)
    reach.eliminate_zeros()
    reach.data[:] = 1.0
    lonely = np.flatnonzero(np.diff(reach.indptr) == 0)
    reach = (reach + sparse.csr_matrix((np.ones(len(lonely)), (lonely, lonely)), shape=reach.shape)).tocsr()
    reach.sort_indices()
    return reach


def _sparse_random_negatives(positive_probs: sparse.spmatrix, video: np.ndarray, n_triplets: int,
                             seed: int) -> Triplets:
    """_with_random_negatives on sparse positives: the same random numbers, the same inverted cumulative
    sums (other-video negatives drawn by the complement of the anchor's own video, no n x n array)."""
    n = len(video)
    codes, video_code = np.unique(video, return_inverse=True)
    if len(codes) < 2:
        raise ValueError("random negatives need sequences from at least two videos")
    rng = np.random.default_rng(seed)
    anchor = rng.permutation(np.resize(np.arange(n), n_triplets))
    probs = sparse.csr_matrix(positive_probs, dtype=np.float64)
    probs.sum_duplicates()
    probs.sort_indices()
    positive = _draw_sparse_rows(probs, anchor, rng.random(len(anchor)))
    # one deficit row per video: 1 at its own sequences, which are never the negatives of its anchors
    same_video = sparse.csr_matrix((np.ones(n), (video_code, np.arange(n))), shape=(len(codes), n))
    negative, _ = _draw_complement(same_video, video_code[anchor], rng.random(len(anchor)))
    return Triplets(anchor, positive, negative, np.ones(len(anchor)))


def _with_random_negatives(positive_probs: np.ndarray, video_of_sequence: np.ndarray, n_triplets: int,
                           seed: int) -> Triplets:
    if sparse.issparse(positive_probs):
        return _sparse_random_negatives(positive_probs, np.asarray(video_of_sequence), n_triplets, seed)
    video = np.asarray(video_of_sequence)
    n = len(video)
    rng = np.random.default_rng(seed)
    other_video = (video[:, None] != video[None, :]).astype(np.float64)
    if np.any(other_video.sum(axis=1) == 0):
        raise ValueError("random negatives need sequences from at least two videos")
    anchor = rng.permutation(np.resize(np.arange(n), n_triplets))
    positive = _draw_rows(positive_probs, anchor, rng)
    negative = _draw_rows(other_video, anchor, rng)
    return Triplets(anchor, positive, negative, np.ones(len(anchor)))


def tracking_triplets(video_of_sequence: np.ndarray, n_triplets: int, seed: int = 0,
                      dense_max_sequences: int = DENSE_MAX_SEQUENCES) -> Triplets:
    """Tracking baseline (Wang & Gupta, ICCV 2015): the positive is another mask of the
    anchor's own sequence, the negative a random sequence of another video. Above
    ``dense_max_sequences`` sequences without n x n arrays (the same draws)."""
    n = len(video_of_sequence)
    identity = sparse.identity(n, format="csr") if n > dense_max_sequences else np.eye(n)
    return _with_random_negatives(identity, video_of_sequence, n_triplets, seed)


def mask_triplets(sequence_triplets: Triplets, sequence_index: np.ndarray, seed: int = 0) -> Triplets:
    """Turn sequence triplets into mask triplets by drawing one mask from each sequence.

    When the positive sequence is the anchor's own, a different mask of it is
    drawn where the sequence has more than one.
    """
    sequence_index = np.asarray(sequence_index)
    rng = np.random.default_rng(seed)
    order = np.argsort(sequence_index, kind="stable")
    n_seq = int(sequence_index.max()) + 1
    starts = np.searchsorted(sequence_index[order], np.arange(n_seq))
    lengths = np.bincount(sequence_index, minlength=n_seq)

    def draw(seqs: np.ndarray, avoid: np.ndarray | None = None) -> np.ndarray:
        offset = (rng.random(len(seqs)) * lengths[seqs]).astype(np.int64)
        if avoid is not None:
            # shift a clash to another mask of the same sequence (no-op for length 1)
            clash = (avoid >= 0) & (offset == avoid) & (lengths[seqs] > 1)
            shift = 1 + (rng.random(len(seqs)) * np.maximum(lengths[seqs] - 1, 1)).astype(np.int64)
            offset = np.where(clash, (offset + shift) % np.maximum(lengths[seqs], 1), offset)
        return offset

    t = sequence_triplets
    anchor_offset = draw(t.anchor)
    positive_offset = draw(t.positive, np.where(t.positive == t.anchor, anchor_offset, -1))
    negative_offset = draw(t.negative)
    return Triplets(order[starts[t.anchor] + anchor_offset], order[starts[t.positive] + positive_offset],
                    order[starts[t.negative] + negative_offset], t.confidence.copy())
