"""A robot's rolling window of state tokens and actions, and the rules for its sequence numbers.

Layout (ARCHITECTURE.md): step i of the window holds the state token of scan i and a_i, the
action applied after scan i, which arrives with scan i+1. A window shorter than K starts at
position 0 and is padded at the end; the newest step's action slot is zeros. Once K steps are
held, each new scan drops the oldest step (the trunk recomputes the whole window: positions are
absolute within it, so there is no KV cache to keep).

Sequence rules, applied to each scan in arrival order:
- first scan (or after reset/expiry): starts a new window at step 0; its action is ignored
  (the step it follows is not in the window);
- a scan carrying ``reset_pose``: the window restarts with it, whatever its ``seq``, and the
  window remembers the pose as the odometry origin of the new session;
- ``seq == last + 1``: the next step;
- a gap of up to ``max_gap`` missing scans: the next step anyway (counted in ``gaps``); the
  model sees consecutive steps where time jumped a little;
- a larger gap: the window restarts (the old steps are too far in the past to be context);
- ``seq == 0`` after higher numbers: the robot restarted, the window restarts;
- any other ``seq <= last``: a duplicate or reordered scan, rejected as ``stale_seq``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from server.protocol import ProtocolError, now_ns


@dataclass(kw_only=True)
class RobotSequence:
    """One robot's sequence state and counters: the rules above, whatever the trunk keeps of
    its past (a K-step window here, a key/value cache in server/stream.py). Subclasses forget
    what they hold in ``_forget``; a new ``session`` id is theirs to set on the first step."""

    max_gap: int = 3
    session: int = 0
    last_seq: int | None = None
    last_seen_ns: int = 0
    gaps: int = 0
    restarts: int = 0
    dropped: int = 0
    epoch: int = 0  # counts resets, so tokens of scans admitted before one are not pushed after it
    origin_pose: tuple[float, float, float] | None = None  # set by a reset scan, for odometry
    previous_scan: np.ndarray | None = None  # a scan-pair tokenizer's s_{t-1}: the last scan admitted
    # (seq, scan) of the newest steps pushed, where the heads read the scans themselves
    recent_scans: list[tuple[int, np.ndarray]] = field(default_factory=list)

    def _forget(self) -> None:
        """Drop the held steps (a reset); the subclass's part of ``reset``."""

    def reset(self, origin_pose: tuple[float, float, float] | None = None) -> None:
        """Forget the steps; the next scan starts a new window (a new ``session`` id) whose
        odometry origin is ``origin_pose`` (None: odometry carries on from where it was)."""
        self.origin_pose = origin_pose
        self.last_seq = None
        self.previous_scan = None
        self.recent_scans.clear()
        self.session = 0
        self.epoch += 1
        self._forget()

    def admit(self, seq: int, reset_pose: tuple[float, float, float] | None = None) -> bool:
        """Apply the sequence rules to a scan before it is tokenized; raises ``stale_seq``.

        Returns True when the window restarted (scans admitted before it no longer belong).
        """
        last, restarted = self.last_seq, False
        if reset_pose is not None:
            self.reset(reset_pose)
            restarted = True
        elif last is not None:
            if (seq == 0 and last > 0) or seq > last + 1 + self.max_gap:
                self.reset()
                self.restarts += 1
                restarted = True
            elif seq <= last:
                raise ProtocolError("stale_seq", f"scan seq {seq} is not after the last one ({last})")
            elif seq > last + 1:
                self.gaps += 1
        self.last_seq = seq
        self.last_seen_ns = now_ns()
        return restarted

    def remember_scan(self, seq: int, scan: np.ndarray, keep: int) -> None:
        """Keep step ``seq``'s scan beside its token (the newest ``keep`` of them): an embedding
        carries the scans of the steps it covers to heads that read them."""
        self.recent_scans.append((seq, scan))
        del self.recent_scans[:-keep]


@dataclass
class RobotWindow(RobotSequence):
    """The last K state tokens and actions of one robot, plus its counters."""

    context_steps: int
    n_embd: int
    action_dim: int
    length: int = 0  # steps held (0..K)
    tokens: np.ndarray = field(init=False)
    actions: np.ndarray = field(init=False)
    seqs: list[int] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.tokens = np.zeros((self.context_steps, self.n_embd), np.float32)
        self.actions = np.zeros((self.context_steps, self.action_dim), np.float32)

    def _forget(self) -> None:
        self.length = 0
        self.seqs.clear()
        self.tokens[:] = 0
        self.actions[:] = 0

    def push(self, seq: int, token: np.ndarray, action: np.ndarray) -> None:
        """Append scan ``seq``'s token; ``action`` (a_{t-1}) fills the previous step's slot."""
        if self.length == 0:
            self.session = now_ns()  # unique across backbone restarts, so heads see a new window
        elif self.length == self.context_steps:
            self.tokens[:-1] = self.tokens[1:]
            self.actions[:-1] = self.actions[1:]
            del self.seqs[0]
            self.length -= 1
        if self.length > 0:
            self.actions[self.length - 1] = action
        self.tokens[self.length] = token
        self.actions[self.length] = 0.0
        self.seqs.append(seq)
        self.length += 1
