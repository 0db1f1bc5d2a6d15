"""The `rws` command line."""
from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import tempfile

from rws import certs, live
from common.params import add_params, non_negative_int, params_from_args, parse_categories, positive_int
from common.recording import RecordingError

DEFAULT_CACHE = os.path.join(os.environ.get("XDG_CACHE_HOME", os.path.expanduser("~/.cache")), "rws")

_positive_int = positive_int

# rws eval's flags, generated from the stages' own parameter dataclasses (field names)
EVAL_GRAPH = ("lam", "horizon", "n_global_clusters", "partial_track_share", "columns")
EVAL_TRAIN = ("epochs", "alpha", "cancel_false_negatives")
EVAL_METHODS = ("n_triplets",)


def add_synth_parser(sub) -> None:
    p = sub.add_parser("synth", help="render a synthetic RGB-D benchmark recording (MCAP)",
                       description="Render a synthetic RGB-D benchmark with Open3D's CPU ray caster and "
                                   "write it as one MCAP recording with ground truth.")
    from services.recorder.presets import preset_names
    p.add_argument("--preset", choices=preset_names(), default="turntable",
                   help="turntable: one object per video rotating a full turn (CORe50-like); "
                        "tabletop: 3-6 objects on a table seen by a moving camera (YCB-like)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed; the same seed gives the same recording")
    p.add_argument("--out", required=True, help="output MCAP file")
    p.add_argument("--rendered-categories", type=_positive_int,
                   help="how many categories to render (preset default: 10)")
    p.add_argument("--instances", type=_positive_int, help="instances per category (preset default: 5)")
    p.add_argument("--videos-per-instance", type=_positive_int, help="turntable: videos of each instance")
    p.add_argument("--scenes", type=_positive_int, help="tabletop: number of videos")
    p.add_argument("--frames", type=_positive_int, help="frames per video")
    from services.recorder.presets import SensorChoice
    add_params(p, SensorChoice)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def cmd_synth(args) -> int:
    from services.recorder.synth import generate, preset_config
    overrides = {k: v for k, v in {"n_categories": args.rendered_categories, "instances_per_category": args.instances,
                                   "videos_per_instance": args.videos_per_instance, "n_scenes": args.scenes,
                                   "frames_per_video": args.frames}.items() if v is not None}
    config = preset_config(args.preset, seed=args.seed, sensor=args.sensor, **overrides)
    info = generate(config, args.out, progress=not args.quiet)
    print(f"wrote {args.out}: {info.attributes.get('n_frames', '?')} frames, "
          f"{len(info.category_names)} categories ({', '.join(info.category_names)})")
    return 0


