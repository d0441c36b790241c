"""Head workers: policy -> action, odometry -> integrated pose, mapping -> local occupancy.

Each worker process loads only the head graphs it serves (one kind, or several kinds sharing
one ``pact/*/embedding`` subscription) and subscribes to the embeddings.

Replicas: several workers of one head type may run. Every worker declares a liveliness token
``pact/alive/head/<kind>/<replica>`` and a robot belongs to one live replica by rendezvous
hashing (server/ownership.py). Only the owner publishes, so outputs are not doubled: when a
replica dies its robots move to the others as soon as its token disappears, and a replica that
joins (its graphs warm, the publishers of the robots it will take declared) serves nothing for
the join grace.
Odometry replicas integrate every robot's pose but only the owner publishes it, so a takeover
continues the same pose instead of restarting at zero; a replica that starts while others run
follows their published poses for ``ADOPT_S`` before it declares its token, and adopts them
(:meth:`HeadCore.adopt`), so the robots it takes over continue their poses too.

A head that fell behind (stopped, or starved of CPU) answers only each robot's newest embedding
of what it drained: an action for a scan a second old would be applied to a robot that moved on.

A head of one version of a model repository (``model``, server/models.py) takes only the
embedding batches of its version's backbones and shares robots only with its version's
replicas. An odometry replica also follows the poses other versions publish, so a robot moved
to its version continues its pose from the last one its old version sent (:meth:`HeadCore.hand_over`).
"""

from __future__ import annotations

import gc
import logging
import queue
import threading
from collections import Counter, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from model.scan_memory import CellGeometry, ScanMemory, compose
from server import protocol as p
from server.ownership import Members, rendezvous_owner

log = logging.getLogger("pact.server.heads")

# What a head computes and sends while nobody is known to subscribe to that robot's output: an
# action always goes out, odometry always integrates (a pose asked for later must be right),
# a map is computed only for a subscriber (OutputPublishers).
ALWAYS_PUBLISHED = ("policy",)
ALWAYS_COMPUTED = ("policy", "odometry")

ADOPT_S = 0.5  # a new odometry replica follows the others' poses this long before it joins
MAX_GRAPH_BATCH = 32  # rows per head-graph call (ONNX Runtime's memory grows to the largest call)


def integrate_pose(pose: tuple[float, float, float], delta: np.ndarray) -> tuple[float, float, float]:
    """Compose ``pose`` with a delta (dx, dy, dtheta) given in the robot frame of ``pose``."""
    x, y, theta = compose(pose, delta)
    return float(x), float(y), float(theta)


def occupancy_percent(logits: np.ndarray) -> np.ndarray:
    """Occupancy logits -> probability in percent as uint8 (nav_msgs/OccupancyGrid's 0..100)."""
    return np.rint(100.0 / (1.0 + np.exp(-np.clip(logits, -30, 30)))).astype(np.uint8)


@dataclass
class OdometryTrack:
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    session: int | None = None
    last_seq: int = -1
    last_seen_ns: int = 0
    recent: deque = field(default_factory=lambda: deque(maxlen=16))  # (seq, delta) integrated lately


