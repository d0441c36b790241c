"""The backbone: one process that owns the tokenizer and the trunk and serves embeddings.

``BackboneCore`` is the model-side logic, free of Zenoh so it can be tested directly: per-robot
windows, each scan tokenized once, micro-batches (one tokenizer call for every pending scan of
every robot, one trunk call for every robot with a new step), a robot that fell behind catching
up in one trunk call, and the /predict window. ``run_backbone`` wires it to Zenoh: one
subscriber on ``pact/*/scan``, one on ``pact/*/control``, two queryables, a liveliness token,
all of them only queueing. Two threads do the work: the intake thread decodes, validates and
tokenizes; the trunk thread runs the trunk over every robot whose tokens are ready and
publishes. ONNX Runtime releases the GIL, so with many robots tokenizing batch n+1 overlaps the
trunk of batch n on two cores; a robot whose scans were tokenized while the trunk was busy
catches up in the next trunk call. A streaming trunk (``trunk: "streaming"``) keeps a key/value
cache per robot instead of a window and computes only the new steps (server/stream.py); its
embeddings mean the same to the heads. With ``trunk_tokenizes`` the trunk thread also takes
tokenizer calls when it has no trunk work (for an overloaded backbone with a shallow trunk).

Batching rule: after the first item arrives the intake thread takes everything already queued,
then waits (at most ``batch_wait_ms``) only while some robot that sent a scan within the last
second has nothing pending yet. A robot that is the only active one is never held back. The
trunk batch is every robot that became ready meanwhile.

Several backbones share the robots: each serves only those that rendezvous hashing over the live
backbones' liveliness tokens gives it (server/ownership.py, as head replicas do). Another
robot's scans are dropped before decoding (counted as ``not_mine``, never answered with an
error), and the window of a robot whose ownership moved away is dropped with its first such
scan. A robot that moves here (its backbone died, or this one joined) starts a new window:
its first K - 1 embeddings come from a window shorter than K steps.

A backbone of one version of a model repository (``model``, server/models.py) serves only the
robots the controller's assignment gives its version, shares them only with backbones of that
version, and serves none until it has the assignment: a robot moved to another version is
dropped here as another backbone's robot is."""

from __future__ import annotations

import gc
import logging
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.observations import pair_with_previous, tokenizer_inputs
from server import protocol as p
from server import stream
from server.admission import Admission
from server.ownership import Members, follow_assignment
from server.process import FairQueue
from server.scan_rates import RateCheck, trained_rates
from server.window import RobotSequence, RobotWindow
from sim.scanners import SERVED
from sim.sensor import resample_ranges

log = logging.getLogger("pact.server.backbone")

ACTIVE_WINDOW_NS = 1_000_000_000  # a robot counts as "active" for batching this long after its last scan

# Scans per tokenizer call unless set, by variant: as many as batching still makes cheaper per
# scan, and no more (docs/journal/export.md, docs/journal/serving.md "The bf16 variant, served").
DEFAULT_MAX_TOKENIZE = {"fp32": 16, "int8": 1, "bf16": 4}


@dataclass(frozen=True)
class BackboneConfig:
    """Serving knobs of the backbone (CLI flags of ``pact serve backbone``)."""

    batch_wait_ms: float = 2.0
    max_batch: int = 64  # robots per trunk call
    max_tokenize: int | None = None  # scans per tokenizer call; None: DEFAULT_MAX_TOKENIZE[variant]
    session_ttl_s: float = 5.0
    max_gap: int = 3
    threads: int = 1  # per graph; the two threads already use both cores, more only contend
    # The trunk thread tokenizes pending scans when it has no trunk work. Off by default: it helps
    # only an overloaded backbone, and a keeping-up one then starves the heads of the second core
    # (docs/journal/serving.md, "Measured on a quiet machine").
    trunk_tokenizes: bool = False
    queue_size: int = 4096  # every input waiting to be taken, all robots together
    robot_queue_size: int = 256  # one robot's (server.process.FairQueue): seconds of its scans
    # A robot's scans beyond this rate (bursts of one second's worth) are rejected as
    # ``rate_limited`` before decoding (server/admission.py): twice the fastest served scanner
    # (sim.scanners.SERVED), so every served sensor passes and a flood costs a bounded share. 0: no limit.
    max_rate_hz: float = 2 * SERVED.max_rate_hz
    variant: str = "fp32"  # tokenizer + trunk: fp32, or int8 / bf16 if the bundle has it (pact export --int8 / --bf16)

    def __post_init__(self) -> None:
        if self.max_tokenize is None:
            object.__setattr__(self, "max_tokenize", DEFAULT_MAX_TOKENIZE.get(self.variant, 1))
        if not 0 <= self.batch_wait_ms <= 50:
            raise ValueError(f"batch_wait_ms must be in [0, 50], got {self.batch_wait_ms}")
        if min(self.max_batch, self.max_tokenize, self.threads, self.queue_size, self.robot_queue_size) < 1:
            raise ValueError("max_batch, max_tokenize, threads, queue_size and robot_queue_size must be >= 1")
        if self.session_ttl_s <= 0 or self.max_gap < 0:
            raise ValueError("session_ttl_s must be > 0 and max_gap >= 0")
        if self.max_rate_hz < 0:
            raise ValueError(f"max_rate_hz must be >= 0 (0: no limit), got {self.max_rate_hz}")


