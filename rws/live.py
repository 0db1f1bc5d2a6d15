"""The live pipeline's `rws` commands: run, up, labels, status, record.

- ``rws run <service> [flags]``: one service process (``rws run <service> --help``).
- ``rws up [--recording FILE]``: router plus every service as separate
  processes on this machine, a recording streamed through, labels printed
  as they refresh; Ctrl-C stops every process.
- ``rws labels [--json]``: the current labels, with a Zenoh get.
- ``rws status``: which services are alive (liveliness) and their counters.
- ``rws record OUT.mcap [--key KEYEXPR]``: record keys into an MCAP file.

Without ``--connect`` or ``--config``, labels, status and record talk to a
router on this machine (``tcp/127.0.0.1:7447``, the default of `rws up`).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

from common.keys import Keys
from common.zenoh_session import add_zenoh_arguments, client_arguments

LOCAL_ROUTER = "tcp/127.0.0.1:7447"

SERVICE_MODULES = {
    "router": "rws.router", "recorder": "services.recorder.service", "segmenter": "services.segmenter.service",
    "featurizer": "services.featurizer.service", "tracker": "services.tracker.service",
    "grapher": "services.grapher.service", "trainer": "services.trainer.service",
    "record": "services.recorder.record",
}
PIPELINE = ("segmenter", "featurizer", "tracker", "grapher", "trainer")


def zenoh_reason(exc: Exception) -> str:
    """Zenoh's error without the location in its own Rust sources (``... at /root/.cargo/...``)."""
    return re.sub(r"\s+at\s+/\S+", "", str(exc)).strip() or type(exc).__name__


def _cli_session(args):
    """A session for a command-line client: the flags, else a client of the local router."""
    import zenoh
    from common.zenoh_session import open_session
    if not args.connect and not args.config:
        args.mode = args.mode or "client"
        args.connect = [LOCAL_ROUTER]
        args.no_multicast_scouting = True
    try:
        return open_session(args, connect_timeout_s=5.0)
    except zenoh.ZError as exc:
        raise ValueError(f"cannot reach {', '.join(args.connect) or 'a Zenoh router'} ({zenoh_reason(exc)}); "
                         "pass the endpoint `rws up` printed with -e, or --config") from None


# ---------------------------------------------------------------- rws run

# what `rws run` starts (`rws record` is its own command, though the harness starts it like a service)
RUNNABLE = tuple(name for name in SERVICE_MODULES if name != "record")


def add_run_parser(sub) -> None:
    # no automatic --help: `rws run SERVICE --help` must reach the service's own parser
    p = sub.add_parser("run", help=f"run one service process ({', '.join(RUNNABLE)})", add_help=False,
                       description="Run one service as its own process; `rws run SERVICE --help` lists its flags.")
    p.add_argument("-h", "--help", action="store_true", help="show this help and exit")
    p.add_argument("service", nargs="?", choices=RUNNABLE, help="the service to run")
    p.add_argument("args", nargs=argparse.REMAINDER, help="the service's own flags")
    p.set_defaults(run_parser=p)


def cmd_run(args) -> int:
    import importlib
    if args.service is None:
        args.run_parser.print_help()
        return 0 if args.help else 2
    return importlib.import_module(SERVICE_MODULES[args.service]).main(args.args)


# ---------------------------------------------------------------- rws record

def add_record_parser(sub) -> None:
    # its flags are services.recorder.record's; this parser only adds the local router as the default peer
    p = sub.add_parser("record", help="record key expressions of a running pipeline into an MCAP file",
                       add_help=False, description="`rws record OUT.mcap [--key KEYEXPR] [--duration S]`")
    p.add_argument("-h", "--help", action="store_true", help="show every flag and exit")
    p.add_argument("out", nargs="?", help="MCAP file to write")
    p.add_argument("args", nargs=argparse.REMAINDER, help="--key, --duration and the Zenoh flags")


def cmd_record(args) -> int:
    from services.recorder.record import main as record_main
    if args.help or args.out is None:
        return record_main(["--help"] if args.help else [])
    rest = list(args.args)
    if "--connect" not in rest and "-e" not in rest and "--config" not in rest and "-c" not in rest:
        rest += ["--mode", "client", "--connect", LOCAL_ROUTER, "--no-multicast-scouting"]
    return record_main([args.out, *rest])


