"""Which side of the graph's triplets limits ours: Gamma trained with true positives, true negatives, or both.

On a feature cache of rws eval (``masks-<key>.npz``, see benches/bench_methods.py) with ground-truth
categories, ours is trained four ways, each then partitioned as ours partitions (the sequences, beside the
mid-level columns), with the same anchors, seed and training:
  graph            ours' graph's random-walk triplets (builder.ours_graph), as rws eval trains ours (given masks);
  true negatives   each negative replaced by a uniform draw among the sequences of other categories;
  true positives   each positive replaced by a uniform draw among the other sequences of the anchor's category;
  both             both replaced.
Every row keeps the walk triplet's confidence (the paper's conf), so that only which sequences are
positives and negatives changes (a true positive that W does not link would get conf 0). Prints ACC per row and seed and
the share of positives of the anchor's category and of negatives of another, and where the masks carry instances,
what the graph's positives are: the anchor's own sequence, another sequence of its object (instance), another
object of its category, or another category. The truth is used only to draw the replaced triplets and to score. Run:
    python benches/bench_triplet_oracle.py MASKS.npz [--seeds 3] [--first-seed 0] [--categories K] [--threads 1]
"""
from __future__ import annotations

import argparse
from dataclasses import asdict

import numpy as np

from common.metrics import cluster_accuracy
from common.params import positive_int
from common.threads import COMPUTE, apply_thread_policy
from common.types import Triplets
from rws.evaluate import MaskSet, build_graph, label_masks
from rws.params import MethodParams
from services.grapher.builder import ours_graph
from services.grapher.sampling import mask_triplets, random_walk_triplets
from services.trainer.projection import TrainParams, embed, train_projection

ROWS = ("graph", "true negatives", "true positives", "both")
POSITIVE_KINDS = ("own sequence", "own object", "other object", "other category")


def true_draws(anchor: np.ndarray, category: np.ndarray, same: bool, rng: np.random.Generator) -> np.ndarray:
    """For each anchor sequence, a uniform draw among the other sequences of its category (``same``) or among
    the sequences of every other category; the anchor itself where its category has no other sequence."""
    out = np.empty_like(anchor)
    for c in np.unique(category[anchor]):
        rows = np.nonzero(category[anchor] == c)[0]
        pool = np.nonzero((category == c) if same else (category != c))[0]
        if len(pool) == 0:
            raise ValueError("every sequence has one category: there is no negative to draw")
        picks = pool[rng.integers(0, len(pool), size=len(rows))]
        if same and len(pool) > 1:   # never the anchor itself: shift a clash to the next sequence of the pool
            at = np.searchsorted(pool, anchor[rows])
            clash = picks == anchor[rows]
            picks[clash] = pool[(at[clash] + 1 + rng.integers(0, len(pool) - 1, size=int(clash.sum()))) % len(pool)]
        out[rows] = picks
    return out


def positive_kinds(anchor: np.ndarray, positive: np.ndarray, category: np.ndarray,
                   instance: np.ndarray) -> dict[str, float]:
    """Share of the positives (sequence indices, as the anchors) in each of POSITIVE_KINDS, from each sequence's
    ``category`` and ``instance``; an instance is one object, named within its category."""
    same_category = category[positive] == category[anchor]
    own_sequence = positive == anchor
    own_object = same_category & (instance[positive] == instance[anchor]) & ~own_sequence
    shares = (own_sequence, own_object, same_category & ~own_sequence & ~own_object, ~same_category)
    return {kind: float(np.mean(share)) for kind, share in zip(POSITIVE_KINDS, shares)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("masks", help="a masks-<key>.npz of rws eval's feature cache, with categories")
    parser.add_argument("--seeds", type=positive_int, default=3, help="N seeds: FIRST .. FIRST+N-1")
    parser.add_argument("--first-seed", type=int, default=0, help="FIRST (0)")
    parser.add_argument("--categories", type=positive_int, help="K (default: the number of true categories)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch and BLAS threads")
    args = parser.parse_args()
    apply_thread_policy(COMPUTE, args.threads, uses_torch=True)
    masks = MaskSet.load(args.masks)
    if (masks.category < 0).any():
        parser.error(f"{args.masks}: {int((masks.category < 0).sum())} masks have no category; the oracle needs all")
    params = MethodParams()
    index = masks.sequence_index
    category = np.zeros(len(masks.sequence_ids), dtype=np.int64)
    category[index] = masks.category     # given masks: one category a sequence
    instance = np.zeros(len(masks.sequence_ids), dtype=np.int64)
    instance[index] = masks.instance
    has_instances = bool((masks.instance >= 0).all())
    kinds = []
    k = args.categories or len(np.unique(category))
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    results = {row: {"acc": [], "positive": [], "negative": []} for row in ROWS}
    for seed in seeds:
        graph = ours_graph(build_graph(masks.features, index, params.graph, seed=seed), masks.mid_level, index,
                           params.graph, seed=seed)
        walk = random_walk_triplets(graph.walk, graph.weights, params.n_triplets, seed, params.positive_self)
        if has_instances:
            kinds.append(positive_kinds(walk.anchor, walk.positive, category, instance))
        rng = np.random.default_rng(seed)
        positives = true_draws(walk.anchor, category, True, rng)
        negatives = true_draws(walk.anchor, category, False, rng)
        train = TrainParams(**{**asdict(params.train), "seed": seed})
        for row in ROWS:
            positive = positives if row in ("true positives", "both") else walk.positive
            negative = negatives if row in ("true negatives", "both") else walk.negative
            triplets = Triplets(walk.anchor, positive, negative, walk.confidence)
            model, _ = train_projection(masks.features, mask_triplets(triplets, index, seed=seed), train)
            labels = label_masks(embed(model, masks.features), index, k, seed, "sequence-spectral",
                                 partition=params.partition, mid_level=masks.mid_level)
            results[row]["acc"].append(100 * cluster_accuracy(masks.category, labels))
            results[row]["positive"].append(100 * np.mean(category[positive] == category[walk.anchor]))
            results[row]["negative"].append(100 * np.mean(category[negative] != category[walk.anchor]))
            print(f"  seed {seed} {row:15s} ACC {results[row]['acc'][-1]:5.1f}", flush=True)
    print(f"{args.masks}: {len(masks.features)} masks, {len(masks.sequence_ids)} sequences, K = {k}, "
          f"seeds {seeds[0]}-{seeds[-1]}")
    for row, r in results.items():
        print(f"  {row:15s} ACC {np.mean(r['acc']):5.1f} ± {np.std(r['acc']):4.1f}  positives of the anchor's "
              f"category {np.mean(r['positive']):5.1f}%  negatives of another {np.mean(r['negative']):5.1f}%  "
              f"({', '.join(f'{v:.1f}' for v in r['acc'])})")
    if kinds:
        print("  the graph's positives: " + ", ".join(
            f"{kind} {100 * np.mean([seed_kinds[kind] for seed_kinds in kinds]):.1f}%" for kind in POSITIVE_KINDS))


if __name__ == "__main__":
    main()
