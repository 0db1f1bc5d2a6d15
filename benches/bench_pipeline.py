"""The live pipeline end to end on this machine: throughput, losses, per-stage latency, and agreement with rws eval.

    python benches/bench_pipeline.py [--frames 400] [--extractor efficientnet-lite0] [--offline] [--json OUT]

1. The default tabletop recording (``rws synth --preset tabletop --seed 0``,
   320x240), generated once into ~/.cache/rws; its first ``--frames`` frames
   are copied into a recording of their own, so that the live run and the
   offline evaluation see exactly the same frames.
2. Every per-frame stage alone, in this process, on those frames:
   ``segment_frame``; ``featurize`` (crop + extractor) on the segments found;
   ``LiveTracker.update`` on the features. The slowest one bounds the pipeline.
3. The pipeline: a router and the five services as separate processes on
   loopback, the recorder at ``--rate max`` (as fast as the pipeline
   accepts). Sustained frames/s come from the tracker's track updates;
   per-stage latency (queueing, processing, the wire) from the traces that
   ride along each frame; busy time per process from the status replies, and
   the CPU seconds each process used while the frames streamed (/proc; the
   recorder's from its first frame back to its last).
4. Losses: features, sequences and triplets published versus received, after
   the stream settled; sequence ids seen on the wire versus labelled.
5. With ``--offline``: once training settled, the live labels (masks=true)
   scored against the ground truth, and rws eval's own code
   (``collect_masks`` + ``run_methods``, automatic segmentation,
   the default method the grapher serves and k-means, same extractor) on the same recording, over
   the same ``--seeds`` as the live runs (one pipeline run per seed).
"""
from __future__ import annotations

import argparse
import itertools
import json
import os
import signal
import socket
import sys
import tempfile
import time

import numpy as np
import torch

from rws.certs import local_deployment
from rws.live import SERVICE_MODULES, Processes, alive_services, get_labels, labels_selector, service_status
from rws.live_eval import live_scores, mask_categories
from common.recording import RecordingWriter, iter_recording, read_info
from common.wire import decode_sequence, decode_tracks, read_trace
from common.zenoh_session import client_arguments, open_client
from services.featurizer.backends import precision_choices
from services.featurizer.extractors import extractor_names
from services.recorder.synth import default_recording

STAGES = ("recorder", "segmenter", "featurizer", "tracker")


def first_frames(source: str, n: int, out: str) -> str:
    info = read_info(source)
    with RecordingWriter(out, info) as writer:
        for frame, truth in itertools.islice(iter_recording(source), n):
            writer.write(frame, truth)
    return out


def stages_alone(recording: str, extractor_name: str, featurizer_threads: int, precision: str) -> dict:
    """Frames per second of each per-frame stage run on its own, on the recording's frames."""
    from common.threads import COMPUTE, apply_thread_policy
    from services.featurizer.featurize import FeaturizerParams, extractor_from_params, featurize
    from services.segmenter.segment import segment_frame
    from services.tracker.live import LiveTracker
    from common.wire import FeatureBatch
    frames = [f for f, _ in iter_recording(recording)]
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    segments = [segment_frame(f) for f in frames]
    seg_s = time.perf_counter() - t0
    # the featurizer service's own defaults: its backend (the fastest installed) with --threads featurizer_threads
    apply_thread_policy(COMPUTE, featurizer_threads, uses_torch=True)
    extractor = extractor_from_params(FeaturizerParams(extractor=extractor_name, precision=precision))
    featurize([(frames[0].color, s) for s in segments[0][:1]], extractor)   # warm-up, as the service's first frame
    t0 = time.perf_counter()
    features = [featurize([(f.color, s) for s in segs], extractor) if segs else np.zeros((0, extractor.dim), np.float32)
                for f, segs in zip(frames, segments)]
    feat_s = time.perf_counter() - t0
    torch.set_num_threads(1)
    tracker = LiveTracker()
    t0 = time.perf_counter()
    for f, segs, feats in zip(frames, segments, features):
        tracker.update(FeatureBatch(f.camera_id, f.video_id, f.index, f.timestamp_ns, extractor.name, segs, feats), 0.0)
    track_s = time.perf_counter() - t0
    n = len(frames)
    return {"frames": n, "masks": int(sum(len(s) for s in segments)), "backend": getattr(extractor, "backend", None),
            "fps": {"segmenter": n / seg_s, "featurizer": n / feat_s, "tracker": n / track_s}}


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds so far of process ``pid`` and its live child processes (the segmenter's
    workers), all threads (Linux /proc; nan where unreadable)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        children = []
        for task in os.listdir(f"/proc/{pid}/task"):
            with open(f"/proc/{pid}/task/{task}/children") as f:
                children += [int(c) for c in f.read().split()]
    except OSError:
        return float("nan")
    own = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")   # utime, stime: fields 14 and 15
    return own + sum(cpu_seconds(child) for child in children)


