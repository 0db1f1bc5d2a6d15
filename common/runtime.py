"""What every service process shares: its session, health token, status reply and message loop.

A service declares subscribers whose Zenoh callbacks only queue the sample;
one loop on the main thread decodes and handles samples in arrival order and
runs periodic jobs, so the stage code never runs on Zenoh's threads and
needs no locks. A message that fails validation is counted as a reject and
logged, and the loop goes on; so does it after any other error in a handler.

Quality of service (the choice per stream is made where each stream is
declared, in the services):

- ``lossy`` streams (raw frames, track updates) use a plain publisher with
  CongestionControl.DROP: under load Zenoh drops them rather than stall the
  camera; the receiver counts the holes.
- ``reliable`` streams use zenoh.ext's AdvancedPublisher with
  CongestionControl.BLOCK, a sample cache, sample-miss detection (periodic
  heartbeats) and publisher detection, and AdvancedSubscriber with
  history (late-joiner detection) and heartbeat recovery: a consumer that
  restarts queries the caches for what it missed, and a gap Zenoh cannot
  fill is reported to the miss listener and counted. The bound: a cache
  holds the last ``cache`` samples per key, so a consumer down for longer
  than that many samples loses the older ones; services that persist the
  last sequence number per publisher (grapher, trainer) then detect and
  count the loss (see common.streams.SourceGaps).
"""
from __future__ import annotations

import argparse
import contextlib
import logging
import os
import queue
import re
import signal
import socket
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass

import zenoh
import zenoh.ext

from common.params import positive_int
from common.streams import StreamCounters
from common.threads import LIGHT, apply_thread_policy, prefer_passive_wait
from common.wire import encode_status
from common.zenoh_session import add_zenoh_arguments, open_session

log = logging.getLogger(__name__)

# Publisher caches and subscriber histories of the reliable streams, in
# samples per key. These are the bounds within which a restart loses
# nothing: a consumer down while more than ``cache`` samples are published
# on a key gets only the newest ``cache`` of them back (the grapher and the
# trainer then count the gap, see common.streams.SourceGaps).
SEGMENTS_CACHE = 64        # one per frame, 60-300 KB with the colour image
FEATURES_CACHE = 256       # one per frame, a few KB per mask
SEQUENCES_CACHE = 2000     # one per closed sequence, 5-150 KB
VIDEO_END_CACHE = 16
TRIPLETS_CACHE = 64        # a few hundred KB per batch
MODEL_CACHE = 4            # only the newest version matters to the grapher
LABEL_EVENTS_CACHE = 1

# How often a reliable publisher announces its last sequence number (every
# period, published or not), so subscribers notice a lost last sample, also
# one lost while a link was down and healed after the stream went quiet.
HEARTBEAT_S = 1.0
# The loop wakes at least this often to run periodic jobs and notice a stop.
TICK_S = 0.1
# How often a service that should have peers checks it has any (and warns if not).
CONNECTION_CHECK_S = 10.0


@dataclass
class Received:
    """A sample as the loop hands it to a handler."""

    key: str
    payload: bytes
    attachment: bytes | None
    source: str         # the publishing entity's global id, "" for a plain put
    sn: int             # its sequence number for that publisher, -1 if none
    received_ns: int    # when Zenoh delivered it (wall clock, for latency traces)
    started_ns: int = 0  # when the loop handed it to the handler


def default_state_dir(service: str) -> str:
    """Where a service persists its state unless told otherwise: $XDG_STATE_HOME/rws/<service>."""
    base = os.environ.get("XDG_STATE_HOME", os.path.expanduser("~/.local/state"))
    return os.path.join(base, "rws", service)


def default_instance() -> str:
    return re.sub(r"[^A-Za-z0-9_.\-]", "_", f"{socket.gethostname()}-{os.getpid()}")


def add_service_arguments(parser: argparse.ArgumentParser, cpu: bool = True) -> None:
    """The flags every service takes: Zenoh's, --instance, -v and (with ``cpu``) --threads and --nice."""
    add_zenoh_arguments(parser)
    parser.add_argument("--instance", default=None, help="instance name in health and status keys "
                        "(default: host-pid)")
    parser.add_argument("-v", "--verbose", action="store_true", help="log debug messages")
    if not cpu:     # a process that computes nothing (rws record) has no threads to limit
        return
    parser.add_argument("--threads", type=positive_int, default=None,
                        help="CPU threads for torch, ONNX Runtime, OpenVINO and BLAS in this process (default: by "
                             "role, see common/threads.py: the featurizer and the trainer every CPU this process "
                             "may use, other services 1)")
    parser.add_argument("--nice", type=int, default=0,
                        help="lower this process's CPU priority by this much (default 0); `rws up` gives the "
                             "grapher and trainer 10 so learning yields the CPU to the per-frame stages")


