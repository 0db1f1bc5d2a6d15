"""The grapher's label refresh off its worker thread, driven step by step: a stand-in labeller blocks until the
test lets it go, so sequences can be added while a refresh is in flight (no Zenoh: a stand-in service)."""
import contextlib
import threading
from collections import defaultdict
from concurrent.futures import wait
from types import SimpleNamespace

import numpy as np
import pytest

from common.keys import Keys
from common.streams import StreamCounters
from common.types import ClosedSequence, Segment, Sequence
from common.wire import decode_labels_event, encode_sequence
from common.runtime import Received
from services.grapher import service as grapher_service
from services.grapher.builder import GraphParams
from services.grapher.incremental import IncrementalGraph, partition_labels
from services.grapher.service import GrapherWiring, build_parser

K = 3
FLAGS = ["--categories", str(K), "--refresh-min-s", "0", "--sample-every", "3", "--sample-every-s", "1e9",
         "--settle-triplets", "0", "--snapshot-every-s", "1e9", "--kmeans-n-init", "2",
         "--global-clusters", "12", "--viewpoints", "3", "--triplets-per-batch", "50"]


class StandInService:
    """What GrapherWiring uses of common.runtime.Service, recording what it publishes."""

    def __init__(self):
        self.keys, self.counters, self.info = Keys("test"), StreamCounters(), {}
        self.session = SimpleNamespace(declare_queryable=lambda *args, **kwargs: None)
        self.sent: dict[str, list[bytes]] = defaultdict(list)
        self.stop_hooks = []

    def subscribe(self, *args, **kwargs):
        pass

    def declare(self, entity):
        pass

    def watch_liveliness(self, *args):
        pass

    def every(self, period_s, job):
        pass

    def on_stop(self, hook):
        self.stop_hooks.append(hook)

    @contextlib.contextmanager
    def timed(self, job):
        yield

    def publisher(self, stream, key, **kwargs):
        return SimpleNamespace(put=lambda payload: self.sent[stream].append(payload))


def sequences(n, first=0, d=8, seed=0):
    rng = np.random.default_rng([seed, first])
    out = []
    for i in range(first, first + n):
        masks = int(rng.integers(2, 8))
        out.append((f"v{i // 4}/{i % 4}", "cam0", f"v{i // 4}",
                    (rng.normal(size=(masks, d)) + 4 * (i % K)).astype(np.float32)))
    return out


def feed(wiring, items):
    for sn, (sequence_id, camera, video, features) in enumerate(items, start=wiring.graph.n_sequences):
        segments = [Segment(video, f, (0, 0, 2, 2), np.ones((2, 2), bool)) for f in range(len(features))]
        payload = encode_sequence(ClosedSequence(camera, Sequence(sequence_id, video, segments), features, "test"))
        wiring.on_sequence(Received("test/sequences/cam0", payload, None, "tracker", sn, 0))


class Gate:
    """A labeller that waits to be let go, and counts its calls; ``fail`` makes the next call raise."""

    def __init__(self):
        self.entered, self.go, self.calls, self.fail = threading.Event(), threading.Event(), [], False

    def __call__(self, embeddings, mask_sequence, n_sequences, *args):
        if threading.current_thread() is threading.main_thread():   # waiting here would block the test for good
            raise AssertionError("the label refresh runs on the worker thread")
        self.calls.append(n_sequences)
        self.entered.set()
        self.go.wait()
        if self.fail:
            self.fail = False
            raise RuntimeError("the labeller broke")
        return partition_labels(embeddings, mask_sequence, n_sequences, *args)


@pytest.fixture
def gate(monkeypatch):
    gate = Gate()
    monkeypatch.setattr(grapher_service, "partition_labels", gate)
    yield gate
    gate.go.set()   # never leave a refresh thread waiting


def wiring_at(tmp_path, service=None):
    return GrapherWiring(service or StandInService(), build_parser().parse_args(["--state-dir", str(tmp_path),
                                                                                 *FLAGS]))


