"""A grapher restarted or cut off from its tracker has no side effects: no reused batch seeds, no settling on an outage."""
import threading

import numpy as np
import zenoh

from common.types import ClosedSequence, Segment, Sequence
from common.wire import decode_triplets, encode_sequence
from rws.testing.live import wait_until

N_SEQUENCES, N_MASKS, DIM = 40, 8, 16


def sequences(first: int, count: int) -> list[bytes]:
    """Closed sequences of 4 well-separated feature blobs (one per category), N_MASKS masks each."""
    rng = np.random.default_rng(first)
    centres = np.random.default_rng(99).normal(scale=5.0, size=(4, DIM))
    out = []
    for i in range(first, first + count):
        video = f"video{i}"
        segments = [Segment(video, f, (2, 2, 6, 6), np.ones((4, 4), bool)) for f in range(N_MASKS)]
        features = (centres[i % 4] + rng.normal(size=(N_MASKS, DIM))).astype(np.float32)
        out.append(encode_sequence(ClosedSequence("cam0", Sequence(f"{video}/0", video, segments), features,
                                                  "hog-color")))
    return out


def grapher_flags(pipeline, *extra: str) -> list[str]:
    return ["--state-dir", pipeline.state_dir("grapher"), "--categories", "4", "--sample-every", "10",
            "--sample-every-s", "1", "--triplets-per-batch", "200", "--refresh-min-s", "1", *extra]


def grapher(pipeline) -> dict:
    """The grapher's own figures from its status reply ({} while it does not answer)."""
    return pipeline.status().get("grapher", {}).get("info", {})


def publish(pipeline, payloads: list[bytes], holds: int) -> None:
    """Put every payload until the grapher holds ``holds`` sequences. Plain puts right after a subscriber
    appeared were at times not delivered (seen in 4 of 5 runs here; the pipeline's own publishers are
    advanced ones with caches that late subscribers query, so they do not depend on this), so they are put
    again; the grapher drops a sequence it already has."""
    publisher = pipeline.session.declare_publisher(pipeline.keys.sequences("cam0"),
                                                   congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: publisher.matching_status.matching, 60, "the grapher's subscription to sequences")

    def held() -> bool:
        for payload in payloads:
            publisher.put(payload)
        try:
            wait_until(lambda: grapher(pipeline).get("sequences", 0) >= holds, 10, "the sequences in the graph")
            return True
        except AssertionError:
            return False
    wait_until(held, 120, f"{holds} sequences in the graph", every=0.1)
    publisher.undeclare()


def test_a_grapher_killed_and_restarted_never_reuses_a_batch_id_or_seed(pipeline):
    batches, lock = [], threading.Lock()

    def keep(sample):
        with lock:
            batches.append(decode_triplets(sample.payload.to_bytes()))
    subscriber = pipeline.session.declare_subscriber(pipeline.keys.triplets, keep)
    flags = grapher_flags(pipeline, "--snapshot-every-s", "3600", "--settle-triplets", "0")  # no snapshot before the kill
    pipeline.start("grapher", *flags)
    pipeline.wait_alive("grapher")
    # two halves, each a batch: sequences that all arrive within one tick make only one
    half = N_SEQUENCES // 2
    for first, batches_then in ((0, 1), (half, 2)):
        publish(pipeline, sequences(first, half), holds=first + half)
        wait_until(lambda: grapher(pipeline).get("triplet_batches", 0) >= batches_then, 120,
                   f"{batches_then} triplet batches before the kill")
    before = grapher(pipeline)["triplet_batches"]
    pipeline.kill("grapher")

    pipeline.start("grapher", *flags)
    pipeline.wait_alive("grapher")
    def answered() -> dict | None:   # the status reply can lag the liveliness token under load ({} until then)
        info = grapher(pipeline)
        return info if "triplet_batches" in info else None
    assert wait_until(answered, 60, "the restarted grapher's status")["triplet_batches"] >= before   # survived the SIGKILL
    publish(pipeline, sequences(N_SEQUENCES, 20), holds=N_SEQUENCES + 20)
    wait_until(lambda: grapher(pipeline).get("triplet_batches", 0) > before, 120,
               "a batch after the restart")
    wait_until(lambda: len(batches) > before, 30, "the batch after the restart on the triplets key")
    subscriber.undeclare()
    with lock:
        seeds = [b.seed for b in batches]
        numbers = [b.batch_id.rsplit("-", 1)[1] for b in batches]
    assert len(set(seeds)) == len(seeds), f"a batch seed was reused after the restart: {seeds}"
    assert len(set(numbers)) == len(numbers), f"a batch number was reused after the restart: {numbers}"


def test_a_lost_tracker_is_an_outage_not_a_quiet_stream(pipeline):
    token = pipeline.session.liveliness().declare_token(pipeline.keys.health("tracker", "robot1"))
    pipeline.start("grapher", *grapher_flags(pipeline, "--quiet-s", "2", "--settle-triplets", "500"))
    pipeline.wait_alive("grapher")
    wait_until(lambda: grapher(pipeline).get("trackers_alive") == 1, 30, "the grapher to see the tracker")
    publish(pipeline, sequences(0, N_SEQUENCES), holds=N_SEQUENCES)
    token.undeclare()     # the tracker's token goes away, as when the link to the robot drops
    wait_until(lambda: grapher(pipeline).get("in_outage"), 30, "the grapher to notice the outage")
    # three quiet periods pass without a sequence: a quiet stream would have settled by now
    wait_until(lambda: grapher(pipeline)["triplet_batches"] >= 1, 30, "the batches of the stream")
    threading.Event().wait(6.0)
    status = grapher(pipeline)
    assert not status["settled"] and status["outages"] == 1

    token = pipeline.session.liveliness().declare_token(pipeline.keys.health("tracker", "robot1"))
    wait_until(lambda: grapher(pipeline).get("settled"), 60, "settling once the tracker is back and quiet")
    status = grapher(pipeline)
    assert not status["in_outage"] and status["trackers_alive"] == 1
    token.undeclare()


def test_a_restarted_tracker_on_the_same_host_is_the_same_tracker():
    from services.grapher.service import _same_tracker
    assert _same_tracker("rws/@health/tracker/robot1-1234", "rws/@health/tracker/robot1-987")
    assert _same_tracker("rws/@health/tracker/arm", "rws/@health/tracker/arm")
    assert not _same_tracker("rws/@health/tracker/robot1-1234", "rws/@health/tracker/robot2-1234")
