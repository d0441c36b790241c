"""The PyTorch module behind each bundle graph, called with the graph's inputs in spec order.

The exporter traces these and the parity check runs them as the reference, so both see the
same callables. They are the model's own submodules: no wrapper adds or drops computation.
"""

from __future__ import annotations

from torch import nn

from model.modeling_pact import PactModel


def graph_modules(model: PactModel) -> dict[str, nn.Module]:
    """Graph name -> module: ``tokenizer(observation)``, ``trunk(state_tokens, actions)``,
    ``policy(state)``, ``odometry(prev_state, prev_action, state)``, ``mapping(state)``."""
    return {"tokenizer": model.state_tokenizer, "trunk": model.trunk, **dict(model.heads.items())}