def percentiles(values) -> dict:
    v = np.asarray(values, dtype=float)
    return {"median_ms": float(np.median(v)), "p99_ms": float(np.percentile(v, 99))} if len(v) else {}


def latency_breakdown(traces: list[list]) -> dict:
    """Median and p99 (ms) of each stage's queueing and processing, and of each hop between stages."""
    parts: dict[str, list[float]] = {}
    for trace in traces:
        by_stage = {entry[0]: entry[1:] for entry in trace}
        if not all(s in by_stage for s in STAGES):
            continue
        for previous, stage in zip(STAGES, STAGES[1:]):
            received, started, sent = by_stage[stage]
            parts.setdefault(f"{previous} -> {stage} (wire)", []).append((received - by_stage[previous][2]) / 1e6)
            parts.setdefault(f"{stage} queued", []).append((started - received) / 1e6)
            parts.setdefault(f"{stage} processing", []).append((sent - started) / 1e6)
        parts.setdefault("end to end (recorder sent -> tracker sent)", []).append(
            (by_stage["tracker"][2] - by_stage["recorder"][2]) / 1e6)
    return {name: percentiles(v) for name, v in parts.items()}


def run_pipeline(recording: str, args, folder: str, seed: int) -> dict:
    namespace = f"rwsbench{os.getpid()}"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"{'tls' if args.secure else 'tcp'}/127.0.0.1:{s.getsockname()[1]}"
    # the secured profile: mutual TLS and access control, every process with its own identity (rws up --secure)
    deployment = local_deployment(os.path.join(folder, "certs"), namespace) if args.secure else None

    def config(name: str) -> list[str]:
        return ["--config", deployment.config(name)] if deployment else []

    def client(name: str) -> list[str]:
        return client_arguments(endpoint, namespace, deployment.config(name) if deployment else None)
    categories = len(read_info(recording).category_names)
    processes = Processes(os.path.join(folder, "logs"))
    try:
        processes.start("router", SERVICE_MODULES["router"], [*config("router"), "--listen", endpoint,
                                                              "--no-multicast-scouting", "--namespace", namespace])
        session, keys = open_client(endpoint, namespace, 120, deployment.config("client") if deployment else None)
        # as rws up: learning runs at a lower priority than the per-frame stages
        extra = {"segmenter": ["--workers", str(args.segmenter_workers)],
                 "featurizer": ["--extractor", args.extractor, "--threads", str(args.featurizer_threads),
                                "--precision", args.featurizer_precision],
                 "grapher": ["--state-dir", os.path.join(folder, "grapher"), "--categories", str(categories),
                             "--nice", str(args.nice), "--seed", str(seed)],
                 "trainer": ["--state-dir", os.path.join(folder, "trainer"), "--nice", str(args.nice), "--seed", str(seed)]
                 + (["--epochs-per-batch", str(args.trainer_epochs_per_batch)] if args.trainer_epochs_per_batch else [])}
        for name in ("segmenter", "featurizer", "tracker", "grapher", "trainer"):
            processes.start(name, SERVICE_MODULES[name], client(name) + extra.get(name, []))
        deadline = time.monotonic() + 300
        while {"segmenter", "featurizer", "tracker", "grapher", "trainer"} - {s for s, _ in alive_services(session, keys, 1)}:
            if time.monotonic() > deadline or processes.exited():
                raise RuntimeError(f"services did not come up: {processes.exited()}; logs in {processes.log_dir}")
            time.sleep(0.5)
        tracks, sequences = [], {}

        def on_tracks(sample):
            attachment = sample.attachment.to_bytes() if sample.attachment else None
            tracks.append((time.monotonic(), decode_tracks(sample.payload.to_bytes()), read_trace(attachment)))

        def on_sequence(sample):
            message = decode_sequence(sample.payload.to_bytes())
            sequences[message.sequence.sequence_id] = message

        session.declare_subscriber(keys.tracks(), on_tracks)
        session.declare_subscriber(keys.sequences(), on_sequence)
        time.sleep(2.0)   # let the bench's own subscriptions reach the router before frames flow
        cpu_before = {name: cpu_seconds(child.pid) for name, child in processes.children.items()}
        cpu_before["bench"] = time.process_time()
        started = time.monotonic()
        camera = ["--camera", deployment.robot] if deployment else []   # a robot may publish only as itself
        processes.start("recorder", SERVICE_MODULES["recorder"], client("recorder") + [
            "--recording", recording, "--rate", "max", "--window", str(args.window), *camera])
        n_frames = sum(1 for _ in iter_recording(recording, with_ground_truth=False))
        recorder_pid = processes.children["recorder"].pid
        recorder_from = None    # the recorder's CPU once the first frame came back (its start-up left out)
        while len(tracks) < n_frames and "recorder" not in dict(processes.exited()):
            if recorder_from is None and tracks:
                recorder_from = cpu_seconds(recorder_pid)
            time.sleep(0.2)
        recorder_cpu = cpu_seconds(recorder_pid) - (recorder_from if recorder_from is not None else float("nan"))
        while "recorder" not in dict(processes.exited()):
            time.sleep(0.2)
        stream_s = time.monotonic() - started
        # CPU each process used while the frames streamed (the busy times below are wall time, preemption
        # included); the recorder's from its first frame back to its last, read before it exits
        stream_cpu = {name: cpu_seconds(child.pid) - cpu_before[name]
                      for name, child in processes.children.items() if name in cpu_before and child.poll() is None}
        stream_cpu["bench"] = time.process_time() - cpu_before["bench"]
        if np.isfinite(recorder_cpu):
            stream_cpu["recorder"] = recorder_cpu
        # settle: the grapher sends one fresh batch on the final graph, the trainer trains a new Gamma on it,
        # and the grapher publishes labels from that Gamma
        settle_start, status, settled = time.monotonic(), {}, False
        while not settled and time.monotonic() - settle_start < args.settle_timeout:
            status = {svc: st for (svc, _), st in service_status(session, keys, 2.0).items()}
            g, t = status["grapher"]["info"], status["trainer"]["info"]
            if (g["settled"] and g["triplet_batches"] == t["trained_batches"] and t["pending_batches"] == 0
                    and g["labels_model_version"] == t["model_version"] > 0):
                settled = True
            else:
                time.sleep(3.0)
        settled_s = time.monotonic() - settle_start
        table = get_labels(session, labels_selector(keys, masks=True), 10.0)
        status = {svc: st for (svc, _), st in service_status(session, keys, 2.0).items()}
        session.close()
    finally:
        processes.stop_all()
    return {"tracks": tracks, "sequences": sequences, "status": status, "table": table, "stream_s": stream_s,
            "stream_cpu_s": stream_cpu, "settle_s": settled_s, "settled": settled, "n_frames": n_frames}