# ---------------------------------------------------------------- rws labels

def add_labels_parser(sub) -> None:
    p = sub.add_parser("labels", help="print the current category labels (a Zenoh get on the labels key)")
    add_zenoh_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--camera", help="only this camera")
    p.add_argument("--video", help="only this video")
    p.add_argument("--sequence", help="only this sequence")
    p.add_argument("--category", help="only these category ids, e.g. 2 or 2|5")
    p.add_argument("--masks", action="store_true", help="include every mask's label")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the answer (default 5)")


def labels_selector(keys: Keys, camera: str | None = None, **filters) -> str:
    """The selector of a labels get: the camera in the key, other filters as parameters."""
    # `is`, not `in (None, False)`: category 0 == False, and it is a filter like any other
    params = ";".join(f"{k}={'true' if v is True else v}" for k, v in filters.items() if v is not None and v is not False)
    return keys.labels(camera) + (f"?{params}" if params else "")


def get_labels(session, selector: str, timeout: float):
    """The LabelTable answered for ``selector`` (tables of several cameras merged); ValueError if none."""
    from common.wire import LabelTable, decode_labels
    tables, errors = [], []
    for reply in session.get(selector, timeout=timeout):
        if reply.ok is not None:
            tables.append(decode_labels(reply.ok.payload.to_bytes()))
        else:
            errors.append(reply.err.payload.to_string())
    if not tables:
        raise ValueError(f"no labels for {selector}: " + ("; ".join(errors) or "no grapher answered"))
    if len(tables) == 1:
        return tables[0]
    first = tables[0]
    masks = None if any(t.mask_labels is None for t in tables) else np.concatenate([t.mask_labels for t in tables])
    return LabelTable(first.model_version, first.refreshed_at, first.n_categories,
                      sum((t.sequence_ids for t in tables), []), sum((t.camera_ids for t in tables), []),
                      sum((t.video_ids for t in tables), []), np.concatenate([t.labels for t in tables]),
                      np.concatenate([t.mask_counts for t in tables]), masks, first.n_total)


def labels_as_dict(table) -> dict:
    out = {"model_version": table.model_version, "refreshed_at": table.refreshed_at,
           "n_categories": table.n_categories, "n_total": table.n_total,
           "sequences": [{"sequence_id": s, "camera_id": c, "video_id": v, "category": int(k), "masks": int(m)}
                         for s, c, v, k, m in zip(table.sequence_ids, table.camera_ids, table.video_ids,
                                                  table.labels, table.mask_counts)]}
    if table.mask_labels is not None:
        starts = np.concatenate([[0], np.cumsum(table.mask_counts)[:-1]]).astype(int)
        for entry, start, count in zip(out["sequences"], starts, table.mask_counts):
            entry["mask_labels"] = table.mask_labels[start:start + count].tolist()
    return out


def format_labels(table, limit: int | None = None) -> str:
    when = time.strftime("%H:%M:%S", time.localtime(table.refreshed_at))
    sizes = np.bincount(table.labels, minlength=table.n_categories) if len(table) else []
    lines = [f"model version {table.model_version}, refreshed {when}: {len(table)} of {table.n_total} sequences, "
             f"{table.n_categories} categories (" + ", ".join(f"{k}: {n}" for k, n in enumerate(sizes)) + ")",
             f"{'category':>8}  {'sequence':24s} {'camera':8s} {'video':16s} {'masks':>5}"]
    order = np.lexsort((np.array(table.sequence_ids, dtype=object).astype(str), table.labels))
    shown = order if limit is None else order[:limit]
    for i in shown:
        lines.append(f"{int(table.labels[i]):>8}  {table.sequence_ids[i]:24s} {table.camera_ids[i]:8s} "
                     f"{table.video_ids[i]:16s} {int(table.mask_counts[i]):>5}")
    if len(shown) < len(order):
        lines.append(f"... and {len(order) - len(shown)} more (rws labels)")
    return "\n".join(lines)


def cmd_labels(args) -> int:
    session, keys = _cli_session(args)
    try:
        selector = labels_selector(keys, args.camera, video=args.video, sequence=args.sequence,
                                   category=args.category, masks=args.masks)
        table = get_labels(session, selector, args.timeout)
    finally:
        session.close()
    print(json.dumps(labels_as_dict(table), indent=1) if args.json else format_labels(table))
    return 0


