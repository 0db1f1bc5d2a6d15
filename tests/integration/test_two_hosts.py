"""Robot and workstation as two hosts (network namespaces joined by a veth pair, each process with its own
/dev/shm), the secured profile as `rws certs init` writes it, robot-local routing: the robot's stages meet at
the robot's own router on loopback, which links to the workstation's router over mutual TLS.

Run alone with ``pytest -m netns``. Skipped, with the reason, only where namespaces cannot be made (not root,
no ``ip`` or ``unshare``). Every wait is on a condition with a generous deadline; no assertion is on a duration.
"""
from __future__ import annotations

import dataclasses
import time

import pytest

from common.messages import encode_frame
from common.recording import RecordingWriter, iter_recording, read_info
from rws.testing.live import wait_until
from rws.testing.netns import TwoHostPipeline, read_ids, read_sizes, unavailable

REASON = unavailable()
pytestmark = [pytest.mark.netns, pytest.mark.skipif(REASON is not None, reason=f"two-host harness: {REASON}")]

TIMEOUT_S = 180.0
RATE = "8"          # frames per second: 120 frames stream for 15 s, long enough to take the link down mid-stream
LINK_DOWN_S = 10.0


def recordings(folder) -> tuple[str, str]:
    """Two 120-frame tabletop recordings (3 videos of 40 frames, 320x240), the second with other video ids."""
    from services.recorder.synth import generate, preset_config
    first = str(folder / "tabletop.mcap")
    generate(preset_config("tabletop", seed=0, n_scenes=3, sensor="ideal"), first)
    second = str(folder / "tabletop-b.mcap")
    with RecordingWriter(second, read_info(first)) as writer:
        for frame, truth in iter_recording(first):
            video = f"b{frame.video_id}"
            writer.write(dataclasses.replace(frame, video_id=video),
                         dataclasses.replace(truth, video_id=video) if truth is not None else None)
    return first, second


@pytest.fixture(scope="module")
def two_hosts(tmp_path_factory):
    folder = tmp_path_factory.mktemp("two-hosts")
    p = TwoHostPipeline(str(folder))
    try:
        p.recordings = recordings(folder)
        p.watch = str(folder / "robot-sequences.txt")
        p.watch_robot_sequences(p.watch)
        p.start("segmenter")
        p.start("featurizer", "--extractor", "hog-color")
        p.start("tracker")
        p.start("grapher", "--state-dir", str(folder / "grapher"), "--categories", "3", "--quiet-s", "3")
        p.start("trainer", "--state-dir", str(folder / "trainer"), "--epochs", "2", "--epochs-per-batch", "2")
        p.wait_alive("segmenter", "featurizer", "tracker", "grapher", "trainer")
        wait_until(lambda: p.robot_watch_ready(p.watch), TIMEOUT_S, "the robot-side sequence watch")
        yield p
    finally:
        p.close()


def grapher_holds(p: TwoHostPipeline, n: int) -> bool:
    info = p.status().get("grapher", {}).get("info", {})
    return info.get("sequences", -1) >= n


def stream(p: TwoHostPipeline, recording: str) -> None:
    p.start("recorder", "--recording", recording, "--rate", RATE, "--camera", "robot1")


def streamed(p: TwoHostPipeline, videos: int) -> bool:
    """The recorder is done and the robot's tracker has every video's end (robot-side status)."""
    ended = "recorder" in [n for n, _ in p.hosts.exited()]
    tracker = p.robot_status(p.watch).get("tracker", {})
    return ended and tracker.get("received", {}).get("video_end", 0) >= videos


