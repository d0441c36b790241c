"""A robot's state for a streaming trunk (``trunk: "streaming"``): its key/value cache instead
of a K-step window, and the trunk calls over such caches.

A streaming trunk computes each token once, against the cache of the last W - 1 tokens of the
same robot (model/modeling_pact.py, StreamingTrunk), so a served step feeds only its two new
tokens (a_{t-1}, s_t) and gets X(s_t), X(a_{t-1}) and the cache after them. The sequence rules
(reset, gaps, restarts, stale scans) are :class:`server.window.RobotSequence`'s, unchanged: a
restart is an empty cache, a tolerated gap is the next step.

What the heads get means what it means for the window trunk (server/protocol/embedding.py):
the newest steps' X(s) with the one before them, and the X(a) between them. A token's embedding
is final once computed, so the X(s) of the step before is the one emitted with it, kept here
(``last_state``), not recomputed. ``first_step`` counts steps since the session started (there
is no window to index).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from export.spec import empty_cache
from server.protocol import now_ns
from server.window import RobotSequence

Cache = tuple[np.ndarray, np.ndarray, np.ndarray]  # one robot's kv [L, 2, H, M, hd], mask [M], position []


@dataclass
class StreamWork:
    """One robot's new steps taken for a trunk call, with what the call and its embedding need
    of the stream as it was when they were taken (a reset during the call must not mix in)."""

    stream: RobotStream
    epoch: int
    tokens: np.ndarray  # [T, D] the new steps' state tokens
    prev_actions: np.ndarray  # [T, A] each new step's a_{t-1}
    seqs: list[int]  # the new steps' scan sequence numbers
    cache: Cache | None  # None: empty (the session's first step is among the new ones)
    last_state: np.ndarray | None  # X(s) of the step before the new ones
    last_seq: int
    steps: int  # steps through the trunk in this session before these
    session: int
    dropped: int
    origin_pose: tuple[float, float, float] | None

    @property
    def new_steps(self) -> int:
        return len(self.seqs)


@dataclass
class StreamOut:
    """A trunk call's result for one robot: X(s) and X(a_{t-1}) of each new step, the cache after."""

    states: np.ndarray  # [T, D]
    actions: np.ndarray  # [T, D]
    cache: Cache
    start_ns: int
    end_ns: int
    batch_size: int


@dataclass
class RobotStream(RobotSequence):
    """One robot's streaming-trunk state: the cache after its last trunk call, the tokenized
    steps waiting for the next one (at most ``context_steps``: older ones are dropped unseen,
    as a window drops what slides out of it), and the newest X(s) emitted."""

    context_steps: int
    steps: int = 0  # steps through the trunk since the session started
    cache: Cache | None = None
    last_state: np.ndarray | None = None
    emitted_seq: int = -1  # seq of the step whose X(s) is ``last_state``
    new_tokens: list[np.ndarray] = field(default_factory=list)
    new_actions: list[np.ndarray] = field(default_factory=list)
    new_seqs: list[int] = field(default_factory=list)

    def _forget(self) -> None:
        self.steps, self.cache, self.last_state, self.emitted_seq = 0, None, None, -1
        self.new_tokens.clear()
        self.new_actions.clear()
        self.new_seqs.clear()

    def push(self, seq: int, token: np.ndarray, action: np.ndarray) -> None:
        """Queue scan ``seq``'s token with ``action`` (a_{t-1}, ignored by the graph when the
        cache is empty) for the next trunk call."""
        if self.steps == 0 and not self.new_seqs:
            self.session = now_ns()  # unique across backbone restarts, so heads see a new session
        if len(self.new_seqs) == self.context_steps:
            del self.new_tokens[0], self.new_actions[0], self.new_seqs[0]
            self.dropped += 1
        self.new_tokens.append(token)
        self.new_actions.append(action)
        self.new_seqs.append(seq)

    def take(self) -> StreamWork:
        """Pop the waiting steps for a trunk call (call with the backbone's lock held)."""
        work = StreamWork(
            stream=self,
            epoch=self.epoch,
            tokens=np.stack(self.new_tokens),
            prev_actions=np.stack(self.new_actions),
            seqs=list(self.new_seqs),
            cache=self.cache,
            last_state=self.last_state,
            last_seq=self.emitted_seq,
            steps=self.steps,
            session=self.session,
            dropped=self.dropped,
            origin_pose=self.origin_pose,
        )
        self.new_tokens.clear()
        self.new_actions.clear()
        self.new_seqs.clear()
        return work

    def commit(self, work: StreamWork, out: StreamOut) -> None:
        """Keep the call's cache and newest X(s), unless the stream was reset meanwhile (call
        with the backbone's lock held): the cache then belongs to a session that has ended."""
        if work.epoch != self.epoch:
            return
        self.cache = out.cache
        self.last_state = out.states[-1]
        self.emitted_seq = work.seqs[-1]
        self.steps = work.steps + work.new_steps