def limit_threads(n: int, uses_torch: bool = False) -> None:
    """At most ``n`` CPU threads for BLAS/OpenMP pools (threadpoolctl) and, where used, torch.

    torch is imported only when the service says it uses it or when the
    process already imported it: a service without torch (the router, the
    tracker) must not pay for its import.
    """
    from threadpoolctl import threadpool_limits
    if uses_torch or "torch" in sys.modules:
        import torch
        torch.set_num_threads(max(1, n))
    threadpool_limits(max(1, n))


def run_service(name: str, build_parser: Callable[[], argparse.ArgumentParser], wiring: Callable,
                argv: list[str] | None = None, *, uses_torch: bool = False,
                prepare: Callable[[argparse.Namespace], object] | None = None, role: str = LIGHT) -> int:
    """Every service's main: parse the flags, open the Service, build the stage's wiring, run until stopped.

    ``wiring(service, args)`` declares the stage's subscribers and jobs. A
    :class:`common.params.ConfigError` it raises (flags that cannot be used
    as given, such as flags that differ from the saved state) is logged and
    the process exits with code 2. ``prepare(args)``, if given, runs before
    the session opens (a service waits for its router for ever, so what can
    fail without the network, such as opening the recorder's source, fails
    first) and its result is passed on: ``wiring(service, args, prepared)``.
    A wiring with a ``run_to_end()`` method is a source that streams and
    ends (the recorder): it is run instead of the message loop. ``role``
    (common.threads: COMPUTE or LIGHT) sets the process's threads unless
    ``--threads`` does.
    """
    from common.params import ConfigError
    prefer_passive_wait()
    args = build_parser().parse_args(argv)
    prepared = prepare(args) if prepare is not None else None
    service = Service(name, args, uses_torch=uses_torch, role=role)
    try:
        stage = wiring(service, args) if prepare is None else wiring(service, args, prepared)
    except ConfigError as exc:
        log.error("%s cannot start: %s", name, exc)
        service.close()
        return 2
    if not hasattr(stage, "run_to_end"):
        service.run()
        return 0
    service.install_signal_handlers()
    try:
        stage.run_to_end()
    finally:
        service.close()
    return 0


class Publisher:
    """A declared publisher that counts what it sends."""

    def __init__(self, handle, stream: str, counters: StreamCounters):
        self._handle, self.stream, self._counters = handle, stream, counters

    def put(self, payload: bytes, attachment: bytes | None = None) -> None:
        self._handle.put(payload, attachment=attachment)
        self._counters.publish(self.stream)

    def matching(self) -> bool:
        """Whether any subscriber currently matches (plain publishers only)."""
        return bool(self._handle.matching_status.matching)

    def undeclare(self) -> None:
        self._handle.undeclare()