@dataclass
class PendingScan:
    """A validated scan or camera frame waiting for the tokenizer, in the model's terms."""

    scan: p.Scan | p.Image  # the message: seq, stamps
    recv_ns: int
    observation: np.ndarray  # what the tokenizer takes: ranges [num_beams] or a pair [2, num_beams], or pixels
    action: np.ndarray  # a_{t-1} as the trunk takes it: [action_dim], one-hot for discrete actions


@dataclass
class Ready:
    """A robot whose newest tokens wait for the trunk: how many new steps, and the newest scan."""

    newest: PendingScan
    new_steps: int
    batch_ns: int
    tokenized_ns: int


class BackboneCore:
    """Windows and batching around a loaded bundle (tokenizer + trunk graphs)."""

    def __init__(self, bundle: Any, config: BackboneConfig = BackboneConfig()):
        self.bundle = bundle
        self.config = config
        cfg = bundle.config
        if cfg.observation not in ("lidar", "rgb"):
            raise ValueError(f"the backbone serves LaserScan or RGB input; this bundle's is {cfg.observation!r}")
        if cfg.observation == "rgb" and cfg.action != "discrete":
            raise ValueError("image messages carry a discrete action index; this rgb bundle's actions are continuous")
        self.K, self.D, self.A = cfg.context_steps, cfg.n_embd, cfg.action_input_dim
        # The trunk's input for a scan that carries no command (NaN: the model's no-command token, if it has one).
        self.no_command = np.full(self.A, np.nan if cfg.action_none_token else 0.0, np.float32)
        self.trunk = bundle.trunk_id  # stamped on every embedding: the heads check it
        self.observation = cfg.observation
        self.image_size = cfg.image_size
        self.scan_cfg = cfg.scan
        # Any served scanner's beams, resampled onto the ones the model was trained on (nearest beam).
        self.model_layout = cfg.scan.layout() if cfg.observation == "lidar" else None
        self.pairs_scans = cfg.pairs_scans  # the tokenizer reads (s_{t-1}, s_t): each robot's previous scan is kept
        # the mapping head draws from the newest scan, the odometry head registers each step's on the one
        # before: the scans of the steps an embedding covers ride along with it
        self.sends_scan = cfg.mapping_reads_scan or cfg.odometry_registers_scans
        # A streaming trunk (cfg.trunk == "streaming") keeps a cache per robot instead of a window
        # (server/stream.py); everything else here is the same for both.
        self.streaming = cfg.trunk == "streaming"
        self.windows: dict[str, RobotSequence] = {}
        self.pending: dict[str, list[PendingScan]] = {}  # validated, not yet tokenized
        self.tokenizing: set[str] = set()  # robots with a tokenizer call in flight (one at a time each)
        self.ready: dict[str, Ready] = {}  # tokenized, waiting for the trunk
        # Windows and ``ready`` are shared by the tokenizer and trunk threads; model calls run
        # outside the lock.
        self.lock = threading.Lock()
        self.rejected: dict[str, int] = {}  # by error code
        self.batches = 0
        self.batched_robots = 0
        self.dropped_stale = 0  # scans pushed out of the window before the tokenizer got to them
        self.not_mine = 0  # messages of robots another backbone serves, dropped undecoded
        self.adapted = 0  # scans of another layout than the model's, resampled onto its beams
        self.rates = RateCheck(trained_rates(getattr(bundle, "manifest", {})))  # robots' scan rates vs the trained

    # -- input ---------------------------------------------------------------------------------

    def window(self, robot: str) -> Any:
        """The robot's window (a RobotWindow, or a RobotStream for a streaming trunk), created on
        first use (call with ``self.lock`` held)."""
        if robot not in self.windows:
            gap = self.config.max_gap
            held = (
                stream.RobotStream(self.K, max_gap=gap)
                if self.streaming
                else RobotWindow(self.K, self.D, self.A, max_gap=gap)
            )
            self.windows[robot] = held
        return self.windows[robot]

    def add_scan(self, robot: str, payload: bytes, recv_ns: int) -> p.ProtocolError | None:
        """Validate one scan and queue it for the next batch; raises ProtocolError with the reason.
        Returns a warning for a served scan whose robot's rate the model was not trained at
        (server/scan_rates.py), once per session."""
        p.check_robot_id(robot)
        scan = p.decode_scan(payload)
        layout = p.check_scan_sensor(scan, self.A)
        if not layout.same_beams(self.model_layout):
            self.adapted += 1
        ranges = resample_ranges(scan.ranges, layout, self.model_layout)
        self._queue(robot, PendingScan(scan, recv_ns, ranges, scan.action if len(scan.action) else self.no_command))
        return self.rates.observe(robot, scan.seq, scan.stamp_ns)

    def add_image(self, robot: str, payload: bytes, recv_ns: int) -> None:
        """Validate and decode one camera frame (size checked before decompressing) and queue it;
        raises ProtocolError with the reason. The action index becomes the trunk's one-hot."""
        p.check_robot_id(robot)
        image = p.decode_image(payload)
        action = self._one_hot(image.action)
        pixels = p.decode_pixels(image, self.image_size, self.image_size)
        self._queue(robot, PendingScan(image, recv_ns, pixels, action))

    def _queue(self, robot: str, pending: PendingScan) -> None:
        with self.lock:
            window = self.window(robot)
            if window.admit(pending.scan.seq, pending.scan.reset_pose):  # restarted: earlier ones are void
                self.pending.pop(robot, None)
                self.ready.pop(robot, None)
            if self.pairs_scans:  # paired on arrival: a scan dropped below as stale still was s_{t-1}
                scan = pending.observation
                pending.observation = pair_with_previous(window.previous_scan, scan)
                window.previous_scan = scan
            scans = self.pending.setdefault(robot, [])
            scans.append(pending)
            if len(scans) > self.K:  # bounded per robot: older ones would leave the window unseen
                del scans[0]
                window.dropped += 1
                self.dropped_stale += 1

    def control(self, robot: str, payload: bytes) -> None:
        p.check_robot_id(robot)
        command = p.decode_control(payload)
        if command.op == "reset":
            with self.lock:
                self.window(robot).reset()
                self.ready.pop(robot, None)
                self.pending.pop(robot, None)

    def disown(self, robot: str) -> None:
        """A message of a robot another backbone serves: counted and dropped, and the robot's
        window (held if it was served here until now) forgotten, so a robot that comes back
        later starts afresh instead of resuming a window with a hole in it."""
        self.not_mine += 1
        if robot not in self.windows:
            return
        with self.lock:
            self.pending.pop(robot, None)
            self.ready.pop(robot, None)
            if robot in self.tokenizing:  # its tokens must not land in a new window: void them
                self.windows[robot].reset()
            else:
                del self.windows[robot]

    def reject(self, code: str) -> None:
        self.rejected[code] = self.rejected.get(code, 0) + 1

    def active_robots(self, now: int) -> set[str]:
        return {r for r, w in self.windows.items() if now - w.last_seen_ns < ACTIVE_WINDOW_NS}

    def expire(self, now: int) -> list[str]:
        """Forget robots silent for ``session_ttl_s``; their next scan starts a new window."""
        ttl = int(self.config.session_ttl_s * 1e9)
        with self.lock:
            busy = set(self.pending) | set(self.ready) | self.tokenizing
            gone = [r for r, w in self.windows.items() if now - w.last_seen_ns > ttl and r not in busy]
            for robot in gone:
                del self.windows[robot]
                self.rates.forget(robot)
        return gone

    # -- one micro-batch: tokenize, then trunk ---------------------------------------------------

    def step(self, batch_ns: int) -> list[p.Embedding]:
        """Tokenize every pending scan and run the trunk for every robot with a new step."""
        self.tokenize(batch_ns)
        return self.run_trunk()

    def tokenize(self, batch_ns: int, on_ready: Callable[[], None] | None = None) -> int:
        """Tokenize every pending scan of every robot, in calls of at most ``max_tokenize`` scans
        (a robot's scans stay in one call); after each call the tokens join the robots' windows,
        those robots become ready and ``on_ready`` tells the trunk thread, so under heavy load
        the trunk starts on the first robots while the rest are tokenized. Returns the scan count."""
        total = 0
        while count := self.tokenize_chunk(batch_ns):
            total += count
            if on_ready is not None:
                on_ready()
        return total

    def _take_chunk(self) -> list[tuple[str, list[PendingScan], int]]:
        """Pop the next tokenizer call's work: robots with pending scans and no call in flight,
        up to ``max_tokenize`` scans (a robot's scans stay together), with their window epochs."""
        work, size = [], 0
        with self.lock:
            for robot in [r for r in self.pending if r not in self.tokenizing]:
                scans = self.pending[robot]
                if size and size + len(scans) > self.config.max_tokenize:
                    break
                del self.pending[robot]
                self.tokenizing.add(robot)
                work.append((robot, scans, self.window(robot).epoch))
                size += len(scans)
        return work

    def tokenize_chunk(self, batch_ns: int) -> int:
        """One tokenizer call over the next pending scans; either thread may run it (ORT releases
        the GIL, so two calls overlap), one call per robot at a time so its steps stay in order.
        Returns how many scans it tokenized (0: nothing to take)."""
        work = self._take_chunk()
        if not work:
            return 0
        try:
            tokens = self.bundle.tokenizer(np.stack([ps.observation for _, scans, _ in work for ps in scans]))
        except BaseException:
            with self.lock:
                self.tokenizing.difference_update(robot for robot, _, _ in work)
            raise
        tokenized_ns = p.now_ns()
        i = 0
        with self.lock:
            for robot, scans, epoch in work:
                self.tokenizing.discard(robot)
                window = self.window(robot)
                if window.epoch != epoch:  # reset or restarted meanwhile: these scans are void
                    i += len(scans)
                    continue
                for ps in scans:
                    window.push(ps.scan.seq, tokens[i], ps.action)
                    if self.sends_scan:
                        raw = ps.observation[-1] if self.pairs_scans else ps.observation
                        window.remember_scan(ps.scan.seq, np.asarray(raw, np.float32), self.K + 1)
                    i += 1
                previous = self.ready.get(robot)
                self.ready[robot] = Ready(
                    newest=scans[-1],
                    new_steps=len(scans) + (previous.new_steps if previous else 0),
                    batch_ns=batch_ns,
                    tokenized_ns=tokenized_ns,
                )
        return i

    def run_trunk(self) -> list[p.Embedding]:
        """One trunk call over the windows of (up to max_batch) ready robots, newest step each; a
        robot whose several scans were tokenized since its last trunk call catches up here. A
        streaming trunk: the same robots' new steps against their caches (``_run_streams``)."""
        if self.streaming:
            return self._run_streams()
        with self.lock:
            robots = list(self.ready)[: self.config.max_batch]
            if not robots:
                return []
            ready = [self.ready.pop(r) for r in robots]
            windows = [self.windows[r] for r in robots]
            state_tokens = np.stack([w.tokens for w in windows])
            actions = np.stack([w.actions for w in windows])
            held = [(w.length, list(w.seqs), w.session, w.dropped, w.origin_pose) for w in windows]
            scans = [dict(w.recent_scans) for w in windows]
        start_ns = p.now_ns()
        embeddings = self.bundle.trunk(state_tokens, actions)
        trunk_ns = p.now_ns()
        self.batches += 1
        self.batched_robots += len(robots)
        out = []
        for b, (robot, r, (length, seqs, session, dropped, origin)) in enumerate(zip(robots, ready, held, strict=True)):
            t = length - 1
            first = max(0, t - r.new_steps)
            out.append(
                self._embedding(
                    robot,
                    r,
                    (start_ns, trunk_ns, len(robots)),
                    scans[b],
                    session=session,
                    first_step=first,
                    seqs=seqs[first : t + 1],
                    states=embeddings[b, 2 * first : 2 * t + 1 : 2],
                    actions=embeddings[b, 2 * first + 1 : 2 * t : 2],
                    skipped=min(r.new_steps, length) - 1,
                    dropped=dropped,
                    origin_pose=origin,
                )
            )
        return out

    def _run_streams(self) -> list[p.Embedding]:
        """The streaming trunk's ``run_trunk``: (up to max_batch) ready robots' new steps through
        the step graph, robots with the same number of new steps in one call; each robot's cache
        is kept for its next step unless it was reset, restarted or disowned meanwhile."""
        with self.lock:
            robots = list(self.ready)[: self.config.max_batch]
            ready = [self.ready.pop(r) for r in robots]
            works = [self.windows[r].take() for r in robots]
            scans = [dict(self.windows[r].recent_scans) for r in robots]
        if not robots:
            return []
        outs = stream.run_streams(self.bundle.trunk, works)
        with self.lock:
            for robot, work, result in zip(robots, works, outs, strict=True):
                if self.windows.get(robot) is work.stream:
                    work.stream.commit(work, result)
        self.batches += len({w.new_steps for w in works})  # one call per count of new steps
        self.batched_robots += len(robots)
        embeddings = []
        for robot, r, work, result, held in zip(robots, ready, works, outs, scans, strict=True):
            first, seqs, states, actions = stream.embedding_steps(work, result)
            embeddings.append(
                self._embedding(
                    robot,
                    r,
                    (result.start_ns, result.end_ns, result.batch_size),
                    held,
                    session=work.session,
                    first_step=first,
                    seqs=seqs,
                    states=states,
                    actions=actions,
                    skipped=work.new_steps - 1,
                    dropped=work.dropped,
                    origin_pose=work.origin_pose,
                )
            )
        return embeddings

    def _embedding(
        self, robot: str, r: Ready, call: tuple[int, int, int], scans: dict[int, np.ndarray], **steps: Any
    ) -> p.Embedding:
        """The message for one robot's trunk output: ``call`` is (start, end, robots) of the
        trunk call, ``scans`` the window's remembered scans by seq (``RobotSequence.remember_scan``),
        ``steps`` the Embedding fields that say which steps it covers."""
        start_ns, trunk_ns, batch_size = call
        scan = r.newest.scan
        stamps = {
            p.STAMP_SCAN_SENT: scan.sent_ns,
            p.STAMP_BB_RECV: r.newest.recv_ns,
            p.STAMP_BB_BATCH: r.batch_ns,
            p.STAMP_BB_TOKENIZED: r.tokenized_ns,
            p.STAMP_BB_TRUNK_START: start_ns,
            p.STAMP_BB_TRUNK: trunk_ns,
        }
        return p.Embedding(
            robot=robot,
            seq=scan.seq,
            stamp_ns=scan.stamp_ns,
            batch_size=batch_size,
            stamps=stamps,
            trunk=self.trunk,
            scans=self._scans_sent(scans, steps["seqs"]),
            **steps,
        )

    def _scans_sent(self, held: dict[int, np.ndarray], seqs: list[int]) -> np.ndarray | None:
        """The covered steps' scans [len(seqs), num_beams] (model layout) where a head reads them;
        None otherwise, or when the window was reset while the trunk ran (its steps are void)."""
        if not self.sends_scan or any(seq not in held for seq in seqs):
            return None
        return np.stack([held[seq] for seq in seqs])

    # -- /predict ------------------------------------------------------------------------------

    def predict(self, payload: bytes) -> p.Embedding:
        """Embeddings of a whole window sent at once (no session): every step's X(s), X(a)."""
        observations, applied = self._image_window(payload) if self.observation == "rgb" else self._scan_window(payload)
        steps = len(observations)
        if steps > self.K:
            raise p.ProtocolError("bad_shape", f"predict window has {steps} steps; the model's window is K={self.K}")
        tokens = self.bundle.tokenizer(tokenizer_inputs(observations, self.pairs_scans))
        states, actions = self._whole_window(tokens, applied)
        return p.Embedding(
            robot="",
            seq=steps - 1,
            stamp_ns=p.now_ns(),
            session=0,
            first_step=0,
            seqs=list(range(steps)),
            states=states,
            actions=actions,
            trunk=self.trunk,
            scans=np.asarray(observations, np.float32) if self.sends_scan else None,
        )

    def _whole_window(self, state_tokens: np.ndarray, applied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """X(s) of every step and X(a) of all but the last, for steps [n, D] with ``applied``
        [n, A] (each step's a_{t-1}, as scans carry it) from the window's start: a padded window
        through the window trunk, or one call from an empty cache through a streaming trunk."""
        if self.streaming:
            return stream.run_segment(self.bundle.trunk, state_tokens, applied)
        steps = len(state_tokens)
        tokens = np.zeros((1, self.K, self.D), np.float32)
        actions = np.zeros((1, self.K, self.A), np.float32)
        tokens[0, :steps] = state_tokens
        actions[0, : steps - 1] = applied[1:]  # step t carries a_{t-1}
        embeddings = self.bundle.trunk(tokens, actions)[0]
        t = steps - 1
        return embeddings[0 : 2 * t + 1 : 2], embeddings[1 : 2 * t : 2]

    def _scan_window(self, payload: bytes) -> tuple[np.ndarray, np.ndarray]:
        request = p.decode_predict_request(payload)
        beams = request.ranges.shape[1]
        if beams != self.scan_cfg.num_beams:
            raise p.ProtocolError(
                "beam_count", f"predict window has {beams} beams; the model expects {self.scan_cfg.num_beams}"
            )
        width = request.actions.shape[1]
        if width not in (0, self.A):
            raise p.ProtocolError("bad_shape", f"predict actions have {width} values; need {self.A} (or none: 0)")
        if width == 0:
            return request.ranges, np.tile(self.no_command, (len(request.actions), 1))
        return request.ranges, np.where(np.isnan(request.actions), self.no_command, request.actions)

    def _image_window(self, payload: bytes) -> tuple[np.ndarray, np.ndarray]:
        frames = p.decode_image_predict_request(payload).frames
        if len(frames) > self.K:  # before decoding any of them
            raise p.ProtocolError(
                "bad_shape", f"predict window has {len(frames)} steps; the model's window is K={self.K}"
            )
        pixels = np.stack([p.decode_pixels(f, self.image_size, self.image_size) for f in frames])
        return pixels, np.stack([self._one_hot(f.action) for f in frames])

    def _one_hot(self, index: int | None) -> np.ndarray:
        """The trunk's action input for a discrete action index (zeros for none); bad_field when
        the index is not one of the model's actions."""
        action = np.zeros(self.A, np.float32)
        if index is not None:
            if not 0 <= index < self.A:
                raise p.ProtocolError("bad_field", f"action index {index} is not below {self.A} actions")
            action[index] = 1.0
        return action


# ----------------------------------------------------------------------------------------------
# The Zenoh process.


def run_backbone(
    bundle_path: Path,
    zenoh_options: Any,
    config: BackboneConfig,
    stop: threading.Event,
    model: p.ModelRef | None = None,
) -> None:
    """Serve until ``stop`` is set: subscribe, batch, publish embeddings, answer queries.
    ``model``: this is that version of a model repository, and follows its assignment."""
    from export.bundle import check_model_ref, load_bundle
    from server import metrics as m
    from server.process import enqueue_queries, enqueue_samples, instance_id
    from server.transport import close_and_exit, open_session

    bundle = load_bundle(
        bundle_path, graphs=["tokenizer", "trunk"], intra_op_threads=config.threads, variant=config.variant
    )
    check_model_ref(bundle, model)
    core = BackboneCore(bundle, config)
    digest = bundle.manifest_sha256
    warm_up(core)
    # Move the start-up objects (modules, ORT and Zenoh bindings) out of the collector's sight: a
    # full collection over them is a pause of milliseconds in whichever scan's path it falls.
    gc.freeze()
    me = instance_id("backbone", model)
    members = Members(me, follows=model is not None)
    q = FairQueue(config.queue_size, config.robot_queue_size, input_flow)
    session = open_session(zenoh_options)
    try:
        if model is not None:
            follow_assignment(session, members)
        intake = BackboneIntake(core, members)
        # One input kind per bundle: LaserScans for lidar, camera frames for rgb.
        inputs = p.IMAGE_SUBSCRIPTION if core.observation == "rgb" else p.SCAN_SUBSCRIPTION
        session.declare_subscriber(inputs, enqueue_samples(q, "image" if core.observation == "rgb" else "scan"))
        session.declare_subscriber(p.CONTROL_SUBSCRIPTION, enqueue_samples(q, "control"))
        session.declare_queryable(p.BACKBONE_PREDICT_KEY, enqueue_queries(q, "predict"))
        session.declare_queryable(p.BACKBONE_MODEL_KEY, enqueue_queries(q, "model"))
        session.liveliness().declare_subscriber(p.liveliness_selector("backbone"), members.watcher(), history=True)
        token = session.liveliness().declare_token(p.liveliness_key("backbone", me))
        members.join()
        log.info(
            "backbone %s serving %s (%s, K=%d, D=%d) on %s", me, bundle_path, config.variant, core.K, core.D, inputs
        )

        def handle(item: tuple) -> None:
            kind, key_or_query, payload, recv_ns = item
            if kind in ("predict", "model"):
                answer_query(core, kind, key_or_query, payload)
                return
            robot = input_flow(item)
            error = intake.take(kind, robot, payload, recv_ns)
            reply_key = p.error_reply_key(robot)
            if error is not None and reply_key is not None:  # a plain put: bad senders may use any number of ids
                session.put(reply_key, p.encode_error(error))

        trunk_wanted = threading.Event()
        trunk = threading.Thread(
            target=trunk_loop, args=(core, members, session, trunk_wanted, stop), name="trunk", daemon=True
        )
        trunk.start()
        last_expiry = p.now_ns()
        while not stop.is_set():
            try:
                first = q.get(timeout=0.1)
            except queue.Empty:
                first = None
            if first is not None:
                handle(first)
                collect_batch(core, q, handle, first[3])
            if core.pending:
                core.tokenize(p.now_ns(), on_ready=trunk_wanted.set)
            now = p.now_ns()
            if now - last_expiry > 1e9:
                last_expiry = now
                for robot in core.expire(now):
                    log.info("robot %s silent for %.1f s: session expired", robot, config.session_ttl_s)
                intake.forget_idle(now)
                if getattr(q, "dropped", 0):
                    log.warning("input queue full: %d messages dropped so far", q.dropped)
                m.publish_counters(session, "backbone", me, digest, counters(core, q))
        trunk.join(timeout=5)
        token.undeclare()
    finally:
        close_and_exit(session)


class BackboneIntake:
    """What the intake thread does with one robot's scan, frame or control message (no Zenoh):
    a robot another backbone serves is dropped undecoded, one over its rate is refused before
    decoding (server/admission.py), the rest are validated into the core. A refusal is counted
    always, logged once per robot and reason, and answered only within the robot's rate, so a
    robot spraying garbage gets a bounded number of replies and the log a bounded number of lines."""

    MAX_LOGGED = 10_000  # (robot, reason) pairs remembered as logged; senders may invent any number of ids

    def __init__(self, core: BackboneCore, members: Members):
        rate = core.config.max_rate_hz
        self.core, self.members = core, members
        self.inflow = Admission(rate, burst=rate)
        # A robot within its rate gets a reason for every bad message; a flood gets that many at most.
        self.error_replies = Admission(rate, burst=rate)
        self.too_fast = p.ProtocolError("rate_limited", f"over {rate:g} messages/s from one robot")
        self.logged: set[tuple[str, str]] = set()

    def take(self, kind: str, robot: str, payload: bytes, recv_ns: int) -> p.ErrorMsg | None:
        """Take one message (``kind``: scan, image or control) of ``robot``; returns the error to
        send the robot, or None (taken, dropped as not ours, or refused past its reply rate)."""
        if not self.members.owns(robot, self.members.live(), recv_ns, self.switch_stamp(robot, kind, payload, recv_ns)):
            self.core.disown(robot)
            return None
        if kind != "control" and not self.inflow.admit(robot, recv_ns):
            return self.refuse(robot, self.too_fast)
        try:
            if kind == "scan":
                warning = self.core.add_scan(robot, payload, recv_ns)
                if warning is not None:
                    return self.warn(robot, warning)
            elif kind == "image":  # decoded here on the intake thread, never on Zenoh's
                self.core.add_image(robot, payload, recv_ns)
            else:
                self.core.control(robot, payload)
        except p.ProtocolError as err:
            return self.refuse(robot, err)
        return None

    def switch_stamp(self, robot: str, kind: str, payload: bytes, recv_ns: int) -> int:
        """Where a message falls against a change of model version: at its scan's stamp while the
        robot is changing versions (read without decoding the rest), else on arrival."""
        if kind == "control" or self.members.settled(robot):
            return recv_ns
        stamp = p.peek_stamp_ns(payload, p.MAX_IMAGE_BYTES)
        return recv_ns if stamp is None else p.switch_stamp(stamp, recv_ns)

    def refuse(self, robot: str, err: p.ProtocolError) -> p.ErrorMsg | None:
        """Count a rejection and log its first of this robot and reason; the reply, if due."""
        self.core.reject(err.code)
        if len(self.logged) > self.MAX_LOGGED:
            self.logged.clear()
        if (robot, err.code) not in self.logged:
            self.logged.add((robot, err.code))
            log.warning("rejected message from %r: %s", robot, err)
        if not self.error_replies.admit(robot, p.now_ns()):
            return None
        return p.ErrorMsg(robot, err.code, err.reason, "backbone", None)

    def warn(self, robot: str, warning: p.ProtocolError) -> p.ErrorMsg | None:
        """A served message's caveat (``untrained_rate``): logged, and told the robot within its
        reply rate; not a rejection, so not counted as one."""
        log.warning("robot %r: %s", robot, warning)
        if not self.error_replies.admit(robot, p.now_ns()):
            return None
        return p.ErrorMsg(robot, warning.code, warning.reason, "backbone", None)

    def forget_idle(self, now_ns: int) -> None:
        """Drop the rate buckets of robots gone quiet (senders inventing ids must not grow them)."""
        self.inflow.forget_idle(now_ns)
        self.error_replies.forget_idle(now_ns)


def counters(core: BackboneCore, q: FairQueue) -> dict[str, dict[str, int]]:
    """The backbone's totals by metric name (:mod:`server.metrics`)."""
    from server import metrics as m

    return {
        m.REJECTED: dict(core.rejected),
        m.DROPPED: {"stale": core.dropped_stale, "queue_full": getattr(q, "dropped", 0), "not_mine": core.not_mine},
        m.TRUNK_CALLS: {"": core.batches},
        m.TRUNK_ROBOT_STEPS: {"": core.batched_robots},
        m.RESAMPLED: {"": core.adapted},
    }


def trunk_loop(
    core: BackboneCore, members: Members, session: Any, wanted: threading.Event, stop: threading.Event
) -> None:
    """The trunk thread: runs while the intake thread tokenizes the next scans (ORT releases the
    GIL), so with many robots the two stages overlap on two cores; publishes the embeddings of
    the robots this backbone still owns (one whose ownership moved during the call is not), and
    reports its stages to the monitor."""
    from server.stages import StageRecorder, publish_stages

    out = EmbeddingPublisher(session, members)
    recorder = StageRecorder("backbone", members.me)
    while not stop.is_set():
        if not wanted.wait(timeout=0.1):
            out.forget([r for r in out.robots if r not in core.windows])  # expired robots
            publish_stages(session, recorder, p.now_ns())
            continue
        wanted.clear()
        while True:
            embeddings = core.run_trunk()
            for emb in out.publish(embeddings):
                recorder.embedding(emb)
            publish_stages(session, recorder, p.now_ns())
            # No trunk work: help the intake thread with the tokenizer backlog, one call at a time,
            # so a robot that becomes ready waits at most one tokenizer call for the trunk.
            if not embeddings and not (core.config.trunk_tokenizes and core.tokenize_chunk(p.now_ns())):
                break


class EmbeddingPublisher:
    """A trunk call's embeddings out: one message for all its robots on
    ``pact/service/embeddings/<backbone>`` (the heads' input: one delivery per call, not per
    robot), and each robot's own ``pact/<robot>/embedding`` only while someone subscribes to it
    (a tool, a test), so the encoding is not paid for nobody."""

    def __init__(self, session: Any, members: Members):
        from server.transport import declare_fast_publisher

        self.session, self.members = session, members
        self.batch = declare_fast_publisher(session, p.embedding_batch_key(members.me))
        self.robots: dict[str, Any] = {}  # robot -> its OnDemandPublisher, kept: a new one's first put is slow

    def publish(self, embeddings: list[p.Embedding]) -> list[p.Embedding]:
        """Publish the embeddings of the robots this backbone still owns; returns them."""
        from server.transport import OnDemandPublisher

        live, now = self.members.live(), p.now_ns()
        mine = [e for e in embeddings if self.members.owns(e.robot, live, now, embedding_switch_stamp(e))]
        if not mine:
            return []
        published = p.now_ns()
        for e in mine:
            e.backbone = self.members.me
            e.stamps[p.STAMP_BB_PUB] = published
        self.batch.put(p.encode_embedding_batch(mine))
        for e in mine:
            if e.robot not in self.robots:
                self.robots[e.robot] = OnDemandPublisher(self.session, p.embedding_key(e.robot))
            if self.robots[e.robot].wanted():
                self.robots[e.robot].put(p.encode_embedding(e))
        return mine

    def forget(self, robots: list[str]) -> None:
        for robot in robots:
            self.robots.pop(robot).undeclare()


def embedding_switch_stamp(e: p.Embedding) -> int:
    """Where an embedding's scan falls against a change of model version (as its scan did)."""
    return p.switch_stamp(e.stamp_ns, e.stamps[p.STAMP_BB_RECV])


def input_flow(item: tuple) -> str:
    """The intake queue's flow of an input: the robot of a scan, image or control (the chunk of
    its key, as it arrived); a query kind's own flow for the queries."""
    kind, key = item[0], item[1]
    return key.split("/")[1] if kind in ("scan", "image", "control") else f"query:{kind}"


def collect_batch(core: BackboneCore, q: FairQueue, handle: Any, first_ns: int) -> None:
    """Take what is queued; then wait (bounded) only while an active robot has nothing pending."""
    deadline = first_ns + int(core.config.batch_wait_ms * 1e6)
    while True:
        try:
            handle(q.get_nowait())
            continue
        except queue.Empty:
            pass
        now = p.now_ns()
        if not batch_waits_for(core, now, deadline):
            return
        try:
            handle(q.get(timeout=(deadline - now) / 1e9))
        except queue.Empty:
            return


def batch_waits_for(core: BackboneCore, now_ns: int, deadline_ns: int) -> set[str]:
    """The robots a micro-batch still waits for: those active (a scan within the last second)
    with nothing pending yet; none once the deadline passed or the batch is full, so a robot
    that is the only active one is never held back."""
    if now_ns >= deadline_ns or len(core.pending) >= core.config.max_batch:
        return set()
    return core.active_robots(now_ns) - set(core.pending)


def answer_query(core: BackboneCore, kind: str, query: Any, payload: bytes) -> None:
    try:
        if kind == "model":
            query.reply(p.BACKBONE_MODEL_KEY, p.encode_status({"manifest": core.bundle.manifest}))
        else:
            query.reply(p.BACKBONE_PREDICT_KEY, p.encode_embedding(core.predict(payload)))
    except p.ProtocolError as err:
        core.reject(err.code)
        query.reply_err(p.encode_reply_error(err.code, err.reason))
    finally:
        query.drop()


def warm_up(core: BackboneCore) -> None:
    """Run both graphs once per batch size up to 4, so the first robots do not pay ORT's first-call
    cost (a streaming trunk: its step graph, server/stream.py)."""
    for batch in (1, 2, 4):
        core.bundle.tokenizer(np.ones(core.bundle.tokenizer.spec.inputs[0].concrete_shape(batch), np.float32))
        if not core.streaming:
            core.bundle.trunk(
                np.zeros((batch, core.K, core.D), np.float32), np.zeros((batch, core.K, core.A), np.float32)
            )
    if core.streaming:
        stream.warm_up_steps(core.bundle.trunk, core.D, core.A, core.K)