def run_streams(trunk: Any, works: Sequence[StreamWork]) -> list[StreamOut]:
    """Trunk calls over the robots' new steps: one call per count of new steps (usually all
    robots have one), as the graph takes [B, T] with one T. Returns one result per work, in order."""
    groups: dict[int, list[int]] = {}
    for i, w in enumerate(works):
        groups.setdefault(w.new_steps, []).append(i)
    outs: list[StreamOut | None] = [None] * len(works)
    for members in groups.values():
        group = [works[i] for i in members]
        start = now_ns()
        states, actions, kv, mask, position = trunk.run(
            np.stack([w.tokens for w in group]),
            np.stack([w.prev_actions for w in group]),
            *_batched_cache(trunk, group),
        )
        end = now_ns()
        for b, i in enumerate(members):  # views into the call's outputs: no per-robot copy
            outs[i] = StreamOut(states[b], actions[b], (kv[b], mask[b], position[b]), start, end, len(group))
    return [o for o in outs if o is not None]


def _batched_cache(trunk: Any, group: Sequence[StreamWork]) -> list[np.ndarray]:
    """The group's caches as the graph's batched inputs (empty ones as zeros)."""
    if all(w.cache is None for w in group):
        return empty_cache(trunk.spec, len(group))
    if len(group) == 1:
        return [x[None] for x in group[0].cache]  # type: ignore[index]
    empty = empty_cache(trunk.spec, 1)
    caches = [w.cache if w.cache is not None else [x[0] for x in empty] for w in group]
    return [np.stack(parts) for parts in zip(*caches, strict=True)]


def embedding_steps(work: StreamWork, out: StreamOut) -> tuple[int, list[int], np.ndarray, np.ndarray]:
    """(first_step, seqs, states, actions) of the embedding for these new steps, as the window
    trunk lays them out: the step before the new ones (its kept X(s)) when the session has one,
    then the new steps; one X(a) between each two. In a session's first call the first X(a) is
    of no action (there was none before the first scan) and is left out."""
    if work.last_state is None:
        return 0, list(work.seqs), out.states, out.actions[1:]
    states = np.concatenate([work.last_state[None], out.states])
    return work.steps - 1, [work.last_seq, *work.seqs], states, out.actions


def run_segment(trunk: Any, tokens: np.ndarray, carried: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A whole segment from an empty cache in one call (/predict): tokens [n, D] and ``carried``
    [n, A] (each step's a_{t-1}, as its scan carries it; the first is ignored) -> X(s) of every
    step [n, D] and X(a) of all but the last [n - 1, D]."""
    states, actions, *_ = trunk.run(tokens[None], carried[None], *empty_cache(trunk.spec, 1))
    return states[0], actions[0, 1:]


def warm_up_steps(trunk: Any, n_embd: int, action_dim: int, context_steps: int) -> None:
    """Run the step graph once per batch size up to 4 (one new step each, from a real-looking
    non-empty cache as well as an empty one) and once for a whole window, so neither the first
    robots nor the first /predict pay ONNX Runtime's first-call cost."""
    for batch, steps in ((1, 1), (2, 1), (4, 1), (1, context_steps)):
        tokens = np.zeros((batch, steps, n_embd), np.float32)
        actions = np.zeros((batch, steps, action_dim), np.float32)
        _, _, *cache = trunk.run(tokens, actions, *empty_cache(trunk.spec, batch))
        trunk.run(tokens, actions, *cache)
