"""The PyTorch module behind each bundle graph, called with the graph's inputs in spec order.

The exporter traces these and the parity check runs them as the reference, so both see the
same callables. They are the model's own submodules: no wrapper adds or drops computation.
"""

from __future__ import annotations

import torch
from torch import nn

from model.modeling_pact import PactModel, StreamingTrunk


class StreamingStep(nn.Module):
    """A streaming trunk's served call, ``StreamingTrunk.step``, as a module's ``forward``
    (what the exporter traces); it holds the trunk and adds nothing."""

    def __init__(self, trunk: StreamingTrunk):
        super().__init__()
        self.trunk = trunk

    def forward(self, state_tokens: torch.Tensor, prev_actions: torch.Tensor, *cache: torch.Tensor) -> tuple:
        return self.trunk.step(state_tokens, prev_actions, *cache)


def graph_modules(model: PactModel) -> dict[str, nn.Module]:
    """Graph name -> module: ``tokenizer(observation)``, ``trunk(state_tokens, actions)`` (a
    streaming trunk: ``trunk(state_tokens, prev_actions, past_kv, past_mask, past_position)``), ``policy(state)``,
    ``odometry(prev_state, prev_action, state)``, ``mapping(state)``."""
    trunk = StreamingStep(model.trunk) if isinstance(model.trunk, StreamingTrunk) else model.trunk
    return {"tokenizer": model.state_tokenizer, "trunk": trunk, **dict(model.heads.items())}
