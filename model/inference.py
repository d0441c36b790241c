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
state token; its own action slot is a placeholder, which causality keeps unseen.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from model.modeling_pact import HEAD_NAMES, PactModel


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
        self.retokenize = retokenize
        k = model.cfg.context_steps
        self._window: deque[torch.Tensor] = deque(maxlen=k)  # tokens, or observations with retokenize
        self._actions: deque[torch.Tensor] = deque(maxlen=k)

    @classmethod
    def from_checkpoint(cls, run_dir: str | Path, **options) -> PactPolicy:
        """A policy over the model of a run directory (config.json + model.safetensors)."""
        from model.checkpoint import load_checkpoint

        return cls(load_checkpoint(run_dir)[0], **options)

    @property
    def steps_in_window(self) -> int:
        """How many steps the context holds now (at most K)."""
        return len(self._window)

    def reset(self) -> None:
        """Forget the context: the next step starts a new trajectory."""
        self._window.clear()
        self._actions.clear()

    @torch.no_grad()
    def observe(self, observation: np.ndarray, applied: float | int | np.ndarray | None = None) -> None:
        """Add a step to the window without reading the heads (a backlog nobody waits for)."""
        if self._actions and applied is not None:
            self._actions[-1] = self._action_input(applied)
        obs = torch.as_tensor(np.asarray(observation))
        obs = obs if self.model.cfg.observation == "rgb" else obs.float()  # frames stay uint8
        self._window.append(obs if self.retokenize else self.model.state_tokenizer(obs[None])[0])
        self._actions.append(torch.zeros(self.model.cfg.action_input_dim))

    @torch.no_grad()
    def outputs(self) -> StepOutputs:
        """The heads at the newest step of the window."""
        window = torch.stack(list(self._window))
        tokens = self.model.state_tokenizer(window) if self.retokenize else window
        xs, xa = self.model.split(self.model.trunk(tokens[None], torch.stack(list(self._actions))[None]))
        heads = self.model.heads
        action = heads["policy"](xs[:, -1])[0].numpy() if "policy" in self.heads else None
        pose = None
        if "odometry" in self.heads and len(window) > 1:
            pose = heads["odometry"](xs[:, -2], xa[:, -2], xs[:, -1])[0].numpy()
        mapping = heads["mapping"](xs[:, -1])[0].numpy() if "mapping" in self.heads else None
        return StepOutputs(action, pose, mapping)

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