def sustained_fps(tracks, skip_fraction: float = 0.1) -> tuple[float, float]:
    """(frames/s over all track updates, frames/s after the first ``skip_fraction`` of them)."""
    times = np.array([t for t, *_ in tracks])
    whole = (len(times) - 1) / (times[-1] - times[0])
    skip = int(len(times) * skip_fraction)
    steady = (len(times) - skip - 1) / (times[-1] - times[skip])
    return float(whole), float(steady)


def total(counts: dict, stream: str) -> int:
    value = counts.get(stream, 0)
    return value if isinstance(value, int) else sum(value.values())


def losses(result: dict) -> dict:
    st = result["status"]
    return {
        "frames sent / segmented": (st["recorder"]["info"].get("frames_sent") if "recorder" in st else result["n_frames"],
                                    st["segmenter"]["info"].get("frames_segmented")),
        "frames dropped at the segmenter": st["segmenter"]["dropped"],
        "features published / received": (total(st["featurizer"]["published"], "features"),
                                          total(st["tracker"]["received"], "features")),
        "sequences published / grapher holds / trainer holds / seen by the bench": (
            total(st["tracker"]["published"], "sequences"), st["grapher"]["info"]["sequences"],
            st["trainer"]["info"]["stored_sequences"], len(result["sequences"])),
        "triplet batches published / trainer received / trained": (
            total(st["grapher"]["published"], "triplets"), total(st["trainer"]["received"], "triplets"),
            st["trainer"]["info"]["trained_batches"]),
        "missed (Zenoh miss listeners)": {s: v["missed"] for s, v in st.items() if v["missed"]},
        "never received (sequence-number holes)": {
            "grapher sequences": st["grapher"]["info"]["sequences_never_received"],
            "trainer sequences": st["trainer"]["info"]["sequences_never_received"],
            "trainer batches": st["trainer"]["info"]["batches_never_received"]},
        "rejected": {s: v["rejected"] for s, v in st.items() if v["rejected"]},
    }