def finish(wiring):
    """Wait (without a time limit that could fail a slow machine) for the refresh in flight to end."""
    wait([wiring.refreshing.future])


def synchronous(items, refreshes):
    """The labels IncrementalGraph.relabel gives after refreshing at each of ``refreshes`` sequences."""
    graph = IncrementalGraph(GraphParams(n_global_clusters=12, n_viewpoints=3), seed=0)
    for start, stop in zip([0, *refreshes], refreshes):
        graph.add(items[start:stop])
        labels = graph.relabel(graph.features, K, seed=0, n_init=2)
    return labels


def test_sequences_keep_coming_while_a_refresh_runs_and_the_next_one_takes_them(tmp_path, gate):
    items = sequences(20)
    service = StandInService()
    wiring = wiring_at(tmp_path, service)
    feed(wiring, items[:12])
    wiring.tick()
    assert gate.entered.wait(60) and wiring.refreshing is not None
    assert service.info["label_refresh_running"] is True
    feed(wiring, items[12:18])     # accepted, journaled and counted while the refresh is blocked
    batches = len(service.sent["triplets"])
    wiring.tick()
    assert wiring.graph.n_sequences == 18 and service.info["sequences"] == 18
    assert len(service.sent["triplets"]) > batches   # the worker samples meanwhile
    assert gate.calls == [12] and wiring.published is None   # one refresh in flight, nothing installed yet
    gate.go.set()
    finish(wiring)
    wiring.tick()                  # installs the 12-sequence table
    table = wiring.published[0]
    assert len(table) == 12 and table.sequence_ids == [s for s, *_ in items[:12]]
    event = decode_labels_event(service.sent["label_events"][0])
    assert event.n_sequences == 12
    expected = synchronous(items, [12])
    assert np.array_equal(table.labels, expected.sequence_labels)
    assert np.array_equal(table.mask_labels, expected.mask_labels)
    assert wiring.labels_dirty
    wiring.tick()                  # the next refresh
    finish(wiring)
    assert gate.calls == [12, 18]  # the sequences that came during the first refresh are in the second
    wiring.tick()
    table = wiring.published[0]
    assert len(table) == 18 and not wiring.labels_dirty
    expected = synchronous(items, [12, 18])   # renamed against the first refresh, as relabel() does
    assert np.array_equal(table.labels, expected.sequence_labels)
    assert np.array_equal(table.mask_labels, expected.mask_labels)
    assert service.info["labelled_sequences"] == 18 and service.info["label_refresh_running"] is False


def test_a_failed_refresh_is_counted_and_tried_again(tmp_path, gate):
    gate.go.set()
    service = StandInService()
    wiring = wiring_at(tmp_path, service)
    feed(wiring, sequences(12))
    gate.fail = True
    wiring.tick()
    finish(wiring)
    wiring.tick()                  # the failure is collected; the worker goes on
    assert service.counters.rejected_total("label_refresh") == 1
    assert "RuntimeError: the labeller broke" in service.counters.recent_rejects[-1]
    assert wiring.published is None and wiring.labels_dirty and wiring.refreshing is None
    wiring.tick()                  # tried again (after --refresh-min-s, 0 here)
    finish(wiring)
    wiring.tick()
    assert len(wiring.published[0]) == 12 and gate.calls == [12, 12]
    assert service.counters.rejected_total("label_refresh") == 1


def test_a_stop_keeps_a_finished_refresh_and_abandons_a_running_one(tmp_path, gate):
    gate.go.set()
    service = StandInService()
    wiring = wiring_at(tmp_path, service)
    items = sequences(16)
    feed(wiring, items[:12])
    wiring.tick()
    finish(wiring)                 # finished, not yet installed by a tick
    for hook in service.stop_hooks:
        hook()
    assert len(wiring.published[0]) == 12
    again = wiring_at(tmp_path)
    assert len(again.published[0]) == 12 and not again.labels_dirty

    gate.go.clear()
    feed(again, items[12:])
    again.tick()
    assert gate.entered.wait(60)
    again.snapshot()               # a stop while the refresh runs: saved with the 12-sequence labels
    assert len(again.published[0]) == 12
    resumed = wiring_at(tmp_path)
    assert resumed.graph.n_sequences == 16 and len(resumed.published[0]) == 12
    assert resumed.labels_dirty    # the abandoned refresh is made again
    gate.go.set()