@dataclass
class HeadCore:
    """One head type's computation over embedding messages (no Zenoh, so it can be tested)."""

    kind: str
    graph: Any  # the bundle's head graph: numpy in, numpy out
    replica: str
    map_extent_m: float = 15.0
    discrete: bool = False  # policy of a discrete-action bundle: the logits and their argmax index
    trunk: str = ""  # the trunk whose embeddings the graph reads (export.bundle.trunk_id)
    tracks: dict[str, OdometryTrack] = field(default_factory=dict)
    handed: dict[str, tuple[int, p.PoseOut]] = field(default_factory=dict)  # robot -> (arrival, another version's pose)
    # A mapping head's memory (model/scan_memory.py): the bundle's odometry graph places each
    # robot's last ``memory.scans`` scans, and their evidence is added to the map.
    memory: MapMemory | None = None

    def __post_init__(self) -> None:
        if self.kind not in p.HEAD_KINDS:
            raise ValueError(f"head kind must be one of {', '.join(p.HEAD_KINDS)}, got {self.kind!r}")

    def call(self, *inputs: np.ndarray) -> np.ndarray:
        """The head graph over any number of rows, in calls of at most ``MAX_GRAPH_BATCH``: ONNX
        Runtime keeps the memory of the largest call it has run, so a backlog after a stall
        (odometry integrates every step of every robot) must not set a new high-water mark."""
        rows = inputs[0].shape[0]
        if rows <= MAX_GRAPH_BATCH:
            return self.graph(*inputs)
        parts = [self.graph(*(x[i : i + MAX_GRAPH_BATCH] for x in inputs)) for i in range(0, rows, MAX_GRAPH_BATCH)]
        return np.concatenate(parts)

    def warm_up(self) -> None:
        """Run the graph once at every batch size up to ``MAX_GRAPH_BATCH``: the first call is
        slow (not on a robot's first output), and ONNX Runtime keeps memory per batch size it has
        seen, so this sizes it now instead of later under load (the RSS a soak sees stays flat)."""
        for batch in range(1, MAX_GRAPH_BATCH + 1):
            self.graph(*(np.zeros(t.concrete_shape(batch), np.float32) for t in self.graph.spec.inputs))
        if self.memory is not None:
            self.memory.odometry.warm_up()

    def reset(self, robot: str, pose: tuple[float, float, float]) -> None:
        self.tracks[robot] = OdometryTrack(pose=pose, last_seen_ns=p.now_ns())

    def adopt(self, out: p.PoseOut) -> bool:
        """Take another replica's published pose as this robot's (re-applying the deltas this
        replica integrated after it), so a replica that joined late holds the same pose as the
        owner. Returns False when the pose cannot be placed (a window this replica has not
        seen yet, or older than the deltas it remembers)."""
        track = self.tracks.get(out.robot)
        if track is None or track.session is None:
            return False
        later = [delta for seq, delta in track.recent if seq > out.seq]
        if out.seq < track.last_seq and len(later) != track.last_seq - out.seq:
            return False
        pose = (out.x, out.y, out.theta)
        for delta in later:
            pose = integrate_pose(pose, delta)
        track.pose = pose
        track.last_seq = max(track.last_seq, out.seq)  # steps the adopted pose holds are not integrated again
        return True

    def hand_over(self, out: p.PoseOut, now_ns: int) -> None:
        """Another version's published pose: where this robot's pose continues if it moves to
        this version (its next new window here starts from the newest such pose)."""
        self.handed[out.robot] = (now_ns, out)

    def _handed_pose(self, robot: str, track: OdometryTrack) -> tuple[float, float, float] | None:
        """The newest pose another version published for ``robot`` since this replica last
        served it, taken once."""
        arrival, out = self.handed.pop(robot, (0, None))
        return None if out is None or arrival < track.last_seen_ns else (out.x, out.y, out.theta)

    def expire(self, now_ns: int, ttl_s: float) -> list[str]:
        """Forget the odometry of robots not heard from for ``ttl_s``: a robot that comes back
        after that long starts again from its reset pose or (0, 0, 0), not from a stale one."""
        if self.memory is not None:
            self.memory.expire(now_ns, ttl_s)
        gone = [r for r, t in self.tracks.items() if now_ns - t.last_seen_ns > ttl_s * 1e9]
        for robot in gone:
            del self.tracks[robot]
        for robot in [r for r, (arrival, _) in self.handed.items() if now_ns - arrival > ttl_s * 1e9]:
            del self.handed[robot]
        return gone

    def run(self, embeddings: list[p.Embedding], recv_ns: list[int]) -> list[p.HeadOutput]:
        """One batched head call for all ``embeddings``; returns one output each."""
        if self.kind == "odometry":
            return self._odometry(embeddings, recv_ns)
        newest = np.stack([e.states[-1] for e in embeddings])
        result = self.call(newest, *self._scans(embeddings))
        observed: list[np.ndarray | None] = [None] * len(embeddings)
        if self.memory is not None:
            evidence, observed = self.memory.evidence(embeddings, recv_ns)
            result = result + evidence
        done = p.now_ns()
        outputs: list[p.HeadOutput] = []
        for e, r, row, seen in zip(embeddings, recv_ns, result, observed, strict=True):
            common = self._common(e, r, done)
            if self.kind == "policy":
                index = int(np.argmax(row)) if self.discrete else None
                outputs.append(p.ActionOut(**common, action=np.asarray(row, np.float32), index=index))
            else:
                map_fields = dict(occupancy=occupancy_percent(row), extent_m=self.map_extent_m, observed=seen)
                outputs.append(p.MapOut(**common, **map_fields))
        return outputs

    @property
    def reads_scan(self) -> bool:
        """A graph that takes scans beside the embeddings: a mapping head the newest (its second
        input), an odometry head scans t-1 and t (its fourth and fifth)."""
        return len(self.graph.spec.inputs) == {"mapping": 2, "odometry": 5}.get(self.kind)

    def _scans(self, embeddings: list[p.Embedding]) -> tuple[np.ndarray, ...]:
        """The newest scans, where the graph reads them."""
        if not self.reads_scan:
            return ()
        if any(e.scans is None for e in embeddings):
            raise p.ProtocolError(p.MISSING_SCAN, "this mapping head reads the scan; the embedding carries none")
        return (np.stack([e.scans[-1] for e in embeddings]),)

    def _common(self, e: p.Embedding, recv_ns: int, done_ns: int) -> dict[str, Any]:
        stamps = {**e.stamps, p.head_stamp(self.kind, "recv"): recv_ns, p.head_stamp(self.kind, "done"): done_ns}
        return {"robot": e.robot, "seq": e.seq, "stamp_ns": e.stamp_ns, "replica": self.replica, "stamps": stamps,
                "trunk": e.trunk, "backbone": e.backbone}  # fmt: skip

    def _odometry(self, embeddings: list[p.Embedding], recv_ns: list[int]) -> list[p.HeadOutput]:
        # Only the steps this replica has not integrated yet (a duplicate message adds nothing).
        pairs: list[tuple[int, int]] = []  # (message index, index of the newer state)
        for m, e in enumerate(embeddings):
            track = self.tracks.setdefault(e.robot, OdometryTrack())
            if track.session != e.session:
                track.session, track.last_seq = e.session, -1
                handed = self._handed_pose(e.robot, track)
                if e.origin_pose is not None:  # the robot reset: this session starts there
                    track.pose = e.origin_pose
                elif handed is not None:  # moved here from another version: its pose goes on
                    track.pose = handed
            track.last_seen_ns = recv_ns[m]
            for i in range(1, e.states.shape[0]):
                if e.seqs[i] > track.last_seq:
                    pairs.append((m, i))
            track.last_seq = max(track.last_seq, e.seqs[-1])
        deltas = self.call(*pair_inputs(embeddings, pairs, self.reads_scan)) if pairs else np.zeros((0, 3), np.float32)
        done = p.now_ns()
        by_message: dict[int, list[np.ndarray]] = {}
        for (m, _), delta in zip(pairs, deltas, strict=True):
            by_message.setdefault(m, []).append(delta)
        outputs: list[p.HeadOutput] = []
        for m, e in enumerate(embeddings):
            track = self.tracks[e.robot]
            steps = by_message.get(m, [])
            new_seqs = [e.seqs[i] for mm, i in pairs if mm == m]
            for seq, delta in zip(new_seqs, steps, strict=True):
                track.pose = integrate_pose(track.pose, delta)
                track.recent.append((seq, delta))
            last = tuple(float(v) for v in steps[-1]) if steps else (0.0, 0.0, 0.0)
            x, y, theta = track.pose
            outputs.append(
                p.PoseOut(**self._common(e, recv_ns[m], done), x=x, y=y, theta=theta, delta=last, steps=len(steps))
            )
        return outputs