# ---------------------------------------------------------------- rws status

def add_status_parser(sub) -> None:
    p = sub.add_parser("status", help="list the services that are alive and their message counters")
    add_zenoh_arguments(p)
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for answers (default 3)")


def alive_services(session, keys: Keys, timeout: float) -> list[tuple[str, str]]:
    """(service, instance) of every liveliness token under the namespace."""
    found = []
    for reply in session.liveliness().get(keys.health(), timeout=timeout):
        if reply.ok is not None:
            found.append(keys.service_of(str(reply.ok.key_expr)))
    return sorted(found)


def service_status(session, keys: Keys, timeout: float) -> dict[tuple[str, str], dict]:
    from common.wire import decode_status
    out = {}
    for reply in session.get(keys.status(), timeout=timeout):
        if reply.ok is not None:
            status = decode_status(reply.ok.payload.to_bytes())
            out[(status["service"], status["instance"])] = status
    return out


PROGRESS_EVERY_S = 10.0   # rws up's one-line progress report, when something moved


def progress_line(info: dict[str, dict]) -> str:
    """rws up's progress, from each service's status figures: frames streamed, sequences closed and held,
    batches trained, the model version."""
    def figure(service: str, key: str):
        return info.get(service, {}).get(key, "-")
    return (f"frames streamed {figure('recorder', 'frames_sent')}, segmented "
            f"{figure('segmenter', 'frames_segmented')}; sequences closed {figure('tracker', 'sequences_closed')}, "
            f"in the graph {figure('grapher', 'sequences')}; triplet batches {figure('grapher', 'triplet_batches')}, "
            f"trained {figure('trainer', 'trained_batches')}, model v{figure('trainer', 'model_version')}")


def up_summary(grapher: dict, elapsed_s: float) -> str:
    """rws up's last line: what the pipeline learned in ``elapsed_s`` seconds, from the grapher's status."""
    settled = "settled" if grapher.get("settled") else "not settled yet"
    return (f"summary after {format_duration(elapsed_s)}: {grapher.get('sequences', 0)} sequences "
            f"({grapher.get('masks', 0)} masks), {grapher.get('triplet_batches', 0)} triplet batches, model "
            f"v{grapher.get('model_version', 0)}, K = {grapher.get('categories', '-')}, labels {settled}")


def format_duration(seconds: float) -> str:
    """'42 s', '3 min 07 s', '2 h 05 min'."""
    seconds = max(0.0, float(seconds))
    if seconds < 60:
        return f"{seconds:.0f} s"
    if seconds < 3600:
        return f"{int(seconds // 60)} min {int(seconds % 60):02d} s"
    return f"{int(seconds // 3600)} h {int(seconds % 3600 // 60):02d} min"


def format_size(n_bytes: float) -> str:
    """'812 B', '14.2 kB', '3.1 MB', '1.2 GB'."""
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{n_bytes:.0f} B"


def format_info(key: str, value) -> str:
    """A status figure as a person reads it: times of day for ``*_at`` stamps, durations for ``*_s``, sizes for
    ``*_bytes``, rates for ``*_per_s``; '-' for a value not there yet."""
    if value is None or (isinstance(value, float) and not np.isfinite(value)):
        return "-"
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if key.endswith("_at"):
            return time.strftime("%H:%M:%S", time.localtime(value))
        if key.endswith("_per_s"):
            return f"{value:.3g}/s"
        if key.endswith("_s"):
            return format_duration(value)
        if key.endswith("_bytes"):
            return format_size(value)
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def _total(counts: dict) -> int:
    return sum(v if isinstance(v, int) else sum(v.values()) for v in counts.values())


def cmd_status(args) -> int:
    session, keys = _cli_session(args)
    try:
        alive = alive_services(session, keys, args.timeout)
        statuses = service_status(session, keys, args.timeout)
    finally:
        session.close()
    if args.json:
        print(json.dumps([{"service": s, "instance": i, "status": statuses.get((s, i))} for s, i in alive], indent=1))
        return 0
    if not alive:
        print(f"no service alive under {keys.namespace!r}")
        return 1
    print(f"{'service':11s} {'instance':24s} {'up':>10} {'received':>9} {'published':>9} {'rejected':>8} "
          f"{'dropped':>7} {'missed':>6}  info")
    for service, instance in alive:
        st = statuses.get((service, instance))
        if st is None:
            print(f"{service:11s} {instance:24s} (alive, no status answer)")
            continue
        info = ", ".join(f"{k}={format_info(k, v)}" for k, v in st["info"].items())
        print(f"{service:11s} {instance:24s} {format_duration(st['uptime_s']):>10} {_total(st['received']):9d} "
              f"{_total(st['published']):9d} {_total(st['rejected']):8d} {_total(st['dropped']):7d} "
              f"{_total(st['missed']):6d}  {info}")
    return 0


