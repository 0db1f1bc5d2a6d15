"""Grapher process: closed sequences in, triplet batches and category labels out (wiring only).

The graph itself is services.grapher.incremental. This module decides when
things happen: triplets are sampled every ``--sample-every`` new sequences
or ``--sample-every-s`` seconds; the trainer continues Gamma on each. Once
no sequence came for ``--quiet-s``, the global clusters are refitted on all
masks and one ``fresh`` batch of ``--settle-triplets`` is drawn on the
settled graph with the base seed: the trainer trains a new Gamma on it
alone, as rws eval does, so the settled labels are the offline method's on
the live graph. Silence is not always a quiet stream: while a tracker whose
liveliness token was seen is gone (stopped, or the link to it is down) the
grapher is in an outage and does not settle (a fresh batch then would cost
the trainer minutes for nothing); when the tracker is back, the quiet timer
starts again, so what its cache replays comes first. Labels are refreshed
when a new model version or new sequences arrived, at most every
``--refresh-min-s``. A refresh (the estimate of K when it is due, Gamma(Phi)
and the partition: minutes at 100,000 sequences) runs on a thread of its own
on the masks as they stood when it started, so the worker goes on adding
sequences and sampling triplets meanwhile; the worker then installs and
publishes its labels. Sequences that came during it wait for the next one.

Persistence: every accepted sequence is appended to a journal before the
next one is handled, the whole state is snapshotted every
``--snapshot-every-s`` seconds (and on shutdown) and the journal then
emptied; the latest model version is kept in its own file, the number of
batches sent (ids and seeds of later batches) in another, written after each
batch. A restart loads the snapshot, replays the journal and asks the
tracker's cache for sequences published meanwhile (history), skipping the
ones it has.

Labels are answered on ``<ns>/labels/**`` straight from Zenoh's thread out of
an immutable table swapped in at each refresh (the table for "everything" is
encoded once per refresh), so a get never waits for a refit or a k-means.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import sys
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import asdict, dataclass

import numpy as np
import zenoh

from common.codec import OUT_OF_RANGE, MessageError
from common.descriptors import split_columns
from common.journal import Journal, JournalRecord
from common.params import (KEEP, RESET, add_params, add_state_arguments, flags, param, params_from_args,
                           non_negative_int, parse_categories, positive_int, resolve_saved_state,
                           state_differences)
from common.runtime import (LABEL_EVENTS_CACHE, MODEL_CACHE, SEQUENCES_CACHE, TRIPLETS_CACHE, Received, Service,
                            add_service_arguments, default_state_dir, run_service)
from common.streams import SourceGaps
from common.wire import (LabelsEvent, LabelTable, ModelVersion, ClosedSequence, TripletBatch, decode_model,
                         decode_sequence, encode_labels, encode_labels_event, encode_triplets)
from services.grapher.builder import GraphParams
from services.grapher.incremental import IncrementalGraph, LabelInputs, SequenceLabels, partition_labels
from services.grapher.labels import LABELLINGS
from services.grapher.partition import estimate_categories
from services.grapher.queries import parse_parameters, select_rows
from services.trainer.live import load_projection
from services.trainer.projection import embed

log = logging.getLogger(__name__)

# K is estimated only from this many sequences on (estimate_categories wants several per category)
MIN_SEQUENCES_TO_ESTIMATE = 18


@dataclass
class GrapherOptions:
    """The grapher service's own parameters (the graph's are GraphParams)."""

    state_dir: str = param(default_factory=lambda: default_state_dir("grapher"), help="where the state is persisted")
    categories: int | str = param("auto", type=parse_categories,
                                  help="number of categories K: a positive integer, or 'auto' to estimate it from "
                                       "the sequences' features as rws eval --categories auto does (re-estimated "
                                       "when the sequences grew by a fifth, and when the stream settles)")
    labelling: str = param("sequence-spectral", choices=LABELLINGS,
                           help="how labels are drawn from Gamma(Phi): rws eval's default (the sequences "
                                "partitioned, each mask taking its sequence's label) or the paper's k-means per mask")
    refit_growth: float = param(0.25, help="refit the global clusters when the masks grew by this fraction")
    triplets_per_batch: int = param(2000, type=positive_int, help="triplets per batch")
    sample_every: int = param(20, type=positive_int, help="sample after this many new sequences")
    sample_every_s: float = param(5.0, help="or after this many seconds if any sequence came")
    settle_triplets: int = param(20000, help="triplets of the fresh batch on the settled graph (rws eval's "
                                             "number of triplets per training run; 0: none)")
    quiet_s: float = param(10.0, help="seconds without a new sequence after which the stream counts as quiet and "
                                      "the graph as settled")
    outage_give_up_s: float = param(600.0, help="while a tracker that was alive is gone (its process stopped or "
                                                "the link to it is down) the silence is an outage, not a quiet "
                                                "stream, and the graph does not settle; after this many seconds "
                                                "without it the stream counts as ended and settles")
    refresh_min_s: float = param(3.0, help="seconds between label refreshes")
    kmeans_n_init: int = param(10, type=positive_int, help="k-means restarts for labels (as offline)")
    snapshot_every_s: float = param(30.0, help="seconds between snapshots")
    seed: int = param(0, type=non_negative_int, help="seed of every k-means and walk (batch b uses seed + b)")


# what the saved state holds besides GraphParams, and is compared with the flags on a restart
SAVED_OPTIONS = ("refit_growth", "seed")


def _same_tracker(token: str, other: str) -> bool:
    """Whether two health tokens name one tracker: the same key, or host-pid instance names of one host."""
    def without_pid(key: str) -> str:
        return re.sub(r"-[0-9]+$", "", key)
    return token == other or without_pid(token) == without_pid(other)


def in_background(job: Callable[[], object]) -> Future:
    """``job()`` on a daemon thread: a stop does not wait for it (an unfinished label refresh is abandoned)."""
    future: Future = Future()

    def run() -> None:
        try:
            future.set_result(job())
        except BaseException as exc:   # whatever happens, the future completes: the next refresh waits on it
            future.set_exception(exc)

    threading.Thread(target=run, name="label refresh", daemon=True).start()
    return future


def compute_labels(inputs: LabelInputs, projection, k: int | None, args: argparse.Namespace,
                   timed) -> tuple[int, SequenceLabels]:
    """(K, labels in the labeller's ids) of ``inputs``; K estimated first when ``k`` is None. Off the worker
    thread: it reads only its arguments (``timed`` is the service's, which locks)."""
    if k is None:
        with timed("estimate categories"):
            k, _ = estimate_categories(inputs.features, inputs.mask_sequence, seed=args.seed)
    with timed("refresh labels"):
        embeddings = embed(projection, inputs.features) if projection is not None else inputs.features
        return int(k), partition_labels(embeddings, inputs.mask_sequence, inputs.n_sequences, int(k), args.seed,
                                        args.kmeans_n_init, args.labelling, inputs.mid_level, inputs.shape)


@dataclass
class RunningRefresh:
    """A label refresh in flight: its outcome, and what it started from that the worker needs afterwards."""

    future: Future          # of compute_labels
    n_sequences: int
    model_version: int      # of the projection it embeds with
    estimating: bool        # K is estimated in it
    settled: bool           # the stream was settled when it started (kept with the estimate)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="rws run grapher", description="Keep the sequence graph, sample random-walk "
                                "triplets for the trainer and publish category labels.")
    add_service_arguments(p)
    add_params(p, GrapherOptions)
    add_state_arguments(p)
    add_params(p.add_argument_group("graph"), GraphParams)
    return p


def saved_graph_differences(graph: IncrementalGraph, args: argparse.Namespace):
    """The parameters saved with ``graph`` that differ from the flags ``args``."""
    saved = {**asdict(graph.params), "refit_growth": graph.refit_growth, "seed": graph.seed}
    given = {**asdict(params_from_args(GraphParams, args)), **{k: getattr(args, k) for k in SAVED_OPTIONS}}
    return state_differences(saved, given, {**flags(GraphParams), **flags(GrapherOptions, only=SAVED_OPTIONS)})


class GrapherWiring:
    def __init__(self, service: Service, args: argparse.Namespace):
        self.service, self.args, self.keys = service, args, service.keys
        os.makedirs(args.state_dir, exist_ok=True)
        self.state_path = os.path.join(args.state_dir, "graph.npz")
        self.model_path = os.path.join(args.state_dir, "model.bin")
        # written after every batch: the snapshot alone would lose the batches sent since it, and a restart would
        # then reuse their ids and seeds
        self.batches_path = os.path.join(args.state_dir, "batches.json")
        journal_path = os.path.join(args.state_dir, "journal.bin")
        extra: dict = {}
        self.graph = None
        if os.path.exists(self.state_path) and not args.reset_state:
            graph, extra = IncrementalGraph.load(self.state_path)
            differences = saved_graph_differences(graph, args)
            if resolve_saved_state(differences, keep=args.keep_state, what=self.state_path) == KEEP:
                log.warning("--keep-state: resuming with the saved parameters, not the flags: %s",
                            "; ".join(str(d) for d in differences))
                args.refit_growth, args.seed = graph.refit_growth, graph.seed
            self.graph = graph
            log.info("resumed %d sequences (%d masks) from %s", self.graph.n_sequences, self.graph.n_masks,
                     self.state_path)
        elif resolve_saved_state([], reset=args.reset_state) == RESET:
            removed = [path for path in (self.state_path, journal_path, self.model_path, self.batches_path)
                       if os.path.exists(path)]
            for path in removed:
                os.remove(path)
            log.warning("--reset-state: discarded the saved state (%s)", ", ".join(removed) or "there was none")
        if self.graph is None:
            self.graph = IncrementalGraph(params_from_args(GraphParams, args), args.refit_growth, args.seed)
        self.gaps = SourceGaps(extra.get("gaps"))
        self.extractor: str | None = extra.get("extractor")
        self.batches = max(int(extra.get("batches", 0)), self._saved_batch_count())
        self.boot = f"{int(time.time())}-{os.getpid()}"   # batch ids stay unique across restarts
        self.model: ModelVersion | None = None
        self.projection = None
        self._load_model()
        self.new_since_sample = 0
        self.settled = bool(extra.get("settled", False))   # a fresh batch was drawn on the graph as it stands
        self.settled_on_model = 0      # the model version when the fresh batch was drawn
        self._estimate: tuple[int, int, bool] | None = None   # (K, sequences it saw, settled then) with --categories auto
        self.last_sample = self.last_refresh = self.last_snapshot = self.last_sequence = time.monotonic()
        self.trackers_alive: set[str] = set()
        self.trackers_lost: dict[str, float] = {}    # token key -> when it went away (monotonic)
        self.outages = 0
        self.dirty = False
        self.refreshing: RunningRefresh | None = None
        # the table of the last refresh and its encoded unfiltered replies by (camera or None, with masks):
        # the whole table encoded at the refresh, the others at their first get (a 100,000-sequence table
        # takes tens of ms to select and encode, every get after the first only its transfer)
        self.published: tuple[LabelTable, dict[tuple[str | None, bool], bytes]] | None = None
        if self.graph.labels is not None:
            self._publish_table(extra.get("refreshed_at", time.time()), extra.get("labels_model_version", 0),
                                int(extra.get("n_categories") or int(self.graph.labels.sequence_labels.max()) + 1))
        # labels older than the graph or the model (a refresh abandoned by the last stop) are refreshed again
        table = self.published[0] if self.published is not None else None
        self.labels_dirty = (self.graph.n_sequences > (len(table) if table else 0)
                             or (self.model.version if self.model else 0) > (table.model_version if table else 0))
        self.journal = Journal(journal_path)
        replayed = 0
        for record in self.journal.replay():
            try:
                replayed += self._accept(decode_sequence(record.payload), record.source, record.sn, None)
            except ValueError as exc:
                service.counters.reject("sequences", exc)
        if replayed:
            log.info("replayed %d sequences from the journal", replayed)
        service.subscribe("sequences", self.keys.sequences(), self.on_sequence, reliable=True,
                          history=SEQUENCES_CACHE)
        service.subscribe("model", self.keys.model, self.on_model, reliable=True, history=MODEL_CACHE)
        service.declare(service.session.declare_queryable(self.keys.labels_queryable, self.answer_labels))
        service.watch_liveliness(self.keys.health("tracker"), self.on_tracker_liveliness)
        service.every(0.25, self.tick)
        service.on_stop(self.snapshot)
        self._update_info()

    # ------------------------------------------------------------ inputs

    def on_sequence(self, received: Received) -> None:
        self._accept(decode_sequence(received.payload), received.source, received.sn, received.payload)

    def _accept(self, message: ClosedSequence, source: str, sn: int, payload: bytes | None) -> int:
        """Add a sequence (journaling it when ``payload`` is given); 1 if added, 0 if already known."""
        if source:
            self.gaps.observe(source, sn)
        sequence = message.sequence
        if sequence.sequence_id in self.graph:
            self.service.counters.drop("sequences", "sequence id already known")
            return 0
        if self.extractor is not None and message.extractor != self.extractor:
            raise ValueError(f"sequence {sequence.sequence_id!r} has {message.extractor!r} features; "
                             f"this graph holds {self.extractor!r} features")
        refits = self.graph.refits
        with self.service.timed("add to graph"):
            phi, mid_level, shape = split_columns(message.features, message.extractor)
            self.graph.add([(sequence.sequence_id, message.camera_id, sequence.video_id, phi, mid_level, shape)])
        if self.graph.refits > refits:
            self.service.info["last_refit_masks"] = self.graph.n_masks
        self.extractor = message.extractor
        if payload is not None:
            self.journal.append(JournalRecord("sequences", source, sn, payload))
        self.new_since_sample += 1
        self.last_sequence = time.monotonic()
        self.settled = False
        self.dirty = self.labels_dirty = True
        return 1

    def on_tracker_liveliness(self, token: str, alive: bool) -> None:
        """Tell an outage from a quiet stream: a tracker that goes away has not finished its stream."""
        if alive:
            self.trackers_alive.add(token)
            # the same tracker, or its restart (a new pid in the default instance name host-pid)
            back = [lost for lost in self.trackers_lost if _same_tracker(lost, token)]
            for lost in back:
                del self.trackers_lost[lost]
            if back:
                log.info("tracker %s is back; waiting --quiet-s for what its cache replays before settling", token)
                self.last_sequence = time.monotonic()
        elif token in self.trackers_alive:
            self.trackers_alive.discard(token)
            self.trackers_lost[token] = time.monotonic()
            self.outages += 1
            log.warning("tracker %s is gone (stopped, or the link to it is down): an outage, not a quiet stream; "
                        "the graph will not settle until it is back or %g s have passed", token,
                        self.args.outage_give_up_s)

    def in_outage(self, now: float) -> bool:
        """A tracker that was alive is gone, for less than --outage-give-up-s."""
        return any(now - since < self.args.outage_give_up_s for since in self.trackers_lost.values())

    def on_model(self, received: Received) -> None:
        model = decode_model(received.payload)
        current = self.model.version if self.model is not None else 0
        if model.version <= current:
            self.service.counters.drop("model", "not newer than the current version")
            return
        # The trainer makes one version per triplet batch this grapher sent, so a genuine version is the next one,
        # or (when versions were missed, e.g. while this grapher was down) one its batches account for. Any
        # further jump is forged: a version of 10^9 would make every real model look old, for good.
        if model.version > max(current + 1, self.batches):
            raise MessageError(f"model version {model.version} jumps past the next version {current + 1} and the "
                               f"{self.batches} triplet batches sent so far: rejected", OUT_OF_RANGE)
        if self.graph.dim is not None and model.in_dim != self.graph.dim:
            raise ValueError(f"model version {model.version} takes {model.in_dim}-d features, "
                             f"the graph holds {self.graph.dim}-d features")
        self.model, self.projection = model, load_projection(model)
        tmp = self.model_path + ".tmp"
        with open(tmp, "wb") as f:
            f.write(received.payload)
        os.replace(tmp, self.model_path)
        self.labels_dirty = True

    def _load_model(self) -> None:
        if not os.path.exists(self.model_path):
            return
        try:
            with open(self.model_path, "rb") as f:
                self.model = decode_model(f.read())
            self.projection = load_projection(self.model)
        except (OSError, ValueError) as exc:
            log.warning("ignoring the saved model %s: %s", self.model_path, exc)
            self.model = self.projection = None

    # ------------------------------------------------------------ periodic work

    def tick(self) -> None:
        now = time.monotonic()
        a = self.args
        if self.graph.n_sequences >= 2:
            if self.new_since_sample and (self.new_since_sample >= a.sample_every
                                          or now - self.last_sample >= a.sample_every_s):
                self.sample()
            elif (a.settle_triplets > 0 and not self.new_since_sample and not self.settled
                  and now - self.last_sequence >= a.quiet_s and not self.in_outage(now)):
                if self.graph.masks_since_fit:
                    # the stream went quiet: refit on every mask, so the settled graph has the offline W+
                    with self.service.timed("refit on quiet"):
                        self.graph.refit()
                self.sample(a.settle_triplets, fresh=True)
        if self.refreshing is not None and self.refreshing.future.done():
            self.install_refresh()
        if (self.refreshing is None and self.labels_dirty and now - self.last_refresh >= a.refresh_min_s
                and (self.categories() is not None or self.estimate_due())):
            self.refresh_labels()
        if self.dirty and now - self.last_snapshot >= a.snapshot_every_s:
            self.snapshot()
        self._update_info()

    def sample(self, n_triplets: int | None = None, fresh: bool = False) -> None:
        """Publish a batch (default ``--triplets-per-batch``); a fresh one is drawn with the base seed, as offline."""
        with self.service.timed("sample triplets"):
            try:
                self._sample(n_triplets or self.args.triplets_per_batch, fresh)
            except ValueError as exc:   # a graph too small to draw from yet: wait for more sequences
                log.info("no triplets from %d sequences yet: %s", self.graph.n_sequences, exc)
                self.new_since_sample = 0
                self.settled = self.settled or fresh
                self.last_sample = time.monotonic()

    def _sample(self, n_triplets: int, fresh: bool) -> None:
        seed = self.args.seed if fresh else self.args.seed + self.batches
        _, masks = self.graph.sample_triplets(n_triplets, seed)
        parts = [self.graph.mask_offsets(getattr(masks, k)) for k in ("anchor", "positive", "negative")]
        used = np.unique(np.concatenate([p[:, 0] for p in parts]))
        compact = np.full(self.graph.n_sequences, -1, dtype=np.int64)
        compact[used] = np.arange(len(used))
        for p in parts:
            p[:, 0] = compact[p[:, 0]]
        batch = TripletBatch(f"{self.boot}-{self.batches}", seed, self.graph.n_sequences,
                             [self.graph.sequence_ids[u] for u in used], *parts,
                             masks.confidence.astype(np.float32), fresh)
        self.service.publisher("triplets", self.keys.triplets, reliable=True, cache=TRIPLETS_CACHE).put(
            encode_triplets(batch))
        self.batches += 1
        self._save_batch_count()
        self.new_since_sample = 0
        self.settled = self.settled or fresh
        if fresh:   # the labels have settled once they come from a model newer than this one
            self.settled_on_model = self.model.version if self.model is not None else 0
        self.last_sample = time.monotonic()
        self.dirty = True

    def _save_batch_count(self) -> None:
        tmp = self.batches_path + ".tmp"
        with open(tmp, "w") as f:
            json.dump({"batches": self.batches}, f)
        os.replace(tmp, self.batches_path)

    def _saved_batch_count(self) -> int:
        try:
            with open(self.batches_path) as f:
                return int(json.load(f)["batches"])
        except FileNotFoundError:
            return 0
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.warning("ignoring the batch count in %s: %s", self.batches_path, exc)
            return 0

    def categories(self) -> int | None:
        """K for the next refresh if known now: the flag's number or the kept estimate (None while too few
        sequences for either, or while the estimate is due: the refresh then makes it, see estimate_due)."""
        n = self.graph.n_sequences
        if self.args.categories != "auto":
            return self.args.categories if n >= self.args.categories else None
        return None if self._estimate is None or self.estimate_due() else self._estimate[0]

    def estimate_due(self) -> bool:
        """With --categories auto, whether the next refresh estimates K first.

        The estimate (services.grapher.partition.estimate_categories, on Phi,
        exactly as rws eval --categories auto) costs seconds to a minute, so it
        is kept until the sequences grew by a fifth or the stream settled.
        """
        n = self.graph.n_sequences
        if self.args.categories != "auto" or n < MIN_SEQUENCES_TO_ESTIMATE:
            return False
        return self._estimate is None or n >= self._estimate[1] * 1.2 or (self.settled and self._estimate[2] is False)

    def refresh_labels(self) -> None:
        """Start a label refresh of the graph as it stands, off the worker thread (install_refresh ends it)."""
        inputs, k, projection, timed = self.graph.label_inputs(), self.categories(), self.projection, self.service.timed
        self.refreshing = RunningRefresh(
            in_background(lambda: compute_labels(inputs, projection, k, self.args, timed)),
            inputs.n_sequences, self.model.version if self.model is not None else 0, k is None, self.settled)
        self.labels_dirty = False   # until a sequence or a model comes during the refresh: the next one takes it

    def install_refresh(self) -> None:
        """Install and publish a finished refresh's labels, on the worker thread; a failed one is logged, counted
        and tried again after --refresh-min-s."""
        refresh, self.refreshing = self.refreshing, None
        self.last_refresh = time.monotonic()
        try:
            k, labels = refresh.future.result()
        except Exception as exc:
            log.exception("the label refresh of %d sequences failed", refresh.n_sequences)
            self.service.counters.reject("label_refresh", exc if isinstance(exc, ValueError)
                                         else f"{type(exc).__name__}: {exc}")
            self.labels_dirty = True
            return
        if refresh.estimating:
            self._estimate = (k, refresh.n_sequences, refresh.settled)
            log.info("estimated K = %d from %d sequences", k, refresh.n_sequences)
        with self.service.timed("install labels"):
            self.graph.install_labels(labels)
            self._publish_table(time.time(), refresh.model_version, k)
            table = self.published[0]
            sizes = np.bincount(table.labels, minlength=k)
            self.service.publisher("label_events", self.keys.label_events, reliable=True,
                                   cache=LABEL_EVENTS_CACHE).put(
                encode_labels_event(LabelsEvent(table.model_version, table.refreshed_at, len(table),
                                                table.n_categories, sizes.tolist())))
        self.dirty = True

    def _publish_table(self, refreshed_at: float, model_version: int, n_categories: int) -> None:
        labels = self.graph.labels
        n = len(labels.sequence_labels)
        counts = self.graph.mask_counts[:n].copy()
        table = LabelTable(model_version, float(refreshed_at), n_categories, self.graph.sequence_ids[:n],
                           self.graph.camera_ids[:n], self.graph.video_ids[:n], labels.sequence_labels.copy(),
                           counts, labels.mask_labels[:int(counts.sum())].copy(), n)
        # one assignment: a query on Zenoh's thread sees the old pair or the new one, never a mix
        self.published = (table, {(None, False): encode_labels(table.select(np.arange(n), with_masks=False))})

    def snapshot(self) -> None:
        with self.service.timed("snapshot"):
            self._snapshot()

    def _snapshot(self) -> None:
        # a finished refresh is installed first, so a stop does not lose it; one still running is abandoned (its
        # thread is a daemon) and made again after a restart, since the saved labels then lag the graph
        if self.refreshing is not None and self.refreshing.future.done():
            self.install_refresh()
        table = self.published[0] if self.published is not None else None
        self.graph.save(self.state_path, {
            "gaps": self.gaps.state(), "extractor": self.extractor, "batches": self.batches,
            "settled": self.settled,
            "refreshed_at": table.refreshed_at if table else None,
            "labels_model_version": table.model_version if table else 0,
            "n_categories": table.n_categories if table else None})
        self.journal.clear()
        self.dirty = False
        self.last_snapshot = time.monotonic()

    def _update_info(self) -> None:
        table = self.published[0] if self.published is not None else None
        self.service.info.update({
            "sequences": self.graph.n_sequences, "masks": self.graph.n_masks, "refits": self.graph.refits,
            "sequences_never_received": self.gaps.open_holes,
            "triplet_batches": self.batches, "settled": self.settled,
            "trackers_alive": len(self.trackers_alive), "outages": self.outages,
            "in_outage": self.in_outage(time.monotonic()),
            "settled_on_model": self.settled_on_model if self.settled else None,
            "model_version": self.model.version if self.model else 0,
            "labelled_sequences": len(table) if table else 0,
            "labels_model_version": table.model_version if table else None,
            "categories": table.n_categories if table else None,
            "categories_estimated": self.args.categories == "auto",
            "labels_refreshed_at": table.refreshed_at if table else None,
            "label_refresh_running": self.refreshing is not None})

    # ------------------------------------------------------------ queries (on Zenoh's thread)

    def answer_labels(self, query: zenoh.Query) -> None:
        published = self.published
        if published is None:
            query.reply_err(b"no labels yet: the grapher has not seen enough masks")
            return
        table, encoded = published
        try:
            filters, with_masks = parse_parameters({k: v for k, v in query.parameters})
        except ValueError as exc:
            query.reply_err(str(exc).encode())
            return

        def payload(camera: str | None) -> bytes:
            if filters:
                rows = select_rows(table, filters if camera is None else {**filters, "camera": {camera}})
                return encode_labels(table.select(rows, with_masks))
            if (camera, with_masks) not in encoded:   # two gets at once may both encode it: the same bytes
                rows = np.arange(len(table)) if camera is None else select_rows(table, {"camera": {camera}})
                encoded[(camera, with_masks)] = encode_labels(table.select(rows, with_masks))
            return encoded[(camera, with_masks)]

        key = query.key_expr
        if key.intersects(self.keys.labels()):
            query.reply(self.keys.labels(), payload(None))
            return
        for camera in sorted(set(table.camera_ids)):
            if key.intersects(self.keys.labels(camera)):
                query.reply(self.keys.labels(camera), payload(camera))


def main(argv: list[str] | None = None) -> int:
    return run_service("grapher", build_parser, GrapherWiring, argv, uses_torch=True)


if __name__ == "__main__":
    sys.exit(main())