def test_the_inputs_of_a_refresh_do_not_change_while_the_graph_grows():
    graph = IncrementalGraph(GraphParams(n_global_clusters=12, n_viewpoints=3), refit_growth=0.25, seed=0)
    items = sequences(80)
    graph.add(items[:10])
    inputs = graph.label_inputs()
    features, mask_sequence = inputs.features.copy(), inputs.mask_sequence.copy()
    for item in items[10:]:        # the growable arrays double several times, and the clusters are refitted
        graph.add([item])
    assert graph.refits > 1 and graph.n_masks > 4 * len(features)
    assert np.array_equal(inputs.features, features) and np.array_equal(inputs.mask_sequence, mask_sequence)
    assert inputs.n_sequences == 10


def test_k_is_estimated_in_the_refresh_as_before(tmp_path, gate, monkeypatch):
    gate.go.set()
    seen = []

    def estimate(features, mask_sequence, seed):
        seen.append((len(features), seed))
        return 4, None
    monkeypatch.setattr(grapher_service, "estimate_categories", estimate)
    wiring = GrapherWiring(StandInService(), build_parser().parse_args(
        ["--state-dir", str(tmp_path), *FLAGS, "--categories", "auto"]))
    items = sequences(30)
    feed(wiring, items[:20])
    wiring.tick()
    assert wiring.refreshing.estimating
    finish(wiring)
    wiring.tick()
    assert wiring._estimate == (4, 20, False) and wiring.published[0].n_categories == 4
    assert seen == [(wiring.graph.mask_counts[:20].sum(), 0)]
    feed(wiring, items[20:23])     # fewer than a fifth more: the estimate is kept
    wiring.tick()
    assert not wiring.refreshing.estimating
    finish(wiring)
    wiring.tick()
    feed(wiring, items[23:])       # a fifth more: estimated again
    wiring.tick()
    assert wiring.refreshing.estimating
    finish(wiring)
    wiring.tick()
    assert wiring._estimate == (4, 30, False) and len(seen) == 2


def test_the_grapher_keeps_the_cnns_mid_level_columns_apart_from_phi(tmp_path):
    """Sequences of the CNN extractor carry Phi then the mid-level columns (common.descriptors): the graph is built
    on Phi, the columns are kept for the partition, and a width that fits no layout is refused by name."""
    rng = np.random.default_rng(7)
    wiring = wiring_at(tmp_path)
    mids = []
    for sn in range(3):
        phi = (rng.normal(size=(4, 1280)) + 4 * sn).astype(np.float32)
        mid = rng.normal(size=(4, 112)).astype(np.float32)
        mids.append(mid)
        segments = [Segment("v0", f, (0, 0, 2, 2), np.ones((2, 2), bool)) for f in range(4)]
        message = ClosedSequence("cam0", Sequence(f"v0/{sn}", "v0", segments), np.concatenate([phi, mid], axis=1),
                                 "efficientnet-lite0")
        wiring.on_sequence(Received("test/sequences/cam0", encode_sequence(message), None, "tracker", sn, 0))
    assert wiring.graph.dim == 1280 and wiring.graph.n_sequences == 3
    np.testing.assert_array_equal(wiring.graph.label_inputs().mid_level, np.concatenate(mids))
    segments = [Segment("v1", 0, (0, 0, 2, 2), np.ones((2, 2), bool))]
    odd = ClosedSequence("cam0", Sequence("v1/0", "v1", segments), np.zeros((1, 1300), np.float32),
                         "efficientnet-lite0")
    with pytest.raises(ValueError, match="not 1300"):
        wiring.on_sequence(Received("test/sequences/cam0", encode_sequence(odd), None, "tracker", 3, 0))
    assert wiring.graph.n_sequences == 3
