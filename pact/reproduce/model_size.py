"""Model size: 3 / 6 / 12 / 24 layers. Held-out action MAE of each pretrained depth, its
measured per-step inference latency, and closed-loop metres until a crash with that latency
applied as delay.

Delays, all measured here with one intra-op thread (the serving layout):

- ``paper_way``: our trained model at that depth run the paper's way, PyTorch eager, the whole
  K-scan window re-tokenized every step, then the trunk and the policy head;
- ``server``: the same model exported (`export_bundle`), ONNX Runtime tokenizing only the newest
  scan plus the trunk over the cached window (what our backbone runs per scan; the head runs in
  another process and is left out);
- ``paper_model``: the paper's own model size at that depth (the ``paper`` preset, 720 beams,
  PointNet 64-128-1024, K = 16, random weights: latency does not depend on them) run the paper
  way: what the paper's network would cost on this CPU, applied to our policy.

At 13 Hz a delay of d seconds holds each action for ceil(d / dt) scans (`closed_loop`).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from pact.reproduce.common import Context, Unit, load
from pact.reproduce.pretraining import pretrain_id
from pact.reproduce.scale import Scale

LATENCY_UNIT = "model_size.latency"
STRAIGHT_UNIT = "model_size.straight"
DELAYS = ("none", "paper_way", "server", "paper_model")


def closed_loop_id(layers: int) -> str:
    return f"model_size.closed_loop.L{layers}"


def _depth_run(scale: Scale, layers: int) -> str:
    return pretrain_id("state+action", layers, scale.model_config().context_steps)


def _latency_fns(model, window: np.ndarray, bundle_dir: Path) -> dict[str, Any]:
    """The per-step calls timed for one trained model: paper way (eager) and our server (ORT)."""
    import torch

    from export.bundle import load_bundle
    from export.exporter import export_bundle

    k = model.cfg.context_steps
    scans = torch.from_numpy(np.ascontiguousarray(window[:k], dtype=np.float32))
    actions = torch.zeros(1, k, model.cfg.action_input_dim)

    def paper_way():
        with torch.inference_mode():
            emb = model.trunk(model.state_tokenizer(scans)[None], actions)
            return model.heads["policy"](emb[0, -2])

    bundle = load_bundle(export_bundle(model, bundle_dir, verify=False), graphs=["tokenizer", "trunk"])
    with torch.inference_mode():
        tokens = model.state_tokenizer(scans)[None].numpy()
    newest, acts = scans[-1:].numpy(), actions.numpy()

    def server():
        bundle.tokenizer(newest)
        return bundle.trunk(tokens, acts)

    return {"paper_way": paper_way, "server": server}


def _paper_model_fn(layers: int):
    import torch

    from model.configuration_pact import preset
    from model.modeling_pact import PactModel

    torch.manual_seed(0)
    model = PactModel(preset("paper", n_layer=layers)).eval()
    k, cfg = model.cfg.context_steps, model.cfg
    scans = torch.rand(k, cfg.scan.num_beams) * cfg.scan.range_max
    actions = torch.zeros(1, k, cfg.action_input_dim)

    def paper_model():
        with torch.inference_mode():
            emb = model.trunk(model.state_tokenizer(scans)[None], actions)
            return model.heads["policy"](emb[0, -2])

    return paper_model


def latency(ctx: Context) -> dict[str, Any]:
    """Median ms per step of each delay kind at each depth (interleaved, 1 thread)."""
    import torch

    from export.bench import interleaved_ms

    window = ctx.heldout()[0].ranges
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = []
    try:
        with tempfile.TemporaryDirectory(prefix="pact-reproduce-") as tmp:
            for layers in ctx.scale.layers:
                model = load(Path(ctx.result(_depth_run(ctx.scale, layers))["run"]))
                fns = _latency_fns(model, window, Path(tmp) / f"L{layers}")
                fns["paper_model"] = _paper_model_fn(layers)
                ms = interleaved_ms(fns, ctx.scale.latency_repeats)
                rows.append({"layers": layers, **{k: round(v, 3) for k, v in ms.items()}})
    finally:
        torch.set_num_threads(threads)
    return {"threads": 1, "repeats": ctx.scale.latency_repeats, "load_average": os.getloadavg(), "rows": rows}


def _simulators(ctx: Context):
    from model.evaluation import simulator_factory

    return simulator_factory(str(ctx.data), None)


def _closed_loop_unit(scale: Scale, layers: int) -> Unit:
    def run(ctx: Context) -> dict[str, Any]:
        from model.evaluation import RollingPolicy, closed_loop

        lat = {r["layers"]: r for r in ctx.result(LATENCY_UNIT)["rows"]}[layers]
        pre = ctx.result(_depth_run(ctx.scale, layers))
        policy, make_sim, s = RollingPolicy(load(Path(pre["run"]))), _simulators(ctx), ctx.scale
        out = {}
        for kind in DELAYS:
            delay_s = 0.0 if kind == "none" else lat[kind] / 1e3
            out[kind] = closed_loop(make_sim, policy, s.deployments, s.max_closed_loop_steps, delay_s, seed=10_000)
        return {"layers": layers, "action_mae_rad": pre["eval"]["action_mae_rad"], "latency_ms": lat,
                "closed_loop": out}  # fmt: skip

    return Unit(closed_loop_id(layers), "model_size", run)


def straight(ctx: Context) -> dict[str, Any]:
    """The closed-loop baseline on the same starts: steering 0."""
    from model.evaluation import StraightPolicy, closed_loop

    s = ctx.scale
    return closed_loop(_simulators(ctx), StraightPolicy(), s.deployments, s.max_closed_loop_steps, seed=10_000)


def units(scale: Scale) -> list[Unit]:
    return [Unit(LATENCY_UNIT, "model_size", latency), Unit(STRAIGHT_UNIT, "model_size", straight)] + [
        _closed_loop_unit(scale, n) for n in scale.layers
    ]
