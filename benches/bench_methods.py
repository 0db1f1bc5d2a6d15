"""Score compared methods on a feature cache of rws eval, without segmenting or featurizing again.

rws eval stores the masks and features it collected as ``masks-<key>.npz`` in its --cache-dir
(~/.cache/rws by default); this runs ``run_methods`` (the code behind rws eval's tables) on one such
file, for the methods and seeds asked, with rws eval's method flags. Prints ACC / ARI / NMI per method, the
seconds of one run, and the K estimated per seed with --categories auto. Run:
    python benches/bench_methods.py MASKS.npz [--methods kmeans,rws-sequence-spectral] [--seeds 5]
        [--first-seed 0] [--categories 10|auto] [--json OUT] [rws eval's method flags, e.g. --partial-track-share 0]
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from common.params import parse_categories, positive_int
from common.threads import COMPUTE, apply_thread_policy
from rws.cli import add_method_flags, method_params_from_args
from rws.evaluate import DEFAULT_METHOD, METHODS, MaskSet, run_methods


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("masks", help="a masks-<key>.npz of rws eval's feature cache")
    parser.add_argument("--methods", default=f"kmeans,{DEFAULT_METHOD}",
                        help=f"comma-separated, from: {', '.join(METHODS)}; 'all' for every one")
    parser.add_argument("--seeds", type=positive_int, default=5, help="N seeds: FIRST .. FIRST+N-1")
    parser.add_argument("--first-seed", type=int, default=0,
                        help="FIRST (0); runs of more seeds can be split over processes this way")
    parser.add_argument("--categories", type=parse_categories, default="auto",
                        help="K, or 'auto' to estimate it per seed as rws eval --categories auto does")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch and BLAS threads")
    parser.add_argument("--json", help="write the scores, timings and estimated K to this file")
    add_method_flags(parser)
    args = parser.parse_args()
    apply_thread_policy(COMPUTE, args.threads, uses_torch=True)
    methods = list(METHODS) if args.methods == "all" else args.methods.split(",")
    unknown = sorted(set(methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {', '.join(unknown)}; choose from {', '.join(METHODS)}")
    masks = MaskSet.load(args.masks)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    timings: dict = {}
    estimated: list = []
    skipped: dict = {}
    scores, _, _ = run_methods(masks, args.categories, seeds, method_params_from_args(args), methods,
                               timings=timings, estimated=estimated, skipped=skipped)
    print(f"{args.masks}: {len(masks.features)} masks, {len(masks.sequence_ids)} sequences, seeds {seeds[0]}-{seeds[-1]}"
          + (f", K estimated {estimated}" if estimated else f", K = {args.categories}"))
    for method in methods:
        if method in skipped:
            print(f"  {method:28s} left out: {skipped[method]}")
            continue
        s = scores[method]
        runs = ", ".join(f"{v:.1f}" for v in s["acc"]["runs"])
        print(f"  {method:28s} ACC {s['acc']['mean']:5.1f} ± {s['acc']['std']:4.1f}  ARI {s['ari']['mean']:.3f}  "
              f"NMI {s['nmi']['mean']:.3f}  {np.mean(timings[method + '_s']):5.1f} s a run  ({runs})")
    if args.json:
        with open(args.json, "w") as out:
            json.dump({"masks": args.masks, "scores": scores, "timings": timings, "estimated": estimated,
                       "skipped": skipped}, out, indent=1)


if __name__ == "__main__":
    main()