# ---------------------------------------------------------------- rws up

def add_up_parser(sub) -> None:
    p = sub.add_parser("up", help="run the whole pipeline on this machine and print labels as they refresh",
                       description="Start a Zenoh router and every service as separate processes, stream a "
                                   "recording through them (a small generated one if none is given) and print "
                                   "the labels at each refresh. Ctrl-C stops everything.")
    p.add_argument("--recording", help="MCAP recording to stream (default: generate a small tabletop one)")
    p.add_argument("--listen", default=LOCAL_ROUTER,
                   help=f"router endpoint (default {LOCAL_ROUTER}; a free port if that one is taken)")
    p.add_argument("--namespace", default="rws", help="key prefix (default rws)")
    p.add_argument("--state-dir", help="where services keep state and logs (default: a new temporary folder)")
    p.add_argument("--secure", action="store_true",
                   help="the secured profile (deploy/README.md): certificates made into <state-dir>/certs, the "
                        "router on TLS with mutual authentication and access control, every process connecting "
                        "with its own identity")
    from common.params import add_params, parse_categories
    from services.featurizer.featurize import FeaturizerParams
    from services.grapher.params import GraphParams
    add_params(p, FeaturizerParams, only=["extractor", "backend", "precision"])
    p.add_argument("--categories", type=parse_categories,
                   help="K: a positive integer, or 'auto' to let the grapher estimate it (default: the "
                        "recording's number of categories where it names them, else auto; rws eval's rule)")
    p.add_argument("--rate", default="max", help="recorder rate: max (default), recorded or frames per second")
    p.add_argument("--duration", type=float, help="stop everything after this many seconds (default: Ctrl-C)")
    p.add_argument("--until-settled", action="store_true",
                   help="stop everything once the labels have settled (with --duration: whichever comes first)")
    p.add_argument("--rows", type=int, default=15, help="label rows printed per refresh (default 15)")
    p.add_argument("--record", metavar="OUT.mcap",
                   help="record every data stream of the run into this MCAP file from its first frame (a "
                        "separate `rws record` records from when it joins, and frames are not cached)")
    add_params(p.add_argument_group("graph (passed on to the grapher)"), GraphParams)


def free_endpoint(endpoint: str) -> str:
    """``endpoint`` (``tcp/`` or ``tls/``) if its port is free, else the same host on a free port."""
    protocol, address = endpoint.split("/", 1)
    host, port = address.rsplit(":", 1)
    with socket.socket() as s:
        try:
            s.bind((host, int(port)))
            return endpoint
        except OSError:
            s.bind((host, 0))
            return f"{protocol}/{host}:{s.getsockname()[1]}"


def demo_recording(folder: str) -> str:
    """A small tabletop recording (4 categories, 8 videos of 20 frames, 320x240), generated once and cached."""
    from services.recorder.synth import generate, preset_config
    path = os.path.join(folder, "rws-up-demo.mcap")
    if not os.path.exists(path):
        os.makedirs(folder, exist_ok=True)
        print(f"generating a demo recording {path} ...", flush=True)
        config = preset_config("tabletop", seed=0, n_categories=4, instances_per_category=2, n_scenes=8,
                               frames_per_video=20, objects_per_scene=(2, 4), sensor="ideal")
        generate(config, path + ".tmp")
        os.replace(path + ".tmp", path)
    return path