def test_only_closed_sequences_cross_the_link(two_hosts):
    p = two_hosts
    recording = p.recordings[0]
    frame_bytes = sum(len(encode_frame(f)) for f, _ in iter_recording(recording))
    before, started = p.hosts.link_bytes(), time.monotonic()
    stream(p, recording)
    wait_until(lambda: streamed(p, 3), TIMEOUT_S, "the recording to stream through the robot")
    ids = read_ids(p.watch)
    assert ids, "the robot's tracker closed no sequence"
    wait_until(lambda: grapher_holds(p, len(ids)), TIMEOUT_S, f"the grapher to hold the {len(ids)} sequences")
    crossed, minutes = p.hosts.link_bytes() - before, (time.monotonic() - started) / 60
    sequence_bytes = sum(read_sizes(p.watch))
    print(f"\nlink: {crossed / 1e6:.2f} MB in {minutes * 60:.0f} s ({crossed / 1e6 / minutes:.1f} MB per minute of "
          f"stream); frames {frame_bytes / 1e6:.2f} MB, closed sequences {sequence_bytes / 1e6:.2f} MB "
          f"({len(ids)})")
    # frames, segments and features stay on the robot: what crosses is the closed sequences and a little more
    # (status, liveliness, heartbeats, TLS); the frames alone are more, and they would cross twice without it
    assert crossed < 1.2 * sequence_bytes + 2_000_000, (crossed, sequence_bytes)
    assert crossed < 0.8 * frame_bytes, (crossed, frame_bytes)


def test_the_robot_keeps_closing_sequences_with_the_link_down_and_none_is_lost(two_hosts):
    p = two_hosts
    held_before = len(read_ids(p.watch))
    wait_until(lambda: grapher_holds(p, held_before), TIMEOUT_S, "the grapher to hold the earlier sequences")
    stream(p, p.recordings[1])
    wait_until(lambda: len(read_ids(p.watch)) > held_before, TIMEOUT_S, "a first sequence of the second stream")
    closed_before = p.robot_status(p.watch)["tracker"]["info"]["sequences_closed"]
    p.hosts.link_down()
    down_at = time.monotonic()
    try:
        wait_until(lambda: p.robot_status(p.watch).get("tracker", {}).get("info", {}).get("sequences_closed", 0)
                   > closed_before, TIMEOUT_S, "the robot's tracker to close a sequence while the link is down")
        closed_while_down = p.robot_status(p.watch)["tracker"]["info"]["sequences_closed"] - closed_before
        time.sleep(max(0.0, LINK_DOWN_S - (time.monotonic() - down_at)))
    finally:
        p.hosts.link_up()
    wait_until(lambda: streamed(p, 6), TIMEOUT_S, "the second recording to stream through the robot")
    ids = read_ids(p.watch)
    assert len(set(ids)) == len(ids)
    wait_until(lambda: grapher_holds(p, len(ids)), TIMEOUT_S,
               f"the grapher to hold all {len(ids)} sequences the robot closed")
    info = p.status()["grapher"]["info"]
    assert info["sequences"] == len(ids) and info["sequences_never_received"] == 0, info
    assert closed_while_down > 0


def test_the_workstation_access_control_applies_to_what_comes_over_the_robot_link(two_hosts):
    """A process on the robot, behind the robot's router (which has no access control of its own), publishes a
    model, a triplet batch and a sequence as another robot's camera: none reaches a subscriber on the
    workstation; its marker on its own camera's tracks, sent behind them, does."""
    p, keys = two_hosts, two_hosts.keys
    got: dict[str, list[bytes]] = {"model": [], "triplets": [], "other camera": [], "marker": []}
    subscribers = [p.session.declare_subscriber(key, lambda s, k=k: got[k].append(s.payload.to_bytes()))
                   for k, key in (("model", keys.model), ("triplets", keys.triplets),
                                  ("other camera", keys.sequences("robot2")), ("marker", keys.tracks("robot1")))]
    try:
        p.forge_on_robot()
        wait_until(lambda: b"marker" in got["marker"], TIMEOUT_S, "the robot's marker on its own camera's tracks")
        p.hosts.stop("robot-forge")
        forged = {k: sum(1 for m in v if m.startswith(b"forged")) for k, v in got.items() if k != "marker"}
        assert forged == {"model": 0, "triplets": 0, "other camera": 0}, forged
    finally:
        for subscriber in subscribers:
            subscriber.undeclare()
