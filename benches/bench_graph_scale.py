"""The graph at scale: offline build time and peak memory at 1k, 10k, 100k sequences, the live grapher's
cost of adding one sequence at each size, and a label refresh's time and memory.

Synthetic sequences from a seeded mixture: 50 category centres, an instance offset per sequence, per-frame
noise (``--frames`` frames of ``--dim``-d float32 each). Each size runs in its own child process, so the
peak resident memory printed (resource.getrusage ru_maxrss of that child) is that size's alone; the features
are part of it. Run (one thread, as measured in the README):

    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --sizes 1000 10000 --dim 1280
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --sizes 100000 --dim 128
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --sizes 1000 3000 --backend dense   # the crossover
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --sizes 1000 10000 100000 --dim 128 --incremental
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --sizes 1000 10000 --dim 128 --incremental --mid-level 112
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --relabel --sizes 10000 100000 --dim 128
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --incremental --sizes 10000 --dim 128 \
        --relabel-max 10000 --background-refresh-max 10000   # the worker's adds during a refresh
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --relabel --sizes 3000 --compare-dense
    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --relabel --sizes 1000 2000 --compare-dense \
        --dense-partition-max-sequences 1   # the crossover

``--relabel`` times what a label refresh runs (IncrementalGraph.relabel: labels.label_masks with the default
sequence partition, K = ``--categories`` (20), the features standing in for Gamma(Phi), then the majority per
sequence and the renaming to the previous labels) and the estimate of K (partition.estimate_categories), on the
same mixture without building the graph; ``--background-refresh-max`` runs the live grapher's refresh off
its worker thread (services.grapher.service.compute_labels on IncrementalGraph.label_inputs, on its own thread
as GrapherWiring.refresh_labels starts it) while the main thread does what the worker does meanwhile: add
sequences one by one and sample a batch every ``--sample-every``, until the refresh is done; it prints how many
were added, how long each add and each batch took (the longest of those is the longest an arriving sequence
waits; a refresh on the worker thread made it wait the whole refresh), and whether the labels equal
IncrementalGraph.relabel's on the same masks (with ``--relabel-max`` at that size too); ``--compare-dense``
also runs the dense partition on the same sequences and prints its time and the adjusted Rand index between
the two.

``--blocks S`` builds the offline graph from the mixture generated S sequences at a time
(builder.build_graph_from_blocks: two passes over the blocks, one block's features held at a time), the way
it is built from per-video feature caches that do not fit in memory together; S is rounded down to a multiple
of the mixture's generator step (136 sequences at 30 frames), so the blocks are exactly the rows of the whole
array. 100,000 x 30 x 1280 float32 features alone are 15 GB, too much beside the graph on a 24 GB machine, so
the in-memory 100k run uses 128-d features (the graph's own cost depends on d only in the k-means and W-
steps) and the 1280-d one needs ``--blocks``:

    OMP_NUM_THREADS=1 python benches/bench_graph_scale.py --sizes 100000 --dim 1280 --blocks 2048

Its build_s includes generating every block twice (read_s, the time spent in read_block; build_s minus
read_s is the build's own time), features_gb is one block's features.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import subprocess
import sys
import time

import numpy as np


def mixture(n: int, frames: int, dim: int, seed: int, categories: int = 20, views: int = 12, first: int = 0):
    """(features (n * frames, dim) float32, sequence_index): sequences ``first``.. of a seeded mixture.

    A frame is its category's centre + a viewpoint direction of that category (the frames of a sequence
    turn through ``views`` of them, from a random start) + the instance's offset + noise, so that, as on
    real recordings, sequences of one category share global clusters (W+ is a few per cent dense)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(categories, dim)).astype(np.float32) * 2.0
    view_dirs = rng.normal(size=(categories, views, dim)).astype(np.float32) * 1.5
    out = np.empty((n * frames, dim), dtype=np.float32)
    step = mixture_step(frames)
    for start in range(0, n, step):   # in blocks, so the generator's float64 temporaries stay small
        block = np.random.default_rng([seed, first + start])
        m = min(step, n - start)
        category = block.integers(0, categories, m)
        view = (block.integers(0, views, m)[:, None] + np.arange(frames)[None] * views // frames) % views
        x = (centres[category][:, None] + view_dirs[category[:, None], view]
             + 0.7 * block.normal(size=(m, 1, dim)).astype(np.float32)
             + 0.5 * block.normal(size=(m, frames, dim)).astype(np.float32))
        out[start * frames:(start + m) * frames] = x.reshape(m * frames, dim)
    return out, np.repeat(np.arange(n), frames)


def mixture_step(frames: int) -> int:
    """Sequences per generator block of :func:`mixture` (each block's generator is seeded by its first
    sequence): blocks of whole steps from a multiple of it, mixture(m, ..., first=start), are the rows of the
    whole array."""
    return max(1, 4096 // max(frames, 1))


def block_plan(n: int, per_block: int, frames: int) -> list[tuple[int, int]]:
    """(first sequence, sequences) of each block of ``per_block`` sequences, rounded down to a multiple of
    mixture_step (at least one step), so that the blocks' mixtures concatenated are mixture(n, ...)."""
    step = mixture_step(frames)
    size = max(step, per_block // step * step)
    return [(start, min(size, n - start)) for start in range(0, n, size)]


def peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024 ** 2


def offline(n: int, args) -> dict:
    from services.grapher.builder import GraphParams, build_graph, build_graph_from_blocks
    from services.grapher.sampling import random_walk_triplets
    params = dataclasses.replace(GraphParams(), backend=args.backend, max_candidates=args.max_candidates)
    timings: dict = {}
    blocked = {}
    if args.blocks:
        plan = block_plan(n, args.blocks, args.frames)

        def read_block(b):
            start, m = plan[b]
            return mixture(m, args.frames, args.dim, args.seed, first=start)
        t0 = time.perf_counter()
        graph = build_graph_from_blocks(read_block, [m * args.frames for _, m in plan], params, seed=args.seed,
                                        timings=timings)
        built = time.perf_counter() - t0
        features_gb = max(m for _, m in plan) * args.frames * args.dim * 4 / 1e9
        blocked = {"blocks": len(plan), "sequences_per_block": plan[0][1], "read_s": timings["read blocks"],
                   "build_s_without_reads": built - timings["read blocks"],
                   "all_features_gb": n * args.frames * args.dim * 4 / 1e9}
    else:
        features, sequence_index = mixture(n, args.frames, args.dim, args.seed)
        features_gb = features.nbytes / 1e9
        t0 = time.perf_counter()
        graph = build_graph(features, sequence_index, params, seed=args.seed, timings=timings)
        built = time.perf_counter() - t0
    t = time.perf_counter()
    random_walk_triplets(graph.walk, graph.weights, args.triplets, seed=args.seed)
    sampled = time.perf_counter() - t
    edges = int((graph.weights > 0).sum()) // 2
    return {"n": n, "mode": "offline", "dim": args.dim, "backend": "sparse" if graph.sparse else "dense",
            "build_s": built, "steps_s": timings, "triplets_s": sampled, "edges": edges,
            "candidate_pairs": int(graph.similarity.nnz // 2) if graph.sparse else None,
            "peak_rss_gb": peak_gb(), "features_gb": features_gb, **blocked}


def incremental(n: int, args) -> dict:
    from services.grapher.builder import GraphParams
    from services.grapher.incremental import IncrementalGraph
    features, sequence_index = mixture(n, args.frames, args.dim, args.seed)
    # mid-level columns of the same sequences (the same categories and views: the mixture's draws come first)
    mid = mixture(n, args.frames, args.mid_level, args.seed)[0] if args.mid_level else None
    params = dataclasses.replace(GraphParams(), backend=args.backend, max_candidates=args.max_candidates)
    # n sequences added (in one add() by default: its first refit builds the graph as offline), then refitted
    # once more (what the live grapher does whenever the masks grew by refit_growth); no refit while timing
    graph = IncrementalGraph(params, refit_growth=1e9, seed=args.seed)
    t0 = time.perf_counter()
    bounds = np.searchsorted(sequence_index, np.arange(n + 1))
    batch = args.batch or n
    for start in range(0, n, batch):
        stop = min(start + batch, n)
        graph.add([(f"s{i}", "cam0", f"v{i // 4}", features[bounds[i]:bounds[i + 1]],
                    None if mid is None else mid[bounds[i]:bounds[i + 1]]) for i in range(start, stop)])
    t = time.perf_counter()
    graph.refit()
    refit = time.perf_counter() - t
    built = time.perf_counter() - t0
    extra, _ = mixture(args.adds, args.frames, args.dim, args.seed, first=n)
    extra_mid = mixture(args.adds, args.frames, args.mid_level, args.seed, first=n)[0] if args.mid_level else None
    add_s, add_cpu = [], []
    for i in range(args.adds):
        rows = slice(i * args.frames, (i + 1) * args.frames)
        item = [(f"new{i}", "cam0", f"w{i}", extra[rows], None if extra_mid is None else extra_mid[rows])]
        t, c = time.perf_counter(), time.process_time()
        graph.add(item)
        add_s.append(time.perf_counter() - t)
        add_cpu.append(time.process_time() - c)   # CPU time: what a busy machine does not inflate
    t = time.perf_counter()
    graph.sample_triplets(args.triplets, seed=args.seed)
    sampled = time.perf_counter() - t
    result = {"n": n, "mode": "incremental", "mid_level": args.mid_level, "sparse": graph.is_sparse,
              "build_s": built, "refit_s": refit,
              "add_median_ms": 1e3 * float(np.median(add_s)), "add_max_ms": 1e3 * float(np.max(add_s)),
              "add_cpu_median_ms": 1e3 * float(np.median(add_cpu)), "add_cpu_max_ms": 1e3 * float(np.max(add_cpu)),
              "add_max_index": int(np.argmax(add_s)),
              "triplets_s": sampled, "peak_rss_gb": peak_gb()}
    if n <= args.relabel_max:   # a label refresh (labels.py's default partition; features stand in for Gamma)
        t = time.perf_counter()
        graph.relabel(graph.features, 20, seed=args.seed)
        result["relabel_s"] = time.perf_counter() - t
        result["peak_rss_gb"] = peak_gb()
    if n <= args.background_refresh_max:
        result.update(background_refresh(graph, n, args))
        result["peak_rss_gb"] = peak_gb()
    return result


def background_refresh(graph, n: int, args) -> dict:
    """A label refresh on its own thread while this one adds sequences and samples, as the grapher's worker."""
    import contextlib
    from types import SimpleNamespace

    from services.grapher.service import compute_labels, in_background
    options = SimpleNamespace(seed=args.seed, kmeans_n_init=10, labelling="sequence-spectral")
    pool, _ = mixture(args.refresh_pool, args.frames, args.dim, args.seed, first=n + args.adds)
    synchronous = graph.labels   # relabel() on the same masks, if --relabel-max ran it
    inputs = graph.label_inputs()
    t0 = time.perf_counter()
    future = in_background(lambda: compute_labels(inputs, None, args.categories, options,
                                                  lambda job: contextlib.nullcontext()))
    add_s, sample_s = [], []
    while not future.done() and len(add_s) < args.refresh_pool:
        i = len(add_s)
        t = time.perf_counter()
        graph.add([(f"during{i}", "cam0", f"d{i}", pool[i * args.frames:(i + 1) * args.frames])])
        add_s.append(time.perf_counter() - t)
        if args.sample_every and len(add_s) % args.sample_every == 0:
            t = time.perf_counter()
            graph.sample_triplets(args.triplets_per_batch, seed=args.seed + len(sample_s))
            sample_s.append(time.perf_counter() - t)
    k, labels = future.result()
    refresh_s = time.perf_counter() - t0
    t = time.perf_counter()
    graph.install_labels(labels)
    install_s = time.perf_counter() - t
    steps = add_s + sample_s
    return {"refresh_in_background_s": refresh_s, "install_s": install_s,
            "refresh_sequences": inputs.n_sequences, "added_during_refresh": len(add_s),
            "pool_exhausted": len(add_s) >= args.refresh_pool, "batches_during_refresh": len(sample_s),
            "add_during_refresh_median_ms": 1e3 * float(np.median(add_s)) if add_s else None,
            "add_during_refresh_max_ms": 1e3 * float(np.max(add_s)) if add_s else None,
            "batch_during_refresh_max_s": float(np.max(sample_s)) if sample_s else None,
            "longest_worker_step_s": float(np.max(steps)) if steps else None,
            "labels_equal_relabel": None
            if synchronous is None or len(synchronous.sequence_labels) != inputs.n_sequences else bool(np.array_equal(graph.labels.sequence_labels, synchronous.sequence_labels)
                      and np.array_equal(graph.labels.mask_labels, synchronous.mask_labels))}


def relabel(n: int, args) -> dict:
    from sklearn.metrics import adjusted_rand_score

    from services.grapher.labels import label_masks, sequence_labels, stable_relabel
    from services.grapher.params import PartitionParams
    from services.grapher.partition import estimate_categories
    features, sequence_index = mixture(n, args.frames, args.dim, args.seed)
    params = PartitionParams(**({} if args.dense_partition_max_sequences is None
                                else {"dense_partition_max_sequences": args.dense_partition_max_sequences}))
    t = time.perf_counter()
    masks = label_masks(features, sequence_index, args.categories, args.seed, partition=params)
    partition_s = time.perf_counter() - t
    t = time.perf_counter()
    sequences = sequence_labels(masks, sequence_index, n)
    stable_relabel(np.concatenate([sequences, np.full(len(masks), -1)]), np.concatenate([sequences, masks]))
    rename_s = time.perf_counter() - t
    result = {"n": n, "mode": "relabel", "dim": args.dim,
              "partition": "dense" if n <= params.dense_partition_max_sequences else "sparse",
              "partition_s": partition_s, "rename_s": rename_s, "peak_rss_gb_partition": peak_gb()}
    t = time.perf_counter()
    k, _ = estimate_categories(features, sequence_index, seed=args.seed)
    result.update(estimate_k=k, estimate_s=time.perf_counter() - t)
    if args.compare_dense:
        t = time.perf_counter()
        dense = label_masks(features, sequence_index, args.categories, args.seed,
                            partition=dataclasses.replace(params, dense_partition_max_sequences=n))
        result.update(dense_partition_s=time.perf_counter() - t,
                      ari_sparse_dense=float(adjusted_rand_score(dense[::args.frames], masks[::args.frames])))
    result.update(peak_rss_gb=peak_gb(), features_gb=features.nbytes / 1e9)
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--frames", type=int, default=30)
    parser.add_argument("--dim", type=int, default=1280)
    parser.add_argument("--backend", default="auto", choices=["auto", "dense", "sparse"])
    parser.add_argument("--max-candidates", type=int, default=64)
    parser.add_argument("--triplets", type=int, default=20000)
    parser.add_argument("--blocks", type=int, default=0, metavar="SEQUENCES_PER_BLOCK",
                        help="offline: build from the mixture generated this many sequences at a time (rounded "
                             "down to a multiple of the generator's step; 0: the whole array in memory)")
    parser.add_argument("--incremental", action="store_true", help="the live grapher's add cost instead")
    parser.add_argument("--batch", type=int, default=0,
                        help="sequences per add() while building (incremental; 0: all in one)")
    parser.add_argument("--adds", type=int, default=20, help="single sequences added and timed (incremental)")
    parser.add_argument("--mid-level", type=int, default=0, metavar="M",
                        help="incremental: M mid-level columns beside each mask's features, as the featurizer sends "
                             "112 (the default graph then also keeps its graph on them, GraphParams.columns); 0: none")
    parser.add_argument("--relabel-max", type=int, default=0,
                        help="also time one label refresh at sizes up to this (incremental)")
    parser.add_argument("--background-refresh-max", type=int, default=0,
                        help="also run one label refresh off the worker thread at sizes up to this, adding "
                             "sequences and sampling meanwhile (incremental)")
    parser.add_argument("--sample-every", type=int, default=20,
                        help="--background-refresh-max: sample a batch after this many adds (0: never), as the "
                             "grapher's --sample-every")
    parser.add_argument("--triplets-per-batch", type=int, default=2000,
                        help="--background-refresh-max: triplets per batch, as the grapher's")
    parser.add_argument("--refresh-pool", type=int, default=5000,
                        help="--background-refresh-max: at most this many sequences added during the refresh")
    parser.add_argument("--relabel", action="store_true",
                        help="a label refresh and the estimate of K on the mixture instead (no graph)")
    parser.add_argument("--categories", type=int, default=20, help="K of the label refresh (--relabel)")
    parser.add_argument("--compare-dense", action="store_true",
                        help="--relabel: also the dense partition, and the ARI between the two")
    parser.add_argument("--dense-partition-max-sequences", type=int,
                        help="--relabel: the partition's dense threshold (default: PartitionParams'); 1 for the "
                             "sparse partition at every size")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps((relabel if args.relabel else incremental if args.incremental else offline)(args.one, args)))
        return
    for n in args.sizes:
        argv = [a for a in sys.argv[1:]]
        child = subprocess.run([sys.executable, __file__, *argv, "--one", str(n)], capture_output=True, text=True)
        if child.returncode != 0:
            print(f"{n}: failed (exit {child.returncode})\n{child.stderr[-2000:]}", flush=True)
            continue
        result = json.loads(child.stdout.strip().splitlines()[-1])
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
