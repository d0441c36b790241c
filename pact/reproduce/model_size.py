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

A delay of d seconds applies each action d seconds after its scan, inside the car's dynamics
(`closed_loop`), so 20 ms and 70 ms of latency differ.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from pact.reproduce import paper
from pact.reproduce.common import Context, Unit, load
from pact.reproduce.pretraining import default_layers_k, pretrain_id
from pact.reproduce.render import Results, Side, beats, cell_verdict, fmt, paired, pending, side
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


def _metres_cell(c: dict[str, Any]) -> str:
    if "delay_within_step_s" in c:
        return f"{fmt(c['metres_mean'])} / {fmt(c['metres_median'])} ({c['delay_s'] * 1e3:.0f} ms)"
    return f"{fmt(c['metres_mean'])} / {fmt(c['metres_median'])} ({c['delay_steps']} scans)"  # made when rounded


def _mae(r: Results, layers: int) -> Side:
    """A depth's held-out action MAE, trajectory by trajectory where its pretraining result kept them."""
    return side(r.get(pretrain_id("state+action", layers, default_layers_k(r.scale)[1])), "action_mae_rad")


def _metres(c: dict[str, Any]) -> Side:
    """Metres until a crash, deployment by deployment (the same starts at every depth and delay)."""
    return Side(c["metres_mean"], c.get("metres"))