def terminate(children: list[subprocess.Popen], timeout: float) -> None:
    """SIGTERM to every child still running, all at once (they shut down in parallel); those still running
    ``timeout`` seconds later are killed. Returns when every child has exited."""
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for child in children:
        try:
            child.wait(max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()


class Processes:
    """Child processes started by `rws up` (or a test): each one's output goes to a log file."""

    def __init__(self, log_dir: str):
        self.log_dir = log_dir
        os.makedirs(log_dir, exist_ok=True)
        self.children: dict[str, subprocess.Popen] = {}

    def start(self, name: str, module: str, arguments: list[str]) -> subprocess.Popen:
        log = open(os.path.join(self.log_dir, f"{name}.log"), "ab")
        child = subprocess.Popen([sys.executable, "-m", module, *arguments], stdout=log, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL)
        log.close()
        self.children[name] = child
        return child

    def stop(self, name: str, timeout: float = 20.0) -> None:
        terminate([self.children.pop(name)], timeout)

    def stop_all(self, timeout: float = 20.0) -> None:
        terminate(list(self.children.values()), timeout)
        self.children.clear()

    def exited(self) -> list[tuple[str, int]]:
        return [(n, c.returncode) for n, c in self.children.items() if c.poll() is not None]


class SettleWatch:
    """Tells, from the grapher's status replies, when the labels have settled: the stream went quiet, the
    grapher drew its fresh batch on the settled graph, and the labels now come from a model trained after
    that (the trainer's fresh Gamma), so they will not change until new sequences come."""

    def __init__(self) -> None:
        self.settled = False

    def update(self, info: dict) -> bool:
        """True once, at the first status that shows settled labels; False before and after."""
        if self.settled or not info.get("settled") or info.get("settled_on_model") is None:
            return False
        self.settled = (info.get("labels_model_version") or 0) > info["settled_on_model"]
        return self.settled


def wait_alive(session, keys: Keys, services, timeout: float, processes: Processes | None = None) -> None:
    """Block until every named service holds a liveliness token; RuntimeError on timeout or a dead child."""
    deadline = time.monotonic() + timeout
    missing = set(services)
    while missing:
        missing -= {s for s, _ in alive_services(session, keys, 1.0)}
        dead = processes.exited() if processes else []
        if dead:
            raise RuntimeError(f"{', '.join(f'{n} (exit {c})' for n, c in dead)} stopped while starting; "
                               f"see the logs in {processes.log_dir}")
        if missing and time.monotonic() > deadline:
            raise RuntimeError(f"no liveliness from {sorted(missing)} after {timeout:.0f} s")
        if missing:
            time.sleep(0.5)


def cmd_up(args) -> int:
    import zenoh
    from common.params import params_from_args, to_argv
    from common.recording import read_info
    from services.grapher.params import GraphParams
    from common.wire import decode_labels_event
    from common.zenoh_session import open_client
    from services.recorder.capture import Capture
    state = args.state_dir or tempfile.mkdtemp(prefix="rws-up-")
    recording = args.recording or demo_recording(os.path.join(os.path.expanduser("~/.cache"), "rws"))
    categories = args.categories or len(read_info(recording).category_names) or "auto"
    endpoint = free_endpoint(args.listen)
    secure = None
    if args.secure:
        from rws.certs import local_deployment
        secure = local_deployment(os.path.join(state, "certs"), args.namespace)
        endpoint = "tls/" + endpoint.split("/", 1)[1]

    def config(service: str) -> str | None:
        """The Zenoh config (its identity's TLS settings) a process starts with; None in the open profile."""
        return secure.config(service) if secure else None

    def client(service: str) -> list[str]:
        return client_arguments(endpoint, args.namespace, config(service))
    processes = Processes(os.path.join(state, "logs"))
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    session = capture = None
    last_grapher: dict = {}
    started = time.monotonic()
    failed = True
    try:
        processes.start("router", SERVICE_MODULES["router"], [*(["--config", config("router")] if secure else []),
                                                              "--listen", endpoint, "--no-multicast-scouting",
                                                              "--namespace", args.namespace])
        for name in PIPELINE:
            extra = {"featurizer": ["--extractor", args.extractor, "--backend", args.backend,
                                    "--precision", args.precision],
                     "grapher": ["--state-dir", os.path.join(state, "grapher"), "--categories", str(categories),
                                 "--nice", "10", *to_argv(params_from_args(GraphParams, args))],
                     "trainer": ["--state-dir", os.path.join(state, "trainer"), "--nice", "10"]}.get(name, [])
            processes.start(name, SERVICE_MODULES[name], client(name) + extra)
        print(f"router on {endpoint}, namespace {args.namespace!r}{' (secured profile)' if secure else ''}; "
              f"logs in {processes.log_dir}", flush=True)
        session, keys = open_client(endpoint, args.namespace, 120.0, config("client"))
        wait_alive(session, keys, PIPELINE, timeout=300.0, processes=processes)
        flags = f"-e {endpoint}" + (f" -c {config('client')}" if secure else "")
        print(f"pipeline up; streaming {recording} (K = {categories}); "
              f"try: rws labels {flags}  |  rws status {flags}", flush=True)
        events: list = []
        shown: tuple | None = None
        session.declare_subscriber(keys.label_events, lambda s: events.append(s.payload.to_bytes()))
        # with the secured profile, a robot may publish only as its own camera (its identity's name)
        camera = ["--camera", secure.robot] if secure else []
        if args.record:     # subscribed before the first frame is sent, so nothing is missed
            capture = Capture(args.record)
            lock = threading.Lock()

            def write(sample) -> None:
                with lock:
                    capture.write(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())
            session.declare_subscriber(f"{args.namespace}/**", write)
        processes.start("recorder", SERVICE_MODULES["recorder"],
                        client("recorder") + ["--recording", recording, "--rate", args.rate, *camera])
        deadline = time.monotonic() + args.duration if args.duration else None
        watch, next_status = SettleWatch(), time.monotonic()
        started = time.monotonic()
        last_progress, next_progress, known = "", time.monotonic(), {}
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            time.sleep(0.2)
            if time.monotonic() >= next_status:
                next_status = time.monotonic() + 3.0
                statuses = {name: st["info"] for (name, _), st in service_status(session, keys, 1.0).items()}
                grapher = [{"info": statuses["grapher"]}] if "grapher" in statuses else []
                if grapher:
                    last_grapher = grapher[0]["info"]
                known.update(statuses)      # the recorder's figures stay after it finished
                line = progress_line(known)
                if line != last_progress and time.monotonic() >= next_progress:
                    print(f"[{time.strftime('%H:%M:%S')}] {line}", flush=True)
                    last_progress, next_progress = line, time.monotonic() + PROGRESS_EVERY_S
                if grapher and watch.update(grapher[0]["info"]):
                    print(f"\n[{time.strftime('%H:%M:%S')}] labels settled (model "
                          f"v{grapher[0]['info']['labels_model_version']}, K = {grapher[0]['info'].get('categories')}): "
                          "the stream is quiet and they come from the model trained on the settled graph; they "
                          "change again only with new sequences. "
                          + ("Stopping (--until-settled)." if args.until_settled else "Ctrl-C stops everything."),
                          flush=True)
                    if args.until_settled:
                        stop.set()
            dead = [(n, c) for n, c in processes.exited() if n != "recorder"]
            if dead:
                print(f"stopped unexpectedly: {dead}; see {processes.log_dir}", file=sys.stderr)
                return 1
            while events:
                event = decode_labels_event(events.pop(0))
                if events:      # only the newest refresh is worth printing
                    continue
                try:
                    table = get_labels(session, keys.labels(), 5.0)
                except ValueError as exc:
                    print(exc, file=sys.stderr)
                    continue
                labelling = (tuple(table.sequence_ids), tuple(table.labels.tolist()))
                if labelling == shown:
                    print(f"[{time.strftime('%H:%M:%S')}] labels refreshed (model v{event.model_version}): "
                          "unchanged", flush=True)
                    continue
                shown = labelling
                print(f"\n[{time.strftime('%H:%M:%S')}] labels refreshed (model v{event.model_version})")
                print(format_labels(table, args.rows), flush=True)
        failed = False
        return 0
    except RuntimeError as exc:   # a service that never came up
        print(f"rws up: {exc}", file=sys.stderr)
        return 1
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh: {zenoh_reason(exc)}") from None
    finally:
        if session is not None:
            session.close()
        if capture is not None:
            capture.close()
            print(f"recorded the run into {args.record}", flush=True)
        print("stopping every process ...", file=sys.stderr, flush=True)
        processes.stop_all()
        if last_grapher:
            print(up_summary(last_grapher, time.monotonic() - started), flush=True)
        if args.state_dir is None and not failed:   # our temporary folder; kept after a failure for its logs
            shutil.rmtree(state, ignore_errors=True)
            print("removed the temporary state folder (--state-dir DIR keeps the state and the logs)", flush=True)
