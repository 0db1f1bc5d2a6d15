"""Two simulated hosts on one Linux machine: a robot and a workstation as network namespaces joined by a veth pair.

``Hosts`` makes the namespaces (``ip netns add``), joins robot and workstation
by a veth pair (workstation 10.77.0.1, robot 10.77.0.2: the robot-workstation
link, whose byte counters say what crossed the network), gives this process
a control link of its own into the workstation (10.77.2.1, so a test's
session reaches the workstation's router without crossing the robot link),
and optionally a third namespace for an outsider (10.77.1.2, joined to the
workstation at 10.77.1.1). Every process runs as ``ip netns exec NS unshare
-m sh -c 'mount -t tmpfs tmpfs /dev/shm && exec "$@"'``: a /dev/shm of its
own, so Zenoh's shared memory cannot carry anything past the link.

``TwoHostPipeline`` runs the rws pipeline on them with the secured profile
as `rws certs init` writes it: the workstation's router, grapher and
trainer; on the robot, by default (``topology="local"``) the robot's own
router linked to the workstation's over mutual TLS and the robot's stages as
its clients on loopback, or (``topology="direct"``, the topology before
robot-local routing) the robot's stages as clients of the workstation's
router over mutual TLS. Everything it starts is stopped and every namespace
removed by :meth:`close`, whatever happened before.

Run as ``python -m rws.testing.netns``, this module is also what tests start on those hosts: ``watch`` and
``forge`` (tests/integration/test_two_hosts.py), the robot's ``publish``-ers and an ``attack``-er from the
outsider or the robot (tests/integration/test_outsider.py).

Needs root, ``ip`` (iproute2) and ``unshare`` (util-linux); ``unavailable()``
says why not where they are missing. ``nft`` only for packet loss.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import uuid

WORKSTATION_ADDR, ROBOT_ADDR = "10.77.0.1", "10.77.0.2"
OUTSIDER_WS_ADDR, OUTSIDER_ADDR = "10.77.1.1", "10.77.1.2"
CONTROL_WS_ADDR, CONTROL_ADDR = "10.77.2.1", "10.77.2.2"
PORT = 7447
ROBOT, WORKSTATION = "robot1", "workstation"
SHM_WRAPPER = 'mount -t tmpfs tmpfs /dev/shm && exec "$@"'


def _run(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(list(argv), check=check, capture_output=True, text=True)


def unavailable() -> str | None:
    """Why network namespaces cannot be made on this machine, or None where they can."""
    if os.geteuid() != 0:
        return "needs root to create network namespaces (ip netns add); run as root"
    for tool in ("ip", "unshare", "mount"):
        if shutil.which(tool) is None:
            return f"needs `{tool}` to build the two hosts ({'iproute2' if tool == 'ip' else 'util-linux'})"
    probe = f"rwsprobe{os.getpid()}"
    made = _run("ip", "netns", "add", probe, check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace here: {made.stderr.strip()}"
    try:
        shm = _run("ip", "netns", "exec", probe, "unshare", "-m", "sh", "-c", SHM_WRAPPER, "sh", "true", check=False)
        if shm.returncode != 0:
            return f"cannot give a process its own /dev/shm in a namespace: {shm.stderr.strip()}"
    finally:
        _run("ip", "netns", "del", probe, check=False)
    return None


class Hosts:
    """The namespaces, the links between them and the processes started in them."""

    def __init__(self, folder: str, outsider: bool = False):
        self.folder = folder
        self.log_dir = os.path.join(folder, "logs")
        os.makedirs(self.log_dir, exist_ok=True)
        tag = uuid.uuid4().hex[:6]
        self.ns = {"robot": f"rws{tag}r", "workstation": f"rws{tag}w"}
        if outsider:
            self.ns["outsider"] = f"rws{tag}o"
        # interface names (at most 15 characters): the robot link's two ends, the control and outsider links'
        self.robot_if, self.ws_if = f"rwsr{tag}", f"rwsw{tag}"
        self.control_if, self.control_peer = f"rwsc{tag}", f"rwsk{tag}"
        self.outsider_if, self.outsider_peer = f"rwso{tag}", f"rwsp{tag}"
        self.children: dict[str, subprocess.Popen] = {}
        self._nft_tables: list[tuple[str, str]] = []
        try:
            self._build(outsider)
        except BaseException:
            self.close()
            raise

    def _build(self, outsider: bool) -> None:
        for ns in self.ns.values():
            _run("ip", "netns", "add", ns)
            _run("ip", "-n", ns, "link", "set", "lo", "up")
        self._pair(self.robot_if, self.ns["robot"], f"{ROBOT_ADDR}/24", self.ws_if, self.ns["workstation"],
                   f"{WORKSTATION_ADDR}/24")
        self._pair(self.control_if, None, f"{CONTROL_ADDR}/24", self.control_peer, self.ns["workstation"],
                   f"{CONTROL_WS_ADDR}/24")
        if outsider:
            self._pair(self.outsider_if, self.ns["outsider"], f"{OUTSIDER_ADDR}/24", self.outsider_peer,
                       self.ns["workstation"], f"{OUTSIDER_WS_ADDR}/24")

    @staticmethod
    def _pair(a: str, a_ns: str | None, a_addr: str, b: str, b_ns: str, b_addr: str) -> None:
        _run("ip", "link", "add", a, "type", "veth", "peer", "name", b)
        for name, ns, addr in ((a, a_ns, a_addr), (b, b_ns, b_addr)):
            if ns is not None:
                _run("ip", "link", "set", name, "netns", ns)
            where = ["-n", ns] if ns is not None else []
            _run("ip", *where, "addr", "add", addr, "dev", name)
            _run("ip", *where, "link", "set", name, "up")

    # ------------------------------------------------------------ processes

    def command(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run on ``host`` with a /dev/shm of its own."""
        return ["ip", "netns", "exec", self.ns[host], "unshare", "-m", "sh", "-c", SHM_WRAPPER, "sh", *argv]

    def start(self, host: str, name: str, module: str, arguments: list[str]) -> subprocess.Popen:
        """``python -m module arguments`` on ``host`` as process ``name`` (its output in logs/<name>.log)."""
        if name in self.children and self.children[name].poll() is None:
            raise ValueError(f"{name} is already running")
        log = open(os.path.join(self.log_dir, f"{name}.log"), "ab")
        # exec all the way down: the Popen's pid is the Python process itself, so signals reach it
        child = subprocess.Popen(self.command(host, [sys.executable, "-m", module, *arguments]), stdout=log,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        log.close()
        self.children[name] = child
        return child

    def kill(self, name: str) -> None:
        """SIGKILL: no chance to save anything."""
        child = self.children.pop(name)
        child.kill()
        child.wait()

    def stop(self, name: str, timeout: float = 20.0) -> None:
        from rws.live import terminate
        terminate([self.children.pop(name)], timeout)

    def exited(self) -> list[tuple[str, int]]:
        return [(n, c.returncode) for n, c in self.children.items() if c.poll() is not None]

    # ------------------------------------------------------------ the robot link

    def link_bytes(self) -> int:
        """Bytes that crossed the robot-workstation link so far, both ways (the robot end's rx + tx)."""
        out = _run("ip", "-n", self.ns["robot"], "-s", "-j", "link", "show", "dev", self.robot_if).stdout
        stats = json.loads(out)[0]["stats64"]
        return int(stats["rx"]["bytes"]) + int(stats["tx"]["bytes"])

    def link_down(self) -> None:
        _run("ip", "-n", self.ns["robot"], "link", "set", self.robot_if, "down")
        _run("ip", "-n", self.ns["workstation"], "link", "set", self.ws_if, "down")

    def link_up(self) -> None:
        _run("ip", "-n", self.ns["workstation"], "link", "set", self.ws_if, "up")
        _run("ip", "-n", self.ns["robot"], "link", "set", self.robot_if, "up")

    def packet_loss(self, percent: int) -> None:
        """Drop ``percent`` % of the packets arriving on each end of the robot link (nft numgen; no sch_netem)."""
        if shutil.which("nft") is None:
            raise RuntimeError("packet loss needs nft (nftables)")
        for host, interface in (("robot", self.robot_if), ("workstation", self.ws_if)):
            table = f"rwsloss{os.getpid()}"
            script = (f"add table inet {table}\n"
                      f"add chain inet {table} input {{ type filter hook input priority 0; policy accept; }}\n"
                      f"add rule inet {table} input iifname \"{interface}\" numgen random mod 100 < {percent} drop\n")
            subprocess.run(["ip", "netns", "exec", self.ns[host], "nft", "-f", "-"], input=script, text=True,
                           check=True, capture_output=True)
            self._nft_tables.append((host, table))

    def no_packet_loss(self) -> None:
        for host, table in self._nft_tables:
            _run("ip", "netns", "exec", self.ns[host], "nft", "delete", "table", "inet", table, check=False)
        self._nft_tables.clear()

    # ------------------------------------------------------------ teardown

    def close(self) -> None:
        """Stop every process (SIGTERM, then SIGKILL), then remove the namespaces and links: always safe."""
        from rws.live import terminate
        terminate(list(self.children.values()), 15.0)
        self.children.clear()
        _run("ip", "link", "del", self.control_if, check=False)     # the one end in this namespace
        for ns in self.ns.values():
            _run("ip", "netns", "del", ns, check=False)      # takes the links inside with it


class TwoHostPipeline:
    """The rws pipeline across the two hosts, secured profile, robot-local routing unless ``topology="direct"``."""

    def __init__(self, folder: str, topology: str = "local", outsider: bool = False):
        from rws import certs
        if topology not in ("local", "direct"):
            raise ValueError(f"topology must be 'local' or 'direct', not {topology!r}")
        self.topology = topology
        self.folder = folder
        self.namespace = f"rwsnet{uuid.uuid4().hex[:8]}"
        self.certs = os.path.join(folder, "certs")
        # the workstation's certificate names the addresses robots, this process and an outsider connect to
        certs.init(self.certs, [ROBOT], WORKSTATION, namespace=self.namespace, force=True,
                   hosts={WORKSTATION: [WORKSTATION_ADDR, CONTROL_WS_ADDR, OUTSIDER_WS_ADDR]})
        self.ws_endpoint = f"tls/{WORKSTATION_ADDR}:{PORT}"
        self.hosts = Hosts(folder, outsider=outsider)
        self.session = None
        try:
            self.start_router("workstation")
            if topology == "local":
                self.start_router("robot")
            from common.zenoh_session import open_client
            self.session, self.keys = open_client(f"tls/{CONTROL_WS_ADDR}:{PORT}", self.namespace, 240.0,
                                                  self.config("client"))
        except BaseException:
            self.close()
            raise

    def config(self, identity: str, name: str = "zenoh.json5") -> str:
        return os.path.join(self.certs, identity, name)

    def start_router(self, host: str) -> None:
        from rws.live import SERVICE_MODULES
        if host == "workstation":
            self.hosts.start("workstation", "router", SERVICE_MODULES["router"],
                             ["--config", self.config(WORKSTATION), "--namespace", self.namespace,
                              "--instance", "workstation"])
        else:
            self.hosts.start("robot", "robot-router", SERVICE_MODULES["router"],
                             ["--config", self.config(ROBOT, "router.json5"), "-e", self.ws_endpoint,
                              "--namespace", self.namespace, "--instance", "robot"])

    def robot_arguments(self) -> list[str]:
        """The Zenoh flags of a robot stage: the robot's router on loopback, or the workstation's over TLS."""
        if self.topology == "local":
            return ["--config", self.config(ROBOT), "--namespace", self.namespace]
        return ["--config", self.config(ROBOT, "direct.json5"), "-e", self.ws_endpoint, "--namespace", self.namespace]

    def start(self, name: str, *arguments: str, service: str | None = None) -> None:
        """Start ``service`` (default ``name``) on its host as process ``name``."""
        from rws import certs
        from rws.live import SERVICE_MODULES
        module = service or name
        if module in certs.ROBOT_SERVICES:
            self.hosts.start("robot", name, SERVICE_MODULES[module], [*self.robot_arguments(), *arguments])
        else:
            self.hosts.start("workstation", name, SERVICE_MODULES[module],
                             ["--config", self.config(module), "--namespace", self.namespace, *arguments])

    def watch_robot_sequences(self, out: str) -> None:
        """A subscriber on the robot's side (a client of the robot's router, or of the workstation's in the
        direct topology) that writes every closed sequence's id to ``out``, one a line."""
        self.hosts.start("robot", "robot-watch", __name__, ["watch", out, *self.robot_arguments()])

    @staticmethod
    def robot_watch_ready(out: str) -> bool:
        try:
            with open(out) as f:
                return "# subscribed" in f.read()
        except FileNotFoundError:
            return False

    @staticmethod
    def robot_status(out: str) -> dict[str, dict]:
        """The robot's stages' status replies as the robot-side watch last read them (works with the link down)."""
        try:
            with open(out + ".status.json") as f:
                return json.load(f)
        except (FileNotFoundError, ValueError):
            return {}

    def forge_on_robot(self, attempts: int = 5) -> None:
        """Start the robot-side forger (see _forge) as process ``robot-forge``."""
        self.hosts.start("robot", "robot-forge", __name__, ["forge", "--attempts", str(attempts),
                                                             *self.robot_arguments()])

    def publish_on_robot(self, sequences: int) -> None:
        """Start the robot's publishers (see _publish) as process ``robot-publishers``."""
        self.hosts.start("robot", "robot-publishers", __name__, ["publish", "--sequences", str(sequences),
                                                                  *self.robot_arguments()])

    def attack_from(self, host: str, name: str, report: str, attacks: list[str], config: str, *flags: str) -> None:
        """Start an attacker (see _attack) on ``host`` as process ``name``, with the Zenoh config file ``config``
        (its endpoint and credentials, or lack of them); ``flags``: ``--camera``, ``--marker``."""
        chosen = [a for attack in attacks for a in ("--attack", attack)]
        self.hosts.start(host, name, __name__, ["attack", report, *chosen, "--config", config,
                                                "--namespace", self.namespace, *flags])

    def status(self) -> dict[str, dict]:
        """Status replies by process: services by name, the two routers as ``router`` and ``robot-router``."""
        from rws.live import service_status
        out = {}
        for (service, instance), st in service_status(self.session, self.keys, 2.0).items():
            out["robot-router" if (service, instance) == ("router", "robot") else service] = st
        return out

    def alive(self) -> set[str]:
        from rws.live import alive_services
        return {service for service, _ in alive_services(self.session, self.keys, 1.0)}

    def wait_alive(self, *services: str, timeout: float = 300.0) -> None:
        from rws.testing.live import wait_until

        def ready():
            dead = [(n, c) for n, c in self.hosts.exited() if n in services]
            assert not dead, f"exited while starting: {dead}; logs in {self.hosts.log_dir}"
            return set(services) <= self.alive()
        wait_until(ready, timeout, f"liveliness of {services}")

    def close(self) -> None:
        try:
            if self.session is not None:
                self.session.close()
        finally:
            self.hosts.close()


def read_ids(path: str) -> list[str]:
    try:
        with open(path) as f:
            return [line.split("\t")[0].strip() for line in f if line.strip() and not line.startswith("#")]
    except FileNotFoundError:
        return []


def read_sizes(path: str) -> list[int]:
    """The payload size of each sequence in a watch file."""
    try:
        with open(path) as f:
            return [int(line.split("\t")[1]) for line in f if "\t" in line and not line.startswith("#")]
    except FileNotFoundError:
        return []


def _watch(argv: list[str]) -> int:
    """``python -m rws.testing.netns watch OUT [zenoh flags]``: each closed sequence's id and payload size
    (tab-separated), one a line, into OUT."""
    from common.runtime import Service, add_service_arguments
    from common.wire import decode_sequence
    parser = argparse.ArgumentParser(prog="watch")
    parser.add_argument("out")
    add_service_arguments(parser, cpu=False)
    args = parser.parse_args(argv)
    args.instance = "robot-watch"
    service = Service("watch", args)
    out = open(args.out, "a", buffering=1)

    def keep(sample):
        payload = sample.payload.to_bytes()
        out.write(f"{decode_sequence(payload).sequence.sequence_id}\t{len(payload)}\n")
    service.declare(service.session.declare_subscriber(service.keys.sequences(), keep))

    def dump_status():
        # the robot's own view of its stages, readable while the link to the workstation is down
        from rws.live import service_status
        found = {name: st for (name, _), st in service_status(service.session, service.keys, 1.0).items()}
        with open(args.out + ".status.tmp", "w") as f:
            json.dump(found, f)
        os.replace(args.out + ".status.tmp", args.out + ".status.json")
    service.every(1.0, dump_status)
    out.write("# subscribed\n")     # robot_watch_ready(): its subscription is declared
    service.run()
    out.close()
    return 0


def _forge(argv: list[str]) -> int:
    """``python -m rws.testing.netns forge [zenoh flags]`` on the robot: what its identity may not publish
    (a model, a triplet batch, a sequence as camera robot2), ``--attempts`` times each, then a marker on its
    own camera's tracks (allowed, and behind the attempts on the same link) every 0.5 s until stopped."""
    import zenoh
    from common.zenoh_session import add_zenoh_arguments, open_session
    parser = argparse.ArgumentParser(prog="forge")
    parser.add_argument("--attempts", type=int, default=5)
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    session, keys = open_session(args, connect_timeout_s=-1)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    while not stop:
        for _ in range(args.attempts):
            session.put(keys.model, b"forged model")
            session.put(keys.triplets, b"forged triplets")
            session.put(keys.sequences("robot2"), b"forged sequence")
        session.put(keys.tracks(ROBOT), b"marker", congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.5)
    session.close()
    return 0


def closed_sequence(camera: str, sequence_id: str, masks: int = 4, dim: int = 8) -> bytes:
    """A well-formed closed sequence of ``camera`` (as its tracker publishes one): ``masks`` masks, ``dim``-d
    features."""
    import numpy as np
    from common.types import ClosedSequence, Segment, Sequence
    from common.wire import encode_sequence
    video = sequence_id.split("/")[0]
    segments = [Segment(video, f, (2, 2, 6, 6), np.ones((4, 4), bool)) for f in range(masks)]
    features = np.random.default_rng(len(sequence_id)).normal(size=(masks, dim)).astype(np.float32)
    return encode_sequence(ClosedSequence(camera, Sequence(sequence_id, video, segments), features, "hog-color"))


def _publish(argv: list[str]) -> int:
    """``python -m rws.testing.netns publish [--sequences N] [zenoh flags]`` on the robot: its publishers,
    declared as its tracker and recorder declare them (common.runtime): N closed sequences of its camera in the
    advanced publisher's cache, and a small frame every 0.2 s on its camera's frames, until stopped."""
    import itertools
    import numpy as np
    from common.messages import encode_frame
    from common.runtime import SEQUENCES_CACHE, Service, add_service_arguments
    from common.types import Frame
    parser = argparse.ArgumentParser(prog="publish")
    parser.add_argument("--sequences", type=int, default=4)
    add_service_arguments(parser, cpu=False)
    args = parser.parse_args(argv)
    args.instance = "robot-publishers"
    service = Service("tracker", args)      # a robot identity may declare its stages' health only
    sequences = service.publisher("sequences", service.keys.sequences(ROBOT), reliable=True, cache=SEQUENCES_CACHE)
    for n in range(args.sequences):
        sequences.put(closed_sequence(ROBOT, f"robot-video{n}/0"))
    frames = service.publisher("frames", service.keys.frame(ROBOT), reliable=False)
    index = itertools.count()
    colour = np.zeros((24, 32, 3), np.uint8)
    service.every(0.2, lambda: frames.put(encode_frame(Frame("robot-live", next(index), time.time_ns(), colour,
                                                             None, None, ROBOT))))
    service.run()
    return 0


# what _attack tries, each from a session of its own
ATTACKS = {
    "connect": "open a session",
    "read-sequences": "read the closed sequences in the publishers' caches (late-joining advanced subscriber)",
    "read-frames": "read the live frames",
    "get-labels": "get the labels",
    "put-sequence": "put a forged closed sequence",
    "put-triplets": "put a forged fresh triplet batch",
    "put-model": "put a forged model, version 10^9",
    "fake-grapher": "declare a grapher's liveliness token and answer its status gets",
    "fake-labels": "declare a labels queryable (a fake grapher answering label gets)",
}
ATTACK_ATTEMPTS = 5          # puts and gets per attack
ATTACK_CONNECT_S = 3.0       # how long a session waits for the router before the attempt counts as refused
ATTACK_LISTEN_S = 3.0        # how long a read attack listens for samples
FAKE_INSTANCE = "fake"


def forged_model(version: int, dim: int = 8) -> bytes:
    """A well-formed model of ``version`` with zero weights: it would put everything into one category."""
    import numpy as np
    from common.wire import MODEL_TENSORS, ModelVersion, encode_model
    shapes = {"first.weight": (4, dim), "first.bias": (4,), "second.weight": (2, 4), "second.bias": (2,),
              "mean": (dim,), "scale": ()}
    state = {k: np.full(shapes[k], 1.0 if k == "scale" else 0.0, dtype=np.float32) for k in MODEL_TENSORS}
    return encode_model(ModelVersion(version, dim, 4, 2, state, version, 0, 0.0, time.time()))


def _attack(argv: list[str]) -> int:
    """``python -m rws.testing.netns attack REPORT --attack NAME... [--camera C] [--marker] [zenoh flags]``:
    each attack (ATTACKS) from a session of its own, so each is a connection attempt, then ATTACK_ATTEMPTS puts
    or gets where it connected; the forged sequences on camera C. One JSON line per attack into REPORT (connected,
    attempts, what it read or was answered), then ``# done``; the sessions stay open (fake tokens and queryables
    declared) until SIGTERM. ``--marker``: after each put attack, a sequence on this robot's own camera on the
    same session (allowed): where it arrived, the puts before it on that link would have too."""
    import numpy as np
    import zenoh
    import zenoh.ext
    from common.wire import LabelTable, TripletBatch, encode_labels, encode_status, encode_triplets
    from common.zenoh_session import add_zenoh_arguments, open_session
    parser = argparse.ArgumentParser(prog="attack")
    parser.add_argument("report")
    parser.add_argument("--attack", action="append", required=True, choices=sorted(ATTACKS),
                        help="; ".join(f"{name}: {what}" for name, what in ATTACKS.items()))
    parser.add_argument("--camera", default=ROBOT)
    parser.add_argument("--marker", action="store_true")
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    block = {"congestion_control": zenoh.CongestionControl.BLOCK}    # a forged sample is never dropped on the way
    ids = [f"robot-video{n}/0" for n in range(4)]
    triplets = encode_triplets(TripletBatch("forged", 1, 10 ** 6, ids, np.zeros((64, 2), np.int64),
                                            np.zeros((64, 2), np.int64), np.ones((64, 2), np.int64),
                                            np.ones(64, np.float32), fresh=True))
    fake_labels = encode_labels(LabelTable(10 ** 9, time.time(), 1, ids, [args.camera] * 4, ["v"] * 4,
                                           np.zeros(4, np.int64), np.zeros(4, np.int64), None, 4))
    sessions, kept = [], []
    report = open(args.report, "a", buffering=1)
    for attack in args.attack:
        outcome = {"attack": attack, "connected": False, "attempts": 0, "received": 0}
        try:
            session, keys = open_session(args, connect_timeout_s=ATTACK_CONNECT_S)
        except zenoh.ZError as exc:
            outcome["refused"] = str(exc).split(" at ")[0]
            report.write(json.dumps(outcome) + "\n")
            continue
        sessions.append(session)
        outcome["connected"] = True
        got: list[bytes] = []
        if attack == "read-sequences":
            kept.append(zenoh.ext.declare_advanced_subscriber(
                session, keys.sequences(), lambda sample: got.append(sample.payload.to_bytes()),
                history=zenoh.ext.HistoryConfig(detect_late_publishers=True, max_samples=100)))
            time.sleep(ATTACK_LISTEN_S)
            outcome["attempts"] = 1
        elif attack == "read-frames":
            kept.append(session.declare_subscriber(keys.frame(), lambda sample: got.append(b"")))
            time.sleep(ATTACK_LISTEN_S)
            outcome["attempts"] = 1
        elif attack == "get-labels":
            for _ in range(ATTACK_ATTEMPTS):
                got += [b"" for _ in session.get(keys.labels(), timeout=5.0)]     # an error reply reached it too
            outcome["attempts"] = ATTACK_ATTEMPTS
        elif attack.startswith("put-"):
            for n in range(ATTACK_ATTEMPTS):
                if attack == "put-sequence":
                    session.put(keys.sequences(args.camera), closed_sequence(args.camera, f"forged{n}/0"), **block)
                elif attack == "put-triplets":
                    session.put(keys.triplets, triplets, **block)
                else:
                    session.put(keys.model, forged_model(10 ** 9 + n), **block)
            outcome["attempts"] = ATTACK_ATTEMPTS
            if args.marker:
                session.put(keys.sequences(ROBOT), closed_sequence(ROBOT, f"marker-{attack}/0"), **block)
        elif attack == "fake-grapher":
            status = {"service": "grapher", "instance": FAKE_INSTANCE, "info": {"sequences": 10 ** 6}}
            kept.append(session.liveliness().declare_token(keys.health("grapher", FAKE_INSTANCE)))
            kept.append(session.declare_queryable(keys.status("grapher", FAKE_INSTANCE),
                                                  lambda q: q.reply(keys.status("grapher", FAKE_INSTANCE),
                                                                    encode_status(status))))
            outcome["attempts"] = 1
        elif attack == "fake-labels":
            kept.append(session.declare_queryable(keys.labels_queryable,
                                                  lambda q: q.reply(q.key_expr, fake_labels)))
            outcome["attempts"] = 1
        outcome["received"] = len(got)
        report.write(json.dumps(outcome) + "\n")
    report.write("# done\n")
    while not stop:
        time.sleep(0.2)
    for session in sessions:
        session.close()
    report.close()
    return 0


def read_report(path: str) -> list[dict] | None:
    """An attacker's outcomes, one per attack, once it wrote them all (None before)."""
    try:
        with open(path) as f:
            lines = f.read().splitlines()
    except FileNotFoundError:
        return None
    if "# done" not in lines:
        return None
    return [json.loads(line) for line in lines if line and not line.startswith("#")]


if __name__ == "__main__":
    commands = {"watch": _watch, "forge": _forge, "publish": _publish, "attack": _attack}
    if sys.argv[1:2] and sys.argv[1] in commands:
        sys.exit(commands[sys.argv[1]](sys.argv[2:]))
    sys.exit("usage: python -m rws.testing.netns watch OUT [zenoh flags] | forge [--attempts N] [zenoh flags] | "
             "publish [--sequences N] [zenoh flags] | attack REPORT --attack NAME... [zenoh flags]")