def offline_scores(recording: str, extractor_name: str, precision: str, seeds: list[int]) -> dict:
    from rws.evaluate import DEFAULT_METHOD, MethodParams, collect_masks, run_methods
    from services.featurizer.featurize import FeaturizerParams, extractor_from_params
    torch.set_num_threads(2)
    # the live featurizer's extractor: its default backend, the same precision
    extractor = extractor_from_params(FeaturizerParams(extractor=extractor_name, precision=precision))
    masks = collect_masks(iter_recording(recording), "auto", extractor)
    k = len(np.unique(masks.category[masks.category >= 0]))
    scores, _, _ = run_methods(masks, len(read_info(recording).category_names) or k, seeds, MethodParams(),
                               methods=("kmeans", "rws-weighted", DEFAULT_METHOD))
    return {"n_masks": int(len(masks.features)), "n_sequences": len(masks.sequence_ids),
            **{m: {metric: s[metric]["mean"] for metric in s} | {"acc_runs": s["acc"]["runs"]} for m, s in scores.items()}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--recording", help="default: the default tabletop recording (generated once)")
    parser.add_argument("--frames", type=int, default=400, help="frames from the start of the recording (default 400)")
    parser.add_argument("--extractor", choices=extractor_names(), default="efficientnet-lite0")
    parser.add_argument("--featurizer-threads", type=int, default=1,
                        help="torch threads of the featurizer, alone and in the pipeline (default 1: with 2 on a "
                             "busy 2-core machine the CNN ran 10x slower, threads waiting for each other)")
    parser.add_argument("--featurizer-precision", choices=precision_choices(), default="fp32",
                        help="the featurizer's --precision (default fp32, its default)")
    parser.add_argument("--segmenter-workers", type=int, default=0,
                        help="the segmenter's --workers (default 0: its own default, one per CPU up to 2)")
    parser.add_argument("--trainer-epochs-per-batch", type=int, default=0,
                        help="the trainer's --epochs-per-batch (default 0: the trainer's own default)")
    parser.add_argument("--window", type=int, default=4, help="recorder frames in flight (default 4)")
    parser.add_argument("--no-alone", action="store_true", help="skip timing the stages alone (saves a few minutes "
                                                                   "when only the pipeline is compared)")
    parser.add_argument("--nice", type=int, default=10, help="nice of grapher and trainer (default 10, as rws up)")
    parser.add_argument("--settle-timeout", type=float, default=600.0)
    parser.add_argument("--offline", action="store_true", help="also score live labels and run rws eval's method")
    parser.add_argument("--seeds", type=lambda text: [int(v) for v in text.split(",")], default=[0],
                        help="run the pipeline once per seed (grapher and trainer --seed), e.g. 0,1,2 (default 0)")
    parser.add_argument("--json", help="write every figure to this JSON file")
    parser.add_argument("--secure", action="store_true",
                        help="the secured profile (mutual TLS, access control), as rws up --secure")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))   # unwind, so the child processes are stopped
    folder = tempfile.mkdtemp(prefix="rws-bench-")
    source = args.recording or default_recording("tabletop")
    recording = first_frames(source, args.frames, os.path.join(folder, "frames.mcap"))
    print(f"{args.frames} frames of {source} -> {recording}; extractor {args.extractor} ({args.featurizer_precision}), "
          f"featurizer threads {args.featurizer_threads}, {os.cpu_count()} CPUs", flush=True)

    alone = None if args.no_alone else stages_alone(recording, args.extractor, args.featurizer_threads,
                                                    args.featurizer_precision)
    if alone:
        slowest = min(alone["fps"], key=alone["fps"].get)
        print(f"stages alone on {alone['frames']} frames ({alone['masks']} masks): "
              + ", ".join(f"{k} {v:.1f} frames/s" for k, v in alone["fps"].items()) + f"; slowest: {slowest}"
              + (f" (featurizer backend {alone['backend']})" if alone["backend"] else ""), flush=True)

    runs = []
    for number, seed in enumerate(args.seeds):
        result = run_pipeline(recording, args, os.path.join(folder, f"seed{seed}"), seed)
        whole, steady = sustained_fps(result["tracks"])
        ratio = steady / alone["fps"][slowest] if alone else None
        print(f"\npipeline (seed {seed}): {len(result['tracks'])} of {result['n_frames']} frames tracked in "
              f"{result['stream_s']:.1f} s; sustained {steady:.2f} frames/s after warm-up ({whole:.2f} over the whole "
              f"stream)" + (f" = {100 * ratio:.0f}% of the slowest stage alone ({slowest}, "
                            f"{alone['fps'][slowest]:.2f} frames/s)" if alone else ""))
        if result["settled"]:
            print(f"settled (training on the final graph done) {result['settle_s']:.0f} s after the stream")
        else:
            print(f"NOT settled within --settle-timeout {args.settle_timeout:.0f} s: the live labels below are "
                  "not from the final model")
        run = {"seed": seed, "sustained_fps": steady, "whole_stream_fps": whole, "ratio_to_slowest": ratio,
               "stream_s": result["stream_s"], "settle_s": result["settle_s"],
               "settled": result["settled"], "losses": losses(result)}
        if number == 0:
            run["latency"] = latency_breakdown([trace for *_, trace in result["tracks"]][len(result["tracks"]) // 10:])
            print("\nper-frame latency after warm-up (ms):")
            for name, p in run["latency"].items():
                print(f"  {name:52s} median {p['median_ms']:8.1f}   p99 {p['p99_ms']:8.1f}")
            print("\nbusy time per process (s; count):")
            for service, st in sorted(result["status"].items()):
                jobs = sorted(st.get("busy", {}).items(), key=lambda kv: -kv[1]["seconds"])[:4]
                print(f"  {service:10s} " + "; ".join(f"{j} {v['seconds']:.1f} ({v['count']})" for j, v in jobs))
            run["busy"] = {s: st.get("busy", {}) for s, st in result["status"].items()}
            cpu = result["stream_cpu_s"]
            run["stream_cpu_s"] = cpu
            print(f"CPU seconds per process while the frames streamed ({result['stream_s']:.1f} s x {os.cpu_count()} "
                  f"CPUs = {result['stream_s'] * os.cpu_count():.0f} CPU-s; ms per frame in brackets): "
                  + ", ".join(f"{name} {v:.1f} ({1000 * v / result['n_frames']:.0f})"
                              for name, v in sorted(cpu.items(), key=lambda kv: -kv[1]))
                  + f"; total {sum(cpu.values()):.1f}")
        print("losses:")
        for name, value in run["losses"].items():
            print(f"  {name}: {value}")
        if args.offline:
            table = result["table"]
            run["live"] = live_scores(table, mask_categories(recording, [m.sequence for m in result["sequences"].values()]))
            print(f"live labels (seed {seed}, model v{table.model_version}, {len(table)} sequences, "
                  f"{run['live']['scored_masks']} scored masks): ACC {run['live']['acc']:.1f}%, "
                  f"ARI {run['live']['ari']:.3f}, NMI {run['live']['nmi']:.3f}; "
                  f"sequence ACC {run['live']['sequence_acc']:.1f}%", flush=True)
        runs.append(run)
    report = {"frames": args.frames, "extractor": args.extractor, "alone": alone, "runs": runs}
    if args.offline:
        offline = offline_scores(recording, args.extractor, args.featurizer_precision, args.seeds)
        live_acc = [r["live"]["acc"] for r in runs]
        from rws.evaluate import DEFAULT_METHOD
        ours = offline[DEFAULT_METHOD]
        print(f"\nrws eval on the same recording ({offline['n_masks']} masks, {offline['n_sequences']} sequences), "
              f"seeds {args.seeds}: {DEFAULT_METHOD} (what the grapher serves) ACC {ours['acc']:.1f}% "
              f"(runs {[round(a, 1) for a in ours['acc_runs']]}), rws-weighted {offline['rws-weighted']['acc']:.1f}%, "
              f"k-means ACC {offline['kmeans']['acc']:.1f}%")
        print(f"live ACC {np.mean(live_acc):.1f}% (runs {[round(a, 1) for a in live_acc]}); difference live - offline "
              f"({DEFAULT_METHOD}, mean over the same seeds): {np.mean(live_acc) - ours['acc']:+.1f} points")
        report["offline"] = offline
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
