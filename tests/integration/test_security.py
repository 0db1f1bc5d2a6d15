"""The secured profile, for real: a router process on TLS with mutual authentication and access control on a
free loopback port, sessions and a grapher process each with its own identity from `rws certs init`.

Each attack is tried several times and every attempt counted; what must not arrive is checked after a marker
that travels the same link behind the attempts has arrived (Zenoh keeps a link's messages in order), so no
assertion rests on a delay.
"""
from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zenoh
import zenoh.ext

from common.wire import MODEL_TENSORS, ModelVersion, decode_labels, encode_labels, encode_model, LabelTable
from common.zenoh_session import open_client
from rws import certs
from rws.testing.live import Pipeline, wait_until

ATTEMPTS = 5
TIMEOUT_S = 120.0


@pytest.fixture
def secured(tmp_path):
    p = Pipeline(str(tmp_path), secure=True)
    yield p
    p.close()


def session_as(p: Pipeline, service: str) -> zenoh.Session:
    """A session with the identity ``service`` runs as (a robot stage: the robot's)."""
    return open_client(p.endpoint, p.namespace, TIMEOUT_S, p.config(service))[0]


def model(version: int, dim: int = 8) -> bytes:
    shapes = {"first.weight": (4, dim), "first.bias": (4,), "second.weight": (2, 4), "second.bias": (2,),
              "mean": (dim,), "scale": ()}
    state = {k: np.full(shapes[k], 0.5 if k == "scale" else 0.1, dtype=np.float32) for k in MODEL_TENSORS}
    return encode_model(ModelVersion(version, dim, 4, 2, state, version, 0, 0.0, time.time()))


def labels_reply(query: zenoh.Query, marker: int) -> None:
    table = LabelTable(marker, time.time(), 1, [], [], [], np.zeros(0, np.int64), np.zeros(0, np.int64), None, 0)
    query.reply(query.key_expr, encode_labels(table))


def collect(session: zenoh.Session, key: str) -> list[bytes]:
    received: list[bytes] = []
    session.declare_subscriber(key, lambda sample: received.append(sample.payload.to_bytes()))
    return received


def outsider_config(p: Pipeline, tmp_path, how: str) -> zenoh.Config:
    """A session config for someone who is not part of the deployment."""
    config = zenoh.Config.from_file(p.config("client"))
    if how == "plain tcp":
        config = zenoh.Config()
        config.insert_json5("mode", '"client"')
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("connect/endpoints", json.dumps([p.endpoint.replace("tls/", "tcp/")]))
    elif how == "tls without a certificate":
        config.insert_json5("transport/link/tls/connect_certificate", "null")
        config.insert_json5("transport/link/tls/connect_private_key", "null")
    else:   # a certificate of its own CA, with a name the deployment uses
        other = certs.local_deployment(str(tmp_path / "other"), p.namespace)
        config = zenoh.Config.from_file(other.config("client"))
    if how != "plain tcp":
        config.insert_json5("connect/endpoints", json.dumps([p.endpoint]))
    config.insert_json5("connect/timeout_ms", "5000")
    return config


def test_without_a_certificate_of_the_deployment_nothing_connects(secured, tmp_path):
    robot = session_as(secured, "tracker")
    publisher = zenoh.ext.declare_advanced_publisher(
        robot, secured.keys.sequences(secured.deployment.robot), cache=zenoh.ext.CacheConfig(8),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0),
        publisher_detection=True)
    publisher.put(b"a closed sequence")      # something a connected reader could take from the cache
    connected = []
    for how in ("plain tcp", "tls without a certificate", "a certificate from another CA"):
        for _ in range(2):
            try:
                zenoh.open(outsider_config(secured, tmp_path, how)).close()
                connected.append(how)
            except zenoh.ZError:
                pass
    assert connected == [], f"outsiders connected: {connected} (of 6 attempts)"
    robot.close()


def test_an_authenticated_robot_cannot_publish_a_model_or_triplets_nor_answer_label_gets(secured):
    ns, camera = secured.keys, secured.deployment.robot
    robot, grapher, trainer = session_as(secured, "tracker"), session_as(secured, "grapher"), session_as(secured, "trainer")
    models, triplets = collect(grapher, ns.model), collect(trainer, ns.triplets)
    other_camera, own_camera = collect(grapher, ns.sequences("robot2")), collect(grapher, ns.sequences(camera))
    # the subscriptions are in place once the legitimate publishers' samples get through
    wait_until(lambda: trainer.put(ns.model, b"genuine") or models, TIMEOUT_S, "the trainer's model to arrive")
    wait_until(lambda: grapher.put(ns.triplets, b"genuine") or triplets, TIMEOUT_S, "the grapher's triplets")
    grapher.declare_queryable(ns.labels_queryable, lambda q: labels_reply(q, 1))
    robot.declare_queryable(ns.labels_queryable, lambda q: labels_reply(q, 666))   # a fake grapher
    for n in range(ATTEMPTS):
        robot.put(ns.model, model(10 ** 9 + n))
        robot.put(ns.triplets, b"forged triplets")
        robot.put(ns.sequences("robot2"), b"a sequence as another robot's camera")
    robot.put(ns.sequences(camera), b"marker")     # its own camera's key: allowed, and behind the attempts
    wait_until(lambda: own_camera, TIMEOUT_S, "the robot's own sequence (the marker)")
    # the forged payloads themselves are counted: a genuine put of the loops above may still land after them
    forged_models = [m for m in models if m != b"genuine"]
    forged_triplets = [t for t in triplets if t == b"forged triplets"]
    assert (len(forged_models), len(forged_triplets), len(other_camera)) == (0, 0, 0), \
        f"accepted of {ATTEMPTS} each: models, triplets, other camera"

    client = session_as(secured, "client")
    answers = [decode_labels(r.ok.payload.to_bytes()).model_version
               for _ in range(ATTEMPTS) for r in client.get(ns.labels(), timeout=10.0) if r.ok is not None]
    assert answers == [1] * ATTEMPTS, f"label answers (666 = the robot's fake queryable): {answers}"
    for s in (client, robot, grapher, trainer):
        s.close()