class Service:
    """One running service: call the declare methods, then :meth:`run`."""

    def __init__(self, name: str, args: argparse.Namespace, uses_torch: bool = False, role: str = LIGHT):
        logging.basicConfig(level=logging.DEBUG if getattr(args, "verbose", False) else logging.INFO,
                            format=f"%(asctime)s %(levelname)s {name}: %(message)s", force=True)
        threads = apply_thread_policy(role, getattr(args, "threads", None), uses_torch=uses_torch)
        if getattr(args, "nice", 0):
            os.nice(args.nice)
        self.name = name
        self.instance = getattr(args, "instance", None) or default_instance()
        # a service waits for its router however long it takes to come up
        self.session, self.keys = open_session(args, connect_timeout_s=-1)
        self.counters = StreamCounters()
        self.info: dict = {"threads": threads}   # service-specific figures for the status reply (plain values only)
        self._busy: dict[str, list[float]] = {}   # job -> [seconds, count]: where this process spends its time
        self.started = time.time()
        self._inbox: queue.Queue = queue.Queue()
        self._pending: dict[str, int] = defaultdict(int)
        self._pending_lock = threading.Lock()
        self._timers: list[list] = []   # [period_s, next_due, job]
        self._stop_hooks: list[Callable[[], None]] = []
        self._declared: list = []
        self._publishers: dict[str, Publisher] = {}
        self.stopping = threading.Event()
        self._token = None
        # a router waits for clients; anything else with no router or peer is cut off, and should say so
        self._endpoints = list(getattr(args, "connect", None) or [])
        self._needs_peers = getattr(args, "mode", None) != "router"
        self._declared.append(self.session.declare_queryable(self.keys.status(name, self.instance),
                                                             self._answer_status))

    # ------------------------------------------------------------ declarations

    def subscribe(self, stream: str, key: str, handler: Callable[[Received], None], *, reliable: bool,
                  history: int = 0, max_pending: int | None = None) -> None:
        """Queue samples of ``key`` for ``handler``.

        reliable: an AdvancedSubscriber that recovers missed samples from the
            publishers' caches (and, with ``history`` > 0, asks each publisher,
            including ones that appear later, for up to that many cached
            samples: what was published while this process was down).
        max_pending: for lossy streams, at most this many samples wait in the
            queue; more are dropped and counted, so a slow stage sheds the
            oldest load at its door instead of queueing without bound.
        """
        def enqueue(sample: zenoh.Sample) -> None:
            if max_pending is not None:
                with self._pending_lock:
                    if self._pending[stream] >= max_pending:
                        self.counters.drop(stream, "consumer busy (load shedding)")
                        return
                    self._pending[stream] += 1
            info = sample.source_info
            attachment = sample.attachment
            self._inbox.put((stream, handler, max_pending is not None, Received(
                str(sample.key_expr), sample.payload.to_bytes(),
                None if attachment is None else attachment.to_bytes(),
                f"{info.source_id.zid}/{info.source_id.eid}" if info is not None else "",
                int(info.source_sn) if info is not None else -1, time.time_ns())))

        if reliable:
            sub = zenoh.ext.declare_advanced_subscriber(
                self.session, key, enqueue,
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=history)
                if history > 0 else None,
                recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True),
                subscriber_detection=True)
            self._declared.append(sub.sample_miss_listener(lambda miss: self.counters.miss(stream, miss.nb)))
        else:
            sub = self.session.declare_subscriber(key, enqueue)
        self._declared.append(sub)

    def watch_liveliness(self, key: str, handler: Callable[[str, bool], None]) -> None:
        """Call ``handler(token key, alive)`` on the loop for every liveliness token matching ``key``: those alive
        now (history) and each one that appears or goes away later. A token goes away when its process stops or
        when the link to it is lost."""
        def enqueue(sample: zenoh.Sample) -> None:
            alive = sample.kind == zenoh.SampleKind.PUT
            self._inbox.put(("liveliness", lambda r: handler(r.key, alive), False,
                             Received(str(sample.key_expr), b"", None, "", -1, time.time_ns())))

        self._declared.append(self.session.liveliness().declare_subscriber(key, enqueue, history=True))

    def publisher(self, stream: str, key: str, *, reliable: bool, cache: int = 0, block: bool = False) -> Publisher:
        """The publisher of ``key`` (declared on first use); see the module doc for the two kinds.

        ``block`` makes a plain (not reliable) publisher wait instead of drop
        when the network is congested: for a sender that paces itself on the
        consumer (the recorder at --rate max), a drop would only cost a stall.
        """
        if key in self._publishers:
            return self._publishers[key]
        if reliable:
            handle = zenoh.ext.declare_advanced_publisher(
                self.session, key, congestion_control=zenoh.CongestionControl.BLOCK,
                reliability=zenoh.Reliability.RELIABLE,
                cache=zenoh.ext.CacheConfig(max(1, cache), replies_config=zenoh.ext.RepliesConfig(
                    congestion_control=zenoh.CongestionControl.BLOCK)),
                # periodic, not sporadic: a sporadic heartbeat is sent only after something new was published, so
                # samples published while a link was down, with nothing after them, were never recovered once it
                # healed (tests/integration/test_two_hosts.py); a periodic one costs ~100 bytes/s per publisher
                sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=HEARTBEAT_S),
                publisher_detection=True)
        else:
            handle = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK if block
                                                    else zenoh.CongestionControl.DROP)
        publisher = Publisher(handle, stream, self.counters)
        self._publishers[key] = publisher
        return publisher

    def every(self, period_s: float, job: Callable[[], None]) -> None:
        """Run ``job`` on the loop every ``period_s`` seconds."""
        self._timers.append([period_s, time.monotonic() + period_s, job])

    def call_soon(self, job: Callable[[], None]) -> None:
        """Run ``job`` once on the loop, after the samples queued before it; safe to call from any thread
        (a worker's done callback hands its result back this way)."""
        self._inbox.put((None, job, False, None))

    def on_stop(self, hook: Callable[[], None]) -> None:
        self._stop_hooks.append(hook)

    def declare(self, entity) -> None:
        """Keep ``entity`` (a queryable, a subscriber) declared until the service stops."""
        self._declared.append(entity)

    # ------------------------------------------------------------ status

    @contextlib.contextmanager
    def timed(self, job: str):
        """Add the time spent in the block to ``job`` in the status reply's busy_s."""
        start = time.perf_counter()
        try:
            yield
        finally:
            with self._pending_lock:
                entry = self._busy.setdefault(job, [0.0, 0])
                entry[0] += time.perf_counter() - start
                entry[1] += 1

    def status(self) -> dict:
        return {"service": self.name, "instance": self.instance, "pid": os.getpid(),
                "uptime_s": round(time.time() - self.started, 3), "zid": str(self.session.zid()),
                **self.counters.as_dict(), "info": dict(self.info), "busy": self._busy_snapshot()}

    def _busy_snapshot(self) -> dict:
        with self._pending_lock:
            return {job: {"seconds": round(seconds, 4), "count": count} for job, (seconds, count) in self._busy.items()}

    def _answer_status(self, query: zenoh.Query) -> None:
        query.reply(self.keys.status(self.name, self.instance), encode_status(self.status()))

    # ------------------------------------------------------------ loop

    def install_signal_handlers(self) -> None:
        """SIGINT and SIGTERM ask the service to stop (it finishes the message at hand first)."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: self.stopping.set())

    def ready(self) -> None:
        """Declare the health token: from now on `rws status` lists this service as alive.

        Called once everything is declared and any saved state is loaded, so
        that "alive" means "answering" (a grapher resuming a large state is
        not alive until its labels can be queried).
        """
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.health(self.name, self.instance))
            self._declared.append(self._token)
            log.info("%s %s up (zenoh id %s, namespace %s, %s)", self.name, self.instance, self.session.zid(),
                     self.keys.namespace, self._connections())
            if self._needs_peers:
                self.every(CONNECTION_CHECK_S, self._warn_if_alone)

    def _connections(self) -> str:
        routers, peers = len(list(self.session.info.routers_zid())), len(list(self.session.info.peers_zid()))
        return f"connected to {routers} router(s) and {peers} peer(s)"

    def _warn_if_alone(self) -> None:
        if not list(self.session.info.routers_zid()) and not list(self.session.info.peers_zid()):
            where = ", ".join(self._endpoints) or "no --connect endpoint given"
            log.warning("%s is connected to no router or peer (%s): nothing reaches it; check the endpoint and "
                        "that the router is running", self.name, where)

    def run(self) -> None:
        """Declare readiness, then handle samples and periodic jobs until SIGINT or SIGTERM; stop cleanly."""
        self.install_signal_handlers()
        self.ready()
        try:
            while not self.stopping.is_set():
                now = time.monotonic()
                wait = min([TICK_S] + [max(0.0, t[1] - now) for t in self._timers])
                try:
                    item = self._inbox.get(timeout=wait)
                except queue.Empty:
                    item = None
                if item is not None and item[0] is None:
                    self._run_job(item[1])
                elif item is not None:
                    self._handle(*item)
                self._run_due_timers()
        finally:
            self.close()

    def _handle(self, stream: str, handler, bounded: bool, received: Received) -> None:
        if bounded:
            with self._pending_lock:
                self._pending[stream] -= 1
        self.counters.receive(stream)
        received.started_ns = time.time_ns()
        try:
            with self.timed(f"handle {stream}"):
                handler(received)
        except ValueError as exc:
            # MessageError (a payload that fails validation) or the stage code's
            # clear message about input it cannot use
            self.counters.reject(stream, exc)
        except Exception as exc:  # a bug must not take the service down with it; it is logged in full
            log.exception("error handling a message on %s", stream)
            self.counters.reject(stream, f"{type(exc).__name__}: {exc}")

    def _run_due_timers(self) -> None:
        now = time.monotonic()
        for timer in self._timers:
            if now >= timer[1]:
                timer[1] = now + timer[0]
                self._run_job(timer[2], f"every {timer[0]:g} s: ")

    def _run_job(self, job: Callable[[], None], prefix: str = "") -> None:
        try:
            with self.timed(prefix + getattr(job, "__name__", "job")):
                job()
        except Exception:  # same as for handlers: log, keep the service alive
            log.exception("error in a job of %s", self.name)

    def pending(self) -> int:
        """Samples waiting in the queue."""
        return self._inbox.qsize()

    def close(self) -> None:
        for hook in self._stop_hooks:
            try:
                hook()
            except Exception:
                log.exception("error while stopping %s", self.name)
        self._stop_hooks.clear()
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # already gone with its session
                pass
        self._declared.clear()
        for publisher in self._publishers.values():
            try:
                publisher.undeclare()
            except Exception:
                pass
        self._publishers.clear()
        if not self.session.is_closed():
            self.session.close()
        log.info("%s %s stopped", self.name, self.instance)
