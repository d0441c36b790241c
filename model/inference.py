"""In-process inference for one robot, step by step: the small public surface a script, a
notebook or an evaluation loop drives a PACT model through, without the serving stack.

    policy = PactPolicy.from_checkpoint("model/default")
    policy.reset()                               # a new trajectory
    out = policy.step(scan)                      # first step: nothing applied before it
    out = policy.step(scan, applied=out.action)  # then: the action the robot really applied

``step(observation, applied)`` takes what a served scan carries: the newest observation and the
action applied after the previous one (``a_{t-1}``; steering in rad, or a discrete action's
index). The causal window of the last K steps is kept inside: each observation is tokenized once
(``retokenize=True``: the whole window every step, the paper's reference deployment that the
load test's baseline measures), the trunk runs over the window, and the heads read the newest
state token; its own action slot is a placeholder, which causality keeps unseen. A streaming
trunk (``trunk: streaming``) keeps its key/value cache instead and runs only the new steps.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.modeling_pact import HEAD_NAMES, PactModel, StreamingTrunk
from model.observations import pair_with_previous
from model.scan_memory import CellGeometry, ScanMemory


@dataclass(frozen=True)
class StepOutputs:
    """What the heads say at the newest step t (None: that head was not asked for)."""

    action: np.ndarray | None  # [A]: steering in rad, or one logit per discrete action
    pose_delta: np.ndarray | None  # [3]: (dx, dy, dtheta) of s_t in the frame of s_{t-1}; None at t = 0
    map_logits: np.ndarray | None  # [map_size, map_size]: robot-centred occupancy logits


class PactPolicy:
    """One robot's PACT model and causal window; ``heads`` are the heads ``step`` reads."""

    def __init__(self, model: PactModel, heads: Iterable[str] = HEAD_NAMES, retokenize: bool = False):
        self.model = model.eval()
        self.heads = tuple(heads)
        unknown = sorted(set(self.heads) - set(HEAD_NAMES))
        if unknown:
            raise ValueError(f"unknown head(s) {', '.join(unknown)}; heads are {', '.join(HEAD_NAMES)}")
        self.streaming = isinstance(model.trunk, StreamingTrunk)
        if retokenize and self.streaming:
            raise ValueError("retokenize re-runs a window; a streaming trunk keeps a cache instead")
        self.retokenize = retokenize
        k = model.cfg.context_steps
        self._window: deque[torch.Tensor] = deque(maxlen=k)  # tokens, or observations with retokenize
        self._actions: deque[torch.Tensor] = deque(maxlen=k)
        self._stream = StreamState(model.trunk) if self.streaming else None
        self._previous_scan: np.ndarray | None = None  # the scan-pair tokenizer's s_{t-1}
        self._newest_scan: torch.Tensor | None = None  # what a mapping head that reads the scan draws from
        self._scan_before: torch.Tensor | None = None  # the step before's: a registering odometry head's scan t-1
        memory = model.cfg.mapping_memory_scans if "mapping" in self.heads else 0
        self._memory = ScanMemory(memory) if memory else None  # the map's earlier scans (model/scan_memory.py)
        self._cells = CellGeometry(model.cfg.scan, model.cfg.map_size, model.cfg.map_extent_m) if memory else None
        self._steps = 0  # observed since reset: the memory's sequence numbers

    @classmethod
    def from_checkpoint(cls, run_dir: str | Path, **options) -> PactPolicy:
        """A policy over the model of a run directory (config.json + model.safetensors)."""
        from model.checkpoint import load_checkpoint

        return cls(load_checkpoint(run_dir)[0], **options)

    @property
    def steps_in_window(self) -> int:
        """How many steps the context holds now (at most K; a streaming trunk: steps in its cache's reach)."""
        if self._stream is not None:
            return min(self._stream.steps, self.model.cfg.context_steps)
        return len(self._window)

    def reset(self) -> None:
        """Forget the context: the next step starts a new trajectory."""
        self._window.clear()
        self._actions.clear()
        self._previous_scan = self._newest_scan = self._scan_before = None
        self._steps = 0
        if self._memory is not None:
            self._memory = ScanMemory(self.model.cfg.mapping_memory_scans)
        if self._stream is not None:
            self._stream = StreamState(self.model.trunk)

    @torch.no_grad()
    def observe(self, observation: np.ndarray, applied: float | int | np.ndarray | None = None) -> None:
        """Add a step to the window without reading the heads (a backlog nobody waits for)."""
        self._steps += 1
        if self.model.cfg.observation == "lidar":
            self._scan_before = self._newest_scan
            self._newest_scan = torch.as_tensor(np.asarray(observation, dtype=np.float32))
        if self._stream is not None:
            self._stream.observe(self._tokenize(observation), None if applied is None else self._action_input(applied))
            return
        if self._actions and applied is not None:
            self._actions[-1] = self._action_input(applied)
        self._window.append(self._observation(observation) if self.retokenize else self._tokenize(observation))
        self._actions.append(torch.zeros(self.model.cfg.action_input_dim))

    def _observation(self, observation: np.ndarray) -> torch.Tensor:
        """The newest observation as the tokenizer reads it (called once per step): a scan-pair
        tokenizer's (s_{t-1}, s_t), the first scan of a trajectory paired with itself."""
        if self.model.cfg.observation == "rgb":
            return torch.as_tensor(np.asarray(observation))  # frames stay uint8
        scan = np.asarray(observation, dtype=np.float32)
        if not self.model.cfg.pairs_scans:
            return torch.from_numpy(scan)
        pair = pair_with_previous(self._previous_scan, scan)
        self._previous_scan = scan
        return torch.from_numpy(pair)

    def _tokenize(self, observation: np.ndarray) -> torch.Tensor:
        return self.model.state_tokenizer(self._observation(observation)[None])[0]

    @torch.no_grad()
    def outputs(self) -> StepOutputs:
        """The heads at the newest step of the window (a streaming trunk: of the stream)."""
        if self._stream is not None:
            state, prev_state, prev_action = self._stream.advance()
        else:
            window = torch.stack(list(self._window))
            tokens = self.model.state_tokenizer(window) if self.retokenize else window
            xs, xa = self.model.split(self.model.trunk(tokens[None], torch.stack(list(self._actions))[None]))
            state, prev_state, prev_action = xs[:, -1], xs[:, -2:-1].flatten(0, 1), xa[:, -2:-1].flatten(0, 1)
        heads = self.model.heads
        action = heads["policy"](state)[0].numpy() if "policy" in self.heads else None
        pose = None
        if ("odometry" in self.heads or self._memory is not None) and len(prev_state):
            pair = (self._scan_before[None], self._newest_scan[None]) if heads["odometry"].reads_scan else ()
            pose = heads["odometry"](prev_state, prev_action, state, *pair)[0].numpy()
        mapping = None
        if "mapping" in self.heads:
            scan = (self._newest_scan[None],) if heads["mapping"].reads_scan else ()
            mapping = heads["mapping"](state, *scan)[0].numpy()
            if self._memory is not None:  # a step observed without outputs is a gap: the memory starts again
                placed = pose is not None and self._memory.last_seq == self._steps - 1
                self._memory.add(self._steps, self._cells.points(self._newest_scan.numpy()), pose if placed else None)
                mapping = mapping + self._memory.evidence(self._cells)
        return StepOutputs(action, pose if "odometry" in self.heads else None, mapping)

    def step(self, observation: np.ndarray, applied: float | int | np.ndarray | None = None) -> StepOutputs:
        """Add the newest observation (and the action applied after the previous one); read the heads."""
        self.observe(observation, applied)
        return self.outputs()

    def _action_input(self, applied: float | int | np.ndarray) -> torch.Tensor:
        """The trunk's action input: the steering vector, or the one-hot of a discrete action."""
        dim = self.model.cfg.action_input_dim
        if self.model.cfg.action == "discrete":
            return torch.nn.functional.one_hot(torch.tensor(int(applied)), dim).float()
        return torch.from_numpy(np.broadcast_to(np.asarray(applied, np.float32), (dim,)).copy())