def add_eval_parser(sub) -> None:
    from services.featurizer.featurize import FeaturizerParams
    from services.recorder.datasets import dataset_names
    from services.recorder.ros2.params import BAG_FIELDS, Ros2Params
    from services.tracker.live import LiveTrackParams
    p = sub.add_parser("eval", help="run the paper's experiment on a recording and write its tables",
                       description="Segment, track and featurize a recording, then compare features + k-means, "
                                   "DEC, DeepCluster, tracking, transitive invariance, the paper's random-walk "
                                   "variants and ours, the default (Table I), and the sequence-matching methods "
                                   "(Table II).")
    p.add_argument("source", metavar="PATH",
                   help="MCAP recording made by `rws synth` or `rws record`, or with --dataset a data set folder")
    p.add_argument("--dataset", choices=dataset_names(),
                   help="read PATH as this published data set layout instead of a recording")
    p.add_argument("--stride", type=_positive_int, default=1, help="with --dataset: keep every Nth frame of a video")
    p.add_argument("--max-frames", type=_positive_int, help="with --dataset: read at most this many frames")
    p.add_argument("--merge-clamps", action="store_true",
                   help="ycb-video: large and extra-large clamp are one category (the paper's K = 20)")
    add_params(p.add_argument_group("--dataset rosbag2 (PATH: a bag folder, or one .mcap or .db3 file)"),
               Ros2Params, only=BAG_FIELDS)
    p.add_argument("--seg", choices=["given", "auto", "both"], default="both",
                   help="segmentation: given (ground-truth masks), auto (our depth segmenter) or both")
    p.add_argument("--seeds", type=_positive_int, default=3, help="number of seeds (0..N-1) to average over")
    p.add_argument("--categories", type=parse_categories,
                   help="number of categories K: a positive integer (default: the true number, so figures stay "
                        "comparable to the paper), or 'auto' to estimate it from the data (clustering stability "
                        "of the sequences' features; the estimate per seed is printed and written to the JSON)")
    add_params(p, LiveTrackParams, only=["min_sequence_length", "join_touching"])
    p.add_argument("--json", help="write all numbers to this JSON file")
    p.add_argument("--report", help="write report.md and PNG pictures into this folder")
    add_params(p, FeaturizerParams, only=["extractor", "backend", "precision"])
    p.add_argument("--cache-dir", default=DEFAULT_CACHE, help="where extracted features (and, in its models/, "
                   "the CNN exported for --backend onnxruntime or openvino) are cached")
    p.add_argument("--no-cache", action="store_true", help="always extract features again")
    p.add_argument("--threads", type=positive_int, default=None,
                   help="CPU threads for the CNN, the training and BLAS (default: every CPU this process may use; "
                        "idle threads sleep instead of spinning, see common/threads.py)")
    spread = p.add_mutually_exclusive_group()
    spread.add_argument("--dask-scheduler", metavar="ADDRESS",
                        help="run the CNN on the workers of this Dask cluster (tcp://HOST:8786; workers started "
                             "with `dask worker ADDRESS --nthreads 1` where rws is installed; pip install "
                             "'rws[distributed]'), the same features as in this process")
    spread.add_argument("--dask-workers", type=positive_int, metavar="N",
                        help="run the CNN on a local Dask cluster of N worker processes, one thread each")
    add_method_flags(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def add_method_flags(parser) -> None:
    """The compared methods' flags of rws eval (also benches/bench_methods.py's)."""
    from rws.params import MethodParams
    from services.grapher.params import GraphParams, PartitionParams
    from services.trainer.params import TrainParams
    add_params(parser, GraphParams, only=EVAL_GRAPH)
    add_params(parser, MethodParams, only=EVAL_METHODS)
    add_params(parser, TrainParams, only=EVAL_TRAIN)
    add_params(parser.add_argument_group("the default method's sequence partition"), PartitionParams)


def method_params_from_args(args):
    """MethodParams from the flags of :func:`add_method_flags`."""
    from rws.params import MethodParams
    from services.grapher.params import GraphParams, PartitionParams
    from services.trainer.params import TrainParams
    return params_from_args(MethodParams, args, only=EVAL_METHODS,
                            base=MethodParams(graph=params_from_args(GraphParams, args, only=EVAL_GRAPH),
                                              train=params_from_args(TrainParams, args, only=EVAL_TRAIN),
                                              partition=params_from_args(PartitionParams, args)))


def _eval_options(args):
    from rws.experiment import EvalOptions
    methods = method_params_from_args(args)
    modes = ("given", "auto") if args.seg == "both" else (args.seg,)
    return EvalOptions(segmentations=modes, seeds=tuple(range(args.seeds)), n_categories=args.categories,
                       extractor=args.extractor, methods=methods, min_sequence_length=args.min_sequence_length,
                       join_touching=args.join_touching,
                       cache_dir=None if args.no_cache else args.cache_dir, progress=not args.quiet,
                       backend=args.backend, precision=args.precision, model_cache_dir=os.path.join(args.cache_dir, "models"),
                       dask_scheduler=args.dask_scheduler, dask_workers=args.dask_workers)


def print_tables(results: dict) -> None:
    from rws.evaluate import DEFAULT_METHOD, MATCHING_METHODS, METHODS
    from rws.report import MATCHING_TITLES, METHOD_TITLES, format_summary, format_counts, segmentation_lines
    for mode, r in results["modes"].items():
        print(f"\n{mode} segmentation: {r['n_masks']} masks, {r['n_sequences']} sequences, "
              f"{r['n_videos']} videos; skipped: {format_counts(r['skipped'])}")
        categories = r.get("categories") or {}
        if categories.get("estimated"):
            print(f"K estimated per seed: {', '.join(map(str, categories['estimated']))}"
                  + (f" (true: {categories['true']})" if categories.get("true") else ""))
        for method, why in (r.get("methods_left_out") or {}).items():
            print(f"{METHOD_TITLES[method]} left out: {why}")
        if not r["methods"]:
            found = (r.get("default_labels") or {}).get("sizes") or []
            print(f"no ground truth to score against; {METHOD_TITLES[DEFAULT_METHOD]} found {len(found)} "
                  f"categories of {', '.join(map(str, found))} masks (per sequence in the --json output)")
            continue
        width = max(len(METHOD_TITLES[m]) for m in METHODS)   # the column fits the longest title
        print(f"{'Table I: method':{width}s} {'ACC %':>14s} {'ARI':>14s} {'NMI':>14s}")
        for m in METHODS:
            s = r["methods"].get(m)
            if s is not None:
                print(f"{METHOD_TITLES[m]:{width}s} " + " ".join(
                    format_summary(s[k], 1 if k == "acc" else 3).rjust(14) for k in ("acc", "ari", "nmi")))
        print("Table II (best f_0.5): " + ", ".join(
            f"{MATCHING_TITLES[m]} {r['matching'][m]['f_beta']:.3f}" for m in MATCHING_METHODS))
        if r.get("segmentation"):
            print("\n".join(segmentation_lines(r["segmentation"])))


def cmd_eval(args) -> int:
    from common.threads import COMPUTE, apply_thread_policy
    apply_thread_policy(COMPUTE, args.threads, uses_torch=True)
    from rws.experiment import dataset_source, evaluate_source, recording_source
    if args.dataset is None:
        source = recording_source(args.source)
    else:
        options = {"merge_clamps": True} if args.merge_clamps and args.dataset == "ycb-video" else {}
        if args.dataset == "rosbag2":
            from services.recorder.ros2.params import BAG_FIELDS
            options = {name: getattr(args, name) for name in BAG_FIELDS}
        source = dataset_source(args.dataset, args.source, args.stride, args.max_frames, **options)
    if not source.category_names and args.categories is None:
        raise ValueError(f"{source.name} has no ground truth, so the number of categories is unknown: "
                         "pass --categories K or --categories auto")
    results = evaluate_source(source, _eval_options(args), args.json, args.report)
    print_tables(results)
    if args.json:
        print(f"\nwrote {args.json}")
    if args.report:
        print(f"wrote {os.path.join(args.report, 'report.md')}")
    return 0


def add_demo_parser(sub) -> None:
    p = sub.add_parser("demo", help="generate a small turntable benchmark and evaluate it end to end",
                       description="Render a small turntable recording, run every stage and print Table I "
                                   "and Table II; with --out, keeps the recording, JSON and report there.")
    p.add_argument("--out", help="folder that keeps the recording, results.json and report/ (default: a "
                                 "temporary folder, removed at the end)")
    p.add_argument("--seed", type=non_negative_int, default=0, help="random seed of the generated recording")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def cmd_demo(args) -> int:
    from common.threads import COMPUTE, apply_thread_policy
    apply_thread_policy(COMPUTE, uses_torch=True)
    out = args.out or tempfile.mkdtemp(prefix="rws-demo-")
    os.makedirs(out, exist_ok=True)
    try:
        return _demo(args, out)
    finally:
        if args.out is None:   # a temporary folder is ours to remove; --out keeps what was made
            shutil.rmtree(out, ignore_errors=True)


def _demo(args, out: str) -> int:
    from rws.evaluate import MethodParams
    from rws.experiment import EvalOptions, evaluate_source, recording_source
    from services.recorder.synth import generate, preset_config
    path = os.path.join(out, "turntable-small.mcap")
    # the ideal sensor: the demo shows the whole method working on a small, clean recording
    config = preset_config("turntable", seed=args.seed, n_categories=6, instances_per_category=3,
                           videos_per_instance=2, frames_per_video=12, sensor="ideal")
    generate(config, path, progress=not args.quiet)
    print(f"wrote {path}")
    options = EvalOptions(seeds=(0,), methods=MethodParams(n_triplets=10000), cache_dir=None,
                          progress=not args.quiet)
    results = evaluate_source(recording_source(path), options, os.path.join(out, "results.json"),
                              os.path.join(out, "report"))
    print_tables(results)
    if args.out is not None:
        print(f"\nwrote {out}/results.json and {out}/report/report.md")
    else:
        print("\n(the recording, results.json and the report were in a temporary folder, now removed: "
              "--out DIR keeps them)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rws", description="Self-supervised discovery of object categories in "
                                     "RGB-D video with random walks on a graph of tracked sequences.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_synth_parser(sub)
    add_eval_parser(sub)
    add_demo_parser(sub)
    live.add_run_parser(sub)
    live.add_up_parser(sub)
    live.add_labels_parser(sub)
    live.add_status_parser(sub)
    live.add_record_parser(sub)
    certs.add_certs_parser(sub)
    from rws import foxglove_export, foxglove_view, ros2_out
    ros2_out.add_ros2_parser(sub)
    foxglove_view.add_view_parser(sub)
    foxglove_export.add_export_parser(sub)
    return parser


COMMANDS = {"synth": cmd_synth, "eval": cmd_eval, "demo": cmd_demo, "run": live.cmd_run, "up": live.cmd_up,
            "labels": live.cmd_labels, "status": live.cmd_status, "record": live.cmd_record, "certs": certs.cmd_certs,
            "ros2": lambda args: _lazy("ros2_out", "cmd_ros2", args),
            "view": lambda args: _lazy("foxglove_view", "cmd_view", args),
            "export": lambda args: _lazy("foxglove_export", "cmd_export", args)}


def _lazy(module: str, command: str, args) -> int:
    import importlib
    return getattr(importlib.import_module(f"rws.{module}"), command)(args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return COMMANDS[args.command](args)
    except (RecordingError, ValueError, FileNotFoundError) as exc:
        print(f"rws {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"rws {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