def _difference(a: Side, b: Side, over: str) -> str:
    """The difference a - b with its 95 % interval, as a parenthesis; nothing without items on both sides."""
    if (i := paired(a, b)) is None:
        return ""
    return f" (difference {i.diff:+.4g} [{i.low:+.4g}, {i.high:+.4g}] over {i.items} {over})"


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The model-size section of REPORT.md (MAE, latency and metres per depth, two figures); appends its verdicts."""
    from pact.reproduce import plots  # matplotlib: only when a report is drawn

    ids = [closed_loop_id(n) for n in r.scale.layers]
    rows = [x for i in ids if (x := r.get(i))]
    if not rows:
        verdicts.append("| Model size: deeper models crash earlier because of their delay | pending | holds (figure) |")
        return pending("Model size", r.missing([LATENCY_UNIT, *ids]))
    lat = r.get(LATENCY_UNIT) or {}
    straight = r.get(STRAIGHT_UNIT)
    lines = [
        f"## Model size: {' / '.join(map(str, r.scale.layers))} layers",
        "",
        f"Paper: {paper.MODEL_SIZE_CLAIM}; it measured {paper.PAPER_LATENCY_S[3] * 1e3:.0f} ms (3 layers) and "
        f"{paper.PAPER_LATENCY_S[24] * 1e3:.0f} ms (24 layers) per inference on an RTX 3090.",
        "",
        f"Each depth: our preset with that many layers, pretrained {r.scale.pretrain_steps} steps. Latency per "
        f"step, median of {lat.get('repeats', '—')} calls, 1 intra-op thread, load average at measurement "
        f"{fmt((lat.get('load_average') or [None])[0], 2)}: **paper way** = our model, PyTorch eager, re-tokenizing "
        "the whole window every step + trunk + policy head; **server** = the exported bundle in ONNX Runtime, "
        "tokenizing only the newest scan + the trunk over the cached window (what `pact serve backbone` runs); "
        "**paper model** = the paper-size network (12-layer preset `paper` at this depth: 720 beams, "
        "PointNet 64-128-1024, K = 16) run the paper way, i.e. the delay the paper's own network would have on "
        "this CPU, applied to our policy. A delay of d s applies each action d s after its scan, inside the "
        "car's dynamics (results stored before that was so show whole scans instead: d rounded up to 77 ms steps).",
        "",
        "| layers | held-out action MAE rad | paper way ms | server ms | paper model ms | metres until crash, "
        "mean / median: no delay | paper way | server | paper model |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lm = row["latency_ms"]
        lines.append(
            f"| {row['layers']} | {fmt(row['action_mae_rad'])} | {fmt(lm['paper_way'])} | {fmt(lm['server'])} | "
            f"{fmt(lm['paper_model'])} | " + " | ".join(_metres_cell(row["closed_loop"][k]) for k in DELAYS) + " |"
        )
    if straight:
        lines += ["", f"Driving straight on the same starts: {fmt(straight['metres_mean'])} / "
                      f"{fmt(straight['metres_median'])} m."]  # fmt: skip
    lines.append("")
    if len(rows) >= 2:
        shallow, deep = rows[0], rows[-1]
        first, last = shallow["closed_loop"]["paper_way"], deep["closed_loop"]["paper_way"]
        rounded = [c for x in rows if "delay_within_step_s" not in (c := x["closed_loop"]["paper_way"])]
        same_delay = len(rounded) == len(rows) and len({c["delay_steps"] for c in rounded}) == 1
        mae_deep, mae_shallow = _mae(r, deep["layers"]), _mae(r, shallow["layers"])
        undelayed_deep, undelayed_shallow = deep["closed_loop"]["none"], shallow["closed_loop"]["none"]
        from_starts = "deployments from the same starts"
        lines += [
            f"Deepest vs shallowest: action MAE {fmt(mae_deep.value)} vs {fmt(mae_shallow.value)} rad"
            f"{_difference(mae_deep, mae_shallow, 'held-out trajectories')}; with its paper-way delay the deepest "
            f"model drove {fmt(last['metres_mean'])} m vs {fmt(first['metres_mean'])} m"
            f"{_difference(_metres(last), _metres(first), from_starts)}. Without any delay the two drove "
            f"{fmt(undelayed_deep['metres_mean'])} m and {fmt(undelayed_shallow['metres_mean'])} m, and the deepest "
            f"model's own delay moved it from {fmt(undelayed_deep['metres_mean'])} m to {fmt(last['metres_mean'])} m"
            f"{_difference(_metres(last), _metres(undelayed_deep), from_starts)}: a gap between depths that is there "
            "without delay is the policies', not the latency's."
            + (
                " These results were made when a delay was rounded up to whole scans, and every depth's paper-way "
                "delay rounded to the same number, so depth could not crash a model earlier through delay; the "
                "differences between depths are the policies themselves (and deployment noise)."
                if same_delay
                else ""
            ),
            "",
        ]
        lower_mae, crashes_earlier = beats(mae_deep, mae_shallow), beats(_metres(last), _metres(first))
        delay_costs = beats(_metres(last), _metres(undelayed_deep))
        verdicts.append(f"| Model size: deeper models have lower action MAE | {cell_verdict(lower_mae)} | "
                        "holds (figure) |")  # fmt: skip
        verdicts.append(f"| Model size: deeper models crash earlier with their paper-way delay | "
                        f"{cell_verdict(crashes_earlier)} | holds (figure) |")  # fmt: skip
        verdicts.append(f"| Model size: the deepest model crashes earlier because of its delay (its paper-way delay "
                        f"vs none) | {cell_verdict(delay_costs)} | holds (figure) |")  # fmt: skip
    series = {}
    for n in r.scale.layers:
        pre = r.get(pretrain_id("state+action", n, default_layers_k(r.scale)[1]))
        if pre:
            series[f"{n} layers"] = pre.get("curve", [])
    lines += [
        r.figure("model_size.png", lambda p: plots.model_size(rows, straight and straight["metres_mean"], p)),
        "",
        r.figure("model_size_action_mae.png", lambda p: plots.metric_curves(
            series, "action_mae_rad", "held-out action MAE (rad)", "action MAE during pretraining, by depth", p)),
        "",
    ]  # fmt: skip
    if missing := r.missing(ids):
        lines += [f"**Pending**: {', '.join(f'`{m}`' for m in missing)}.", ""]
    return lines