class StreamState:
    """A streaming trunk's cache for one robot, the steps observed but not yet run, and the
    newest X(s) it computed (odometry reads X(s_{t-1}) beside X(a_{t-1}) and X(s_t))."""

    def __init__(self, trunk: StreamingTrunk):
        self.trunk = trunk
        self.cache = trunk.empty_cache(1)
        self.pending: list[tuple[torch.Tensor, torch.Tensor]] = []  # (token of s_t, a_{t-1})
        self.last_state = torch.zeros(0, trunk.cfg.n_embd)  # [0 or 1, D]
        self.steps = 0  # observed since the trajectory started

    def observe(self, token: torch.Tensor, applied: torch.Tensor | None) -> None:
        """A new step: its token and the action applied after the previous step (None: none)."""
        self.pending.append((token, torch.zeros(self.trunk.cfg.action_input_dim) if applied is None else applied))
        self.steps += 1

    def advance(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Run the pending steps -> X(s_t) [1, D] of the newest, and X(s_{t-1}), X(a_{t-1})
        [1, D] before it ([0, D] at a trajectory's first step)."""
        if not self.pending:
            raise ValueError("no new step: call observe() or step() first")
        tokens, prev = (torch.stack(part)[None] for part in zip(*self.pending, strict=True))
        self.pending.clear()
        states, acts, *self.cache = self.trunk.step(tokens, prev, *self.cache)
        history = torch.cat([self.last_state, states[0, :-1]])[-1:]
        self.last_state = states[0, -1:]
        return states[:, -1], history, acts[0, -1:][: len(history)]
