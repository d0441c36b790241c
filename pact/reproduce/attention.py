"""Attention maps of the checked-in default model (``model/default``) over one held-out window:
each layer averaged over heads (the paper's MuSHR figure sums them) and every head of the last
layer (its Habitat figure). Stored as numbers so the figure is redrawn from JSON."""

from __future__ import annotations

from typing import Any

import numpy as np

from pact.reproduce.common import DEFAULT_MODEL, Context, Unit, default_model_identity
from pact.reproduce.render import Results, model_text, pending
from pact.reproduce.scale import Scale

UNIT = "attention"


def run(ctx: Context) -> dict[str, Any]:
    import torch

    from pact.reproduce.common import load

    model = load(DEFAULT_MODEL).eval()
    k = model.cfg.context_steps
    traj = ctx.heldout()[0]
    with torch.no_grad():
        tokens = model.state_tokenizer(torch.from_numpy(np.ascontiguousarray(traj.ranges[:k], dtype=np.float32)))
        actions = torch.from_numpy(np.ascontiguousarray(traj.action[:k]))
        _, maps = model.trunk(tokens[None], actions[None], need_weights=True)
    return {
        "model": "model/default",
        "model_identity": default_model_identity(),
        "window": traj.name,
        "context_steps": k,
        "layers_head_mean": [np.round(w[0].mean(0).numpy(), 4).tolist() for w in maps],
        "last_layer_heads": np.round(maps[-1][0].numpy(), 4).tolist(),
    }


def units(scale: Scale) -> list[Unit]:
    return [Unit(UNIT, "attention", run)]


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The attention-map section of REPORT.md (it states no claim, so ``verdicts`` is left alone)."""
    from pact.reproduce import plots  # matplotlib: only when a report is drawn

    res = r.get(UNIT)
    if not res:
        return pending("Attention maps", [UNIT])
    return [
        "## Attention maps of the default model",
        "",
        f"`{res['model']}` ({model_text(res)}) over the first {res['context_steps']} steps of held-out trajectory "
        f"`{res['window']}`; "
        "row i attends to column j, tokens s0 a0 s1 a1 … (ticks mark the state tokens). Top: each layer averaged "
        "over heads (the paper sums its MuSHR heads); bottom: each head of the last layer.",
        "",
        r.figure("attention.png", lambda p: plots.attention(res, p)),
        "",
    ]