def test_an_authenticated_client_can_get_labels_and_status_but_not_publish(secured):
    ns = secured.keys
    client, grapher = session_as(secured, "client"), session_as(secured, "grapher")
    models, sequences = collect(grapher, ns.model), collect(grapher, ns.sequences())
    queryable = grapher.declare_queryable(ns.labels_queryable, lambda q: labels_reply(q, 1))
    wait_until(lambda: any(r.ok for r in client.get(ns.labels(), timeout=5.0)), TIMEOUT_S, "a label answer")
    for n in range(ATTEMPTS):
        client.put(ns.model, model(10 ** 9 + n))
        client.put(ns.sequences("robot1"), b"a forged sequence")
    # a get on the same link, answered by the session that subscribes: behind every put above
    assert [decode_labels(r.ok.payload.to_bytes()).model_version for r in client.get(ns.labels(), timeout=10.0)
            if r.ok is not None] == [1]
    assert (len(models), len(sequences)) == (0, 0), f"accepted of {ATTEMPTS} each: models, sequences"
    # rws status works for the client: the router's own health token and status reply reach it
    # (asked until they come: on a loaded machine the router declares them a while after its port opens)
    def router_alive() -> bool:
        alive = [str(r.ok.key_expr) for r in client.liveliness().get(ns.health(), timeout=5.0) if r.ok is not None]
        return any("/@health/router/" in key for key in alive)
    wait_until(router_alive, TIMEOUT_S, "the router's health token, as the client sees it")
    wait_until(lambda: any(r.ok for r in client.get(ns.status("router"), timeout=5.0)), TIMEOUT_S,
               "the router's status reply, as the client sees it")
    queryable.undeclare()
    for s in (client, grapher):
        s.close()


def test_a_late_joining_advanced_subscriber_still_gets_the_history(secured):
    """The @adv rules at work: zenoh.ext's liveliness tokens and cache queries pass the access control."""
    ns, camera = secured.keys, secured.deployment.robot
    robot, grapher = session_as(secured, "tracker"), session_as(secured, "grapher")
    publisher = zenoh.ext.declare_advanced_publisher(
        robot, ns.sequences(camera), cache=zenoh.ext.CacheConfig(8),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0),
        publisher_detection=True)
    for n in range(8):
        publisher.put(f"sequence {n}".encode())
    received: list[bytes] = []
    subscriber = zenoh.ext.declare_advanced_subscriber(   # as the grapher declares it (common.runtime)
        grapher, ns.sequences(), lambda sample: received.append(sample.payload.to_bytes()),
        history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=8),
        recovery=zenoh.ext.RecoveryConfig(periodic_queries=None, heartbeat=True), subscriber_detection=True)
    wait_until(lambda: len(received) >= 8, TIMEOUT_S, "the 8 cached samples")
    publisher.put(b"after")
    wait_until(lambda: received[-1] == b"after", TIMEOUT_S, "a live sample after the history")
    assert received == [f"sequence {n}".encode() for n in range(8)] + [b"after"]
    subscriber.undeclare()
    for s in (robot, grapher):
        s.close()


def test_the_grapher_takes_the_next_model_version_and_rejects_a_jump(secured):
    secured.start("grapher", "--state-dir", secured.state_dir("grapher"), "--categories", "2")
    secured.wait_alive("grapher")
    trainer = session_as(secured, "trainer")
    publisher = zenoh.ext.declare_advanced_publisher(   # as the trainer publishes (services/trainer/service.py)
        trainer, secured.keys.model, cache=zenoh.ext.CacheConfig(4),
        sample_miss_detection=zenoh.ext.MissDetectionConfig(heartbeat=None, sporadic_heartbeat=1.0),
        publisher_detection=True)
    grapher = lambda: secured.status()["grapher"]   # noqa: E731
    for version in (1, 10 ** 9, 2):
        publisher.put(model(version))
    wait_until(lambda: grapher()["info"]["model_version"] == 2, TIMEOUT_S, "the grapher to take version 2")
    status = grapher()
    assert status["rejected"].get("model") == {"out of range": 1}, status["rejected"]
    assert status["received"]["model"] == 3, status["received"]
    trainer.close()