def pair_inputs(embeddings: list[p.Embedding], pairs: list[tuple[int, int]], registers: bool) -> tuple[np.ndarray, ...]:
    """An odometry graph's inputs for each (message index, index of the newer state) pair:
    X(s_{t-1}), X(a_{t-1}), X(s_t), and scans t-1 and t where the graph ``registers`` them."""
    prev = np.stack([embeddings[m].states[i - 1] for m, i in pairs])
    prev_action = np.stack([embeddings[m].actions[i - 1] for m, i in pairs])
    state = np.stack([embeddings[m].states[i] for m, i in pairs])
    if not registers:
        return prev, prev_action, state
    if any(embeddings[m].scans is None for m, _ in pairs):
        raise p.ProtocolError(p.MISSING_SCAN, "this odometry head registers the scans; the embedding carries none")
    previous = np.stack([embeddings[m].scans[i - 1] for m, i in pairs])
    return prev, prev_action, state, previous, np.stack([embeddings[m].scans[i] for m, i in pairs])


@dataclass
class RobotScans:
    """One robot's memory in a mapping head, for the window (``session``) it was kept in."""

    session: int
    scans: ScanMemory
    last_seen_ns: int = 0


@dataclass
class MapMemory:
    """A served mapping head's memory of each robot's recent scans, placed by the bundle's odometry
    graph (run here on the same pairs the odometry head integrates), so the map adds what the
    earlier scans saw (model/scan_memory.py). A gap in a robot's scans (a new session, or steps
    this head did not compute: nobody wanted its map, or it fell behind) starts the memory again."""

    odometry: HeadCore  # the bundle's odometry graph (its calls; the robots' poses are the odometry head's)
    scans: int  # PactConfig.mapping_memory_scans
    cells: CellGeometry  # the map's cells and the model's beams
    robots: dict[str, RobotScans] = field(default_factory=dict)

    def evidence(self, embeddings: list[p.Embedding], recv_ns: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """([len(embeddings), S, S] log-odds of each embedding's earlier scans, after adding its new
        steps; the same shape of bool, the cells any of its held scans observed, the newest included)."""
        pairs, steps = [], []  # (message, newer state index) to place; every new step in order
        last: dict[str, int] = {}  # each robot's newest step so far, this call's included
        for m, e in enumerate(embeddings):
            robot = self.robots.get(e.robot)
            if robot is None or robot.session != e.session:
                robot = self.robots[e.robot] = RobotScans(e.session, ScanMemory(self.scans))
                last[e.robot] = -1
            robot.last_seen_ns = recv_ns[m]
            for i, seq in enumerate(e.seqs):
                newest = last.get(e.robot, robot.scans.last_seq)
                if seq > newest:
                    placed = i > 0 and e.seqs[i - 1] == newest
                    steps.append((robot.scans, m, i, placed))
                    pairs += [(m, i)] if placed else []
                    last[e.robot] = seq
        deltas = iter(self._deltas(embeddings, pairs))
        for memory, m, i, placed in steps:
            e = embeddings[m]
            memory.add(e.seqs[i], self.cells.points(e.scans[i]), next(deltas) if placed else None)
        evidence, observed = zip(*(self.robots[e.robot].scans.read(self.cells) for e in embeddings), strict=True)
        return np.stack(evidence), np.stack(observed)

    def _deltas(self, embeddings: list[p.Embedding], pairs: list[tuple[int, int]]) -> np.ndarray:
        if not pairs:
            return np.zeros((0, 3), np.float32)
        return self.odometry.call(*pair_inputs(embeddings, pairs, self.odometry.reads_scan))

    def expire(self, now_ns: int, ttl_s: float) -> None:
        for robot in [r for r, held in self.robots.items() if now_ns - held.last_seen_ns > ttl_s * 1e9]:
            del self.robots[robot]

    def scratch(self) -> MapMemory:
        """The same graph and depth with no robot in it (a /predict query's own)."""
        return MapMemory(self.odometry, self.scans, self.cells)


ENCODERS = {"policy": p.encode_action, "odometry": p.encode_pose, "mapping": p.encode_map}


DEFAULT_STATE_TTL_S = 60.0  # per-robot state (publisher, odometry track) of a robot silent this long is dropped


@dataclass
class ServedKind:
    """One head kind in a worker process: its computation, and its replica id with the live
    replicas of its kind."""

    core: HeadCore
    members: Members


def newest_per_robot(embeddings: list[p.Embedding]) -> set[int]:
    """Indices of each robot's last-arrived embedding among ``embeddings`` (arrival order, not
    seq: a robot that restarted counts from 0 again)."""
    return set({e.robot: i for i, e in enumerate(embeddings)}.values())


# -- What one drained batch computes and publishes (no Zenoh: run_head wires these up) -------------


def announce_at_ns(kinds: Sequence[str], start_ns: int) -> int:
    """When a head process declares its liveliness tokens: an odometry replica first follows the
    others' poses for ``ADOPT_S``, unseen, so the robots it takes over continue their poses."""
    return start_ns + int((ADOPT_S if "odometry" in kinds else 0.0) * 1e9)


SEEN_ALONE_S = 0.1  # liveliness history arrives within this on a LAN: no replica seen by then, none is there


def alone(served: dict[str, ServedKind], start_ns: int, now_ns: int) -> bool:
    """Whether a starting odometry replica may skip following the others' poses: it has seen no
    other replica of its version (a version's first process, or the only one), so there are no
    poses to adopt; a rollout's new version then starts without that wait."""
    odometry = served.get("odometry")
    if odometry is None or now_ns < start_ns + int(SEEN_ALONE_S * 1e9):
        return False
    with odometry.members.lock:
        return not odometry.members.others


def follows_poses(odometry: Members) -> bool:
    """Whether an odometry replica listens to the published poses: only while another replica
    is alive, of its version (whose robots it may take over) or of another (whose robots may be
    moved to it); alone, it would hear only its own."""
    with odometry.lock:
        return bool(odometry.others or odometry.elsewhere)


@dataclass
class Drained:
    """The embeddings a head takes from one drain of its queue, in arrival order."""

    embeddings: list[p.Embedding]
    recv_ns: list[int]
    newest: set[int]  # indices of each robot's newest embedding: the only ones answered


class EmbeddingIntake:
    """Which embeddings of a drain a head takes, and when it last heard from each robot."""

    def __init__(self) -> None:
        # robot -> (arrival, seq, stamp) of its newest embedding: for expiry, and to drop a repeat
        # of the scan last taken (two backbones both serve a scan in flight while one dies).
        self.last_seen: dict[str, tuple[int, int, int]] = {}
        self.repeated = 0  # embeddings of a scan already taken, from a second backbone
        self.superseded = 0  # embeddings left unanswered: a newer one of the same robot came in the same drain

    def take(self, batches: list[tuple[list[p.Embedding], int]]) -> Drained:
        """The embeddings of ``batches`` (each decoded message with its arrival time) minus the
        repeats; a head that fell behind answers only each robot's newest of them."""
        embeddings, recv_ns = [], []
        for batch, arrival in batches:
            for e in batch:
                if self.last_seen.get(e.robot, (0, -1, -1))[1:] == (e.seq, e.stamp_ns):
                    self.repeated += 1
                    continue
                self.last_seen[e.robot] = (arrival, e.seq, e.stamp_ns)
                embeddings.append(e)
                recv_ns.append(arrival)
        newest = newest_per_robot(embeddings)
        self.superseded += len(embeddings) - len(newest)
        return Drained(embeddings, recv_ns, newest)

    def forget_silent(self, now_ns: int, ttl_s: float) -> list[str]:
        """Forget robots with no embedding for ``ttl_s``; returns them."""
        gone = [r for r, (arrival, _, _) in self.last_seen.items() if now_ns - arrival > ttl_s * 1e9]
        for robot in gone:
            del self.last_seen[robot]
        return gone


@dataclass
class KindPlan:
    """What one head kind does with a drain: which publishers to declare ahead, which
    embeddings to run through its graph, and which of those outputs this replica publishes."""

    prepare: list[str]  # robots a joining replica will take: their publishers, declared before it serves
    compute: list[int]  # indices into Drained.embeddings
    publish: set[int]  # of ``compute``, this replica's: each robot's newest, if it owns the robot


def plan_kind(
    kind: str,
    members: Members,
    live: set[str],
    drained: Drained,
    now_ns: int,
    wanted: Callable[[str, str], bool],
) -> KindPlan:
    """Decide, for one kind, what a drain costs this replica. A joining replica (inside its join
    grace) publishes nothing, but declares the publishers of the robots it will own (a new
    publisher's first put is slow). Odometry integrates every embedding of every robot, in case
    it takes one over or is asked for the pose later; the other kinds compute only what they
    publish: each owned robot's newest embedding, if someone wants it (``wanted(robot, kind)``)."""
    embeddings = drained.embeddings
    joining = now_ns < members.serving_from_ns
    prepare = [
        embeddings[i].robot
        for i in drained.newest
        if joining and rendezvous_owner(embeddings[i].robot, live) == members.me
    ]
    publish = {i for i in drained.newest if members.owns(embeddings[i].robot, live, now_ns)}
    if kind == "odometry":
        compute = list(range(len(embeddings)))
    else:
        compute = [i for i in range(len(embeddings)) if i in publish and wanted(embeddings[i].robot, kind)]
    return KindPlan(prepare, compute, publish)


def run_head(
    kinds: Sequence[str],
    bundle_path: Path,
    zenoh_options: Any,
    threads: int,
    stop: threading.Event,
    state_ttl_s: float = DEFAULT_STATE_TTL_S,
    model: p.ModelRef | None = None,
) -> None:
    """Serve one or more head kinds until ``stop`` is set; forget robots silent for ``state_ttl_s``;
    ``model``: as that version of a model repository.

    Kinds in one process share one embedding subscription: a robot-step is one delivery and one
    decode instead of one per kind, which on a small machine is most of a light head's cost
    (docs/server.md). Each kind still has its own liveliness token, replica set and queryable,
    so to the rest of the system it is the same as a process of its own. Kinds run in
    ``HEAD_KINDS`` order, policy first: the action is published before the map is computed.
    What each drain computes and publishes is decided by :class:`EmbeddingIntake` and
    :func:`plan_kind`; this loop only wires them to Zenoh.
    """
    from server import metrics as m
    from server.process import enqueue_queries, enqueue_samples
    from server.stages import StageRecorder, publish_stages
    from server.transport import close_and_exit, open_session

    served, digest = load_served(kinds, bundle_path, threads, model)
    q: queue.Queue = queue.Queue(maxsize=4096)
    rejected: Counter[str] = Counter()  # by error code
    me = next(iter(served.values())).members.me  # the process's name to the monitor

    session = open_session(zenoh_options)
    try:
        # Inputs first, the tokens last: once others see a replica it is already up to date.
        embeddings = p.embedding_batch_selector(model.tag if model is not None else "")
        session.declare_subscriber(embeddings, enqueue_samples(q, "embedding"))
        if "odometry" in served:
            session.declare_subscriber(p.CONTROL_SUBSCRIPTION, enqueue_samples(q, "control"))
        poses = None  # other odometry replicas' poses, followed while there are any (HeadCore.adopt)
        for kind, head in served.items():
            session.declare_queryable(p.head_predict_key(kind), enqueue_queries(q, f"predict/{kind}"))
            session.liveliness().declare_subscriber(
                p.liveliness_selector(f"head/{kind}"), head.members.watcher(), history=True
            )
        tokens: list[Any] = []
        start_ns = p.now_ns()
        announce_ns = announce_at_ns(list(served), start_ns)
        outputs = OutputPublishers(session)
        recorder = StageRecorder("head", me)
        intake = EmbeddingIntake()
        last_expiry = p.now_ns()
        log.info(
            "heads %s (%s) serving %s",
            ", ".join(served),
            ", ".join(h.members.me for h in served.values()),
            embeddings,
        )
        while not stop.is_set():
            now = p.now_ns()
            if not tokens and (now >= announce_ns or alone(served, start_ns, now)):
                for kind, head in served.items():
                    tokens.append(session.liveliness().declare_token(p.liveliness_key(f"head/{kind}", head.members.me)))
                    head.members.join()
            if now - last_expiry > 1e9:
                last_expiry = now
                for robot in forget_silent([h.core for h in served.values()], outputs, intake, now, state_ttl_s):
                    log.info(
                        "robot %s silent for %.0f s: its %s state is dropped", robot, state_ttl_s, "/".join(served)
                    )
                m.publish_counters(session, "head", me, digest, counters(q, rejected, intake))
            publish_stages(session, recorder, now)
            items = drain(q, timeout_s=0.1)
            if not items:
                continue
            live = {kind: head.members.live() for kind, head in served.items()}
            if "odometry" in served and follows_poses(served["odometry"].members) != (poses is not None):
                if poses is None:
                    poses = session.declare_subscriber(p.output_subscription("odometry"), enqueue_samples(q, "pose"))
                else:
                    poses.undeclare()
                    poses = None
            drained = intake.take(handle_items(items, served, rejected))
            now = p.now_ns()
            for kind, head in served.items():
                plan = plan_kind(kind, head.members, live[kind], drained, now, outputs.wanted)
                serve_plan(head.core, plan, drained, outputs, recorder, rejected)
        for token in tokens:
            token.undeclare()
    finally:
        close_and_exit(session)


def handle_items(
    items: list[Any], served: dict[str, ServedKind], rejected: Counter[str]
) -> list[tuple[list[p.Embedding], int]]:
    """Answer the drained queries, controls and poses in arrival order; returns the decoded
    embedding messages, each with its arrival time (a bad one is counted and dropped, and so is
    each embedding of another trunk than the served heads', :func:`own_trunk`)."""
    batches = []
    trunk = next(iter(served.values())).core.trunk
    for item_kind, key, payload, recv_ns in items:
        if item_kind.startswith("predict/"):
            core = served[item_kind.removeprefix("predict/")].core
            answer_predict(core, ENCODERS[core.kind], key, payload, recv_ns, rejected)
        elif item_kind == "control":
            handle_control(served["odometry"].core, key, payload, rejected)
        elif item_kind == "pose":
            adopt_pose(served["odometry"], payload, recv_ns)
        else:
            try:
                embeddings = with_scans(own_trunk(p.decode_embedding_batch(payload), trunk, rejected), served, rejected)
            except p.ProtocolError as err:
                rejected[err.code] += 1
                log.warning("dropping a bad embedding batch on %s: %s", key, err)
                continue
            if embeddings:
                batches.append((embeddings, recv_ns))
    return batches


def with_scans(
    embeddings: list[p.Embedding], served: dict[str, ServedKind], rejected: Counter[str]
) -> list[p.Embedding]:
    """The embeddings the heads that read scans can draw (all, where no head does): one without
    its scans is counted as ``missing_scan`` and never computed."""
    if not any(kind.core.reads_scan for kind in served.values()):
        return embeddings
    kept = [e for e in embeddings if e.scans is not None]
    if len(kept) < len(embeddings):
        rejected[p.MISSING_SCAN] += len(embeddings) - len(kept)
    return kept


def own_trunk(embeddings: list[p.Embedding], trunk: str, rejected: Counter[str]) -> list[p.Embedding]:
    """The embeddings computed by ``trunk``; the others are counted as ``trunk_mismatch`` (and
    logged the first time) and never computed: a head on another trunk's embeddings would
    publish a confident, wrong output."""
    foreign = [e for e in embeddings if e.trunk != trunk]
    if not foreign:
        return embeddings
    if not rejected[p.TRUNK_MISMATCH]:
        e = foreign[0]
        log.warning(
            "not computing on embeddings of trunk %s from %s (these heads read trunk %s): a backbone serves "
            "another bundle", e.trunk or "(unnamed)", e.backbone or "a backbone", trunk,
        )  # fmt: skip
    rejected[p.TRUNK_MISMATCH] += len(foreign)
    return [e for e in embeddings if e.trunk == trunk]


def serve_plan(
    core: HeadCore, plan: KindPlan, drained: Drained, outputs: OutputPublishers, recorder: Any, rejected: Counter[str]
) -> None:
    """Carry out one kind's plan: declare the publishers it readies, run the graph once over the
    embeddings it computes, and publish the outputs it publishes that someone still wants (a
    non-finite one is counted in ``rejected`` instead)."""
    for robot in plan.prepare:
        outputs.publisher(robot, core.kind)
    if not plan.compute:
        return
    results = core.run([drained.embeddings[i] for i in plan.compute], [drained.recv_ns[i] for i in plan.compute])
    for i, out in zip(plan.compute, results, strict=True):
        if i in plan.publish and outputs.wanted(out.robot, core.kind):
            try:
                p.check_finite(out)
            except p.ProtocolError as err:  # a NaN embedding or a broken head: never sent to a robot
                rejected[err.code] += 1
                log.warning("not publishing %s's %s for scan %d: %s", out.robot, core.kind, out.seq, err)
                continue
            out.stamps[p.head_stamp(core.kind, "pub")] = p.now_ns()
            outputs.publisher(out.robot, core.kind).put(ENCODERS[core.kind](out))
            recorder.output(core.kind, out)


def counters(q: queue.Queue, rejected: Counter[str], intake: EmbeddingIntake) -> dict[str, dict[str, int]]:
    """The head process's totals by metric name (:mod:`server.metrics`)."""
    from server import metrics as m

    dropped = {"queue_full": getattr(q, "dropped", 0), "superseded": intake.superseded, "repeated": intake.repeated}
    return {m.REJECTED: dict(rejected), m.DROPPED: dropped}


def load_served(
    kinds: Sequence[str], bundle_path: Path, threads: int, model: p.ModelRef | None = None
) -> tuple[dict[str, ServedKind], str]:
    """The head kinds a process serves, in ``HEAD_KINDS`` order, each with its graph loaded and
    warmed up and its replica id (naming ``model``'s version); and the bundle's manifest digest."""
    from export.bundle import check_model_ref, load_bundle, manifest_config, read_manifest
    from server.process import instance_id, release_free_heap

    kinds = [k for k in p.HEAD_KINDS if k in kinds]
    if not kinds:
        raise ValueError(f"head kinds must be among {', '.join(p.HEAD_KINDS)}")
    memory = manifest_config(read_manifest(bundle_path), bundle_path).mapping_memory_scans
    remembers = "mapping" in kinds and memory > 0
    graphs = [*kinds, "odometry"] if remembers else kinds  # a mapping head's memory places scans by odometry
    bundle = load_bundle(bundle_path, graphs=graphs, intra_op_threads=threads)
    check_model_ref(bundle, model)
    cfg = bundle.config
    served: dict[str, ServedKind] = {}
    for kind in kinds:
        me = instance_id(kind, model)
        discrete = cfg.action == "discrete"
        core = HeadCore(kind, bundle.heads[kind], me, cfg.map_extent_m, discrete, trunk=bundle.trunk_id)
        if kind == "mapping" and remembers:
            cells = CellGeometry(cfg.scan, cfg.map_size, cfg.map_extent_m)
            placing = HeadCore("odometry", bundle.heads["odometry"], me)
            core.memory = MapMemory(placing, cfg.mapping_memory_scans, cells)
        served[kind] = ServedKind(core, Members(me))
    for head in served.values():
        head.core.warm_up()
    release_free_heap()  # what loading and warming up freed
    gc.freeze()  # the start-up objects out of the collector's sight, as the backbone does
    return served, bundle.manifest_sha256


def drain(q: queue.Queue, timeout_s: float) -> list[Any]:
    """Everything queued, waiting up to ``timeout_s`` for the first item ([] if none came)."""
    try:
        items = [q.get(timeout=timeout_s)]
    except queue.Empty:
        return []
    while True:
        try:
            items.append(q.get_nowait())
        except queue.Empty:
            return items


class OutputPublishers:
    """This process's per-robot output publishers, declared on first use and kept (a new
    publisher's first put is slow). Actions always go out; a pose or map is computed and sent
    only while someone subscribes to it (``server.transport.OnDemandPublisher``): a fleet that
    takes only actions costs the odometry and mapping heads no encoding or sending."""

    def __init__(self, session: Any):
        self.session = session
        self.publishers: dict[tuple[str, str], Any] = {}  # (robot, kind) -> OnDemandPublisher

    def publisher(self, robot: str, kind: str) -> Any:
        from server.transport import OnDemandPublisher

        if (robot, kind) not in self.publishers:
            topic = p.HEAD_OUTPUT_TOPICS[kind]
            self.publishers[robot, kind] = OnDemandPublisher(self.session, p.output_key(robot, kind), topic)
        return self.publishers[robot, kind]

    def wanted(self, robot: str, kind: str) -> bool:
        return kind in ALWAYS_PUBLISHED or self.publisher(robot, kind).wanted()

    def forget(self, robot: str) -> None:
        for key in [k for k in self.publishers if k[0] == robot]:
            self.publishers.pop(key).undeclare()


def forget_silent(
    cores: list[HeadCore], outputs: OutputPublishers, intake: EmbeddingIntake, now: int, ttl_s: float
) -> list[str]:
    """Drop the publishers and odometry tracks of robots with no embedding for ``ttl_s``, so a
    head serving a changing fleet does not grow without bound; returns the robots dropped."""
    gone = intake.forget_silent(now, ttl_s)
    for robot in gone:
        outputs.forget(robot)
    for core in cores:
        core.expire(now, ttl_s)
    return gone


def adopt_pose(odometry: ServedKind, payload: bytes, recv_ns: int) -> None:
    """Another replica's pose: adopt it, or keep it for a hand-over if it is another version's
    (ours, published by us, are skipped)."""
    try:
        out = p.decode_pose(payload)
    except p.ProtocolError:
        return
    me = odometry.members.me
    if out.replica == me:
        return
    if p.model_of_instance(out.replica) == p.model_of_instance(me):
        odometry.core.adopt(out)
    else:
        odometry.core.hand_over(out, recv_ns)


def handle_control(core: HeadCore, key: str, payload: bytes, rejected: Counter[str]) -> None:
    try:
        robot = p.check_robot_id(p.robot_from_key(key))
        command = p.decode_control(payload)
    except p.ProtocolError as err:
        rejected[err.code] += 1
        log.warning("ignoring a bad control message on %s: %s", key, err)  # the backbone reports it
        return
    core.reset(robot, command.pose)


def answer_predict(
    core: HeadCore, encode: Any, query: Any, payload: bytes, recv_ns: int, rejected: Counter[str]
) -> None:
    """Head output for an embedding sent in a query (gateway /predict); odometry integrates the
    window from (0, 0, 0) in a scratch track, leaving the robots' poses alone."""
    try:
        e = p.decode_embedding(payload)
        if e.trunk != core.trunk:
            raise p.ProtocolError(
                p.TRUNK_MISMATCH, f"the embedding is of trunk {e.trunk or '(unnamed)'}; this head reads {core.trunk}"
            )
        if core.kind == "odometry" or core.memory is not None:  # a robot's own track or memory stays untouched
            memory = None if core.memory is None else core.memory.scratch()
            scratch = HeadCore(core.kind, core.graph, core.replica, core.map_extent_m, trunk=core.trunk, memory=memory)
            out = scratch.run([e], [recv_ns])[0]
        else:
            out = core.run([e], [recv_ns])[0]
        query.reply(p.head_predict_key(core.kind), encode(p.check_finite(out)))
    except p.ProtocolError as err:
        rejected[err.code] += 1
        query.reply_err(p.encode_reply_error(err.code, err.reason))
    finally:
        query.drop()
