"""Recording the dataset and the pretraining runs every other group builds on: the default
representation (state+action), the H3 objectives, and the depth and K sweeps.

K sweep: scans per batch are held at the default's (32 windows x K = 8: batch = 256 / K
windows), so each K costs about the same per step on a CPU where the tokenizer dominates; the
paper kept batch 32.
"""

from __future__ import annotations

from typing import Any

from pact.reproduce import paper
from pact.reproduce.common import Context, Unit, load, open_loop, run_summary, train_run
from pact.reproduce.render import Results, fmt, one_run_verdict, pending
from pact.reproduce.scale import Scale

DATA_UNIT = "data.record"


def _recorder(modality: str):
    """(config class, record_dataset) of the simulator that records ``modality``."""
    if modality == "rgb":
        from sim.habitat.record import HabitatRecordConfig, record_dataset

        return HabitatRecordConfig, record_dataset
    from sim.record import RecordConfig, record_dataset

    return RecordConfig, record_dataset


def record(ctx: Context) -> dict[str, Any]:
    """Record the expert dataset into WORK/data (or describe the one given with --data)."""
    import json

    meta_path = ctx.data / "meta.json"
    if not (meta_path.is_file() and json.loads(meta_path.read_text()).get("complete")):
        from sim.simulator import load_map

        if ctx.data.exists():  # a half-recorded dataset from a killed run: start it again
            import shutil

            shutil.rmtree(ctx.data)
        s = ctx.scale
        config, record_dataset = _recorder(s.modality)
        cfg = config(episodes=s.episodes, seed=ctx.seed, workers=2, max_steps=s.max_episode_steps,
                     min_goal_distance=s.min_goal_distance, **dict(s.record_options))  # fmt: skip
        record_dataset(load_map("procedural", seed=ctx.seed), ctx.data, cfg, map_source="procedural")
    meta = json.loads(meta_path.read_text())
    return {
        "data": str(ctx.data),
        "episodes": len(meta["episodes"]),
        "splits": {k: len(v) for k, v in meta["splits"].items()},
        "total_steps": meta["total_steps"],
        "status_counts": meta["status_counts"],
        "record": meta["record"],
        "map": meta["map"]["name"],
    }


def pretrain_id(objective: str = "state+action", layers: int | None = None, k: int | None = None) -> str:
    return f"pretrain.{objective}.L{layers}.K{k}"


def pretrain_batch(scale: Scale, k: int) -> int:
    """Windows per batch at window length ``k``: the scale's batch at the default K, and the same
    number of scans per batch at any other K."""
    return max(2, scale.batch_size * scale.model_config().context_steps // k)


def _pretrain_unit(scale: Scale, objective: str, layers: int, k: int) -> Unit:
    uid = pretrain_id(objective, layers, k)
    cfg = scale.model_config(n_layer=layers, context_steps=k)
    batch = pretrain_batch(scale, k)

    def run(ctx: Context) -> dict[str, Any]:
        ctx.result(DATA_UNIT)
        path = train_run(ctx, uid, cfg=cfg, curve=True, mode="pretrain", objective=objective,
                         steps=ctx.scale.pretrain_steps, batch_size=batch,
                         action_noise=ctx.scale.action_noise)  # fmt: skip
        metrics = open_loop(load(path), ctx.heldout())
        return {"objective": objective, "layers": layers, "context_steps": k, "batch_size": batch,
                "steps": ctx.scale.pretrain_steps, "eval": metrics, **run_summary(path)}  # fmt: skip

    return Unit(uid, "pretrain", run, ((cfg, "full", batch, scale.pretrain_steps),))


def default_layers_k(scale: Scale) -> tuple[int, int]:
    cfg = scale.model_config()
    return cfg.n_layer, cfg.context_steps


def default_pretrain_id(scale: Scale, objective: str = "state+action") -> str:
    return pretrain_id(objective, *default_layers_k(scale))


def units(scale: Scale) -> list[Unit]:
    """Every pretraining run, default first; duplicates (the default depth and K) appear once."""
    layers0, k0 = default_layers_k(scale)
    specs = [("state+action", layers0, k0), ("state", layers0, k0), ("action", layers0, k0)]
    specs += [("state+action", n, k0) for n in scale.layers]
    specs += [("state+action", layers0, k) for k in scale.contexts]
    seen, out = set(), [Unit(DATA_UNIT, "data", record)]
    for spec in specs:
        if spec not in seen:
            seen.add(spec)
            out.append(_pretrain_unit(scale, *spec))
    return out


def epochs(r: Results, steps: int, batch: int, episodes: int) -> float | None:
    """Passes over the first ``episodes`` recorded episodes that ``steps`` batches of ``batch`` windows make."""
    data = r.get(DATA_UNIT)
    if not data:
        return None
    steps_per_ep = data["total_steps"] / data["episodes"]
    return steps * batch / max(1.0, episodes * steps_per_ep)


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The sequence-length (K sweep) section of REPORT.md; appends its verdict."""
    from pact.reproduce import plots  # matplotlib: only when a report is drawn

    layers0 = default_layers_k(r.scale)[0]
    ids = [pretrain_id("state+action", layers0, k) for k in r.scale.contexts]
    done = [(k, x) for k, i in zip(r.scale.contexts, ids, strict=True) if (x := r.get(i))]
    if not done:
        verdicts.append("| Sequence length: longer K gives lower action MAE | pending | holds (figure) |")
        return pending("Sequence length K", r.missing(ids))
    lines = [
        "## Sequence length K",
        "",
        f"Paper: {paper.SEQ_LEN_CLAIM}. Ours: {layers0}-layer preset pretrained {r.scale.pretrain_steps} steps at "
        f"each K with the number of scans per batch held constant (batch = {r.scale.batch_size} x "
        f"{default_layers_k(r.scale)[1]} / K windows) so every K costs about the same CPU time per step.",
        "",
        "| K | batch (windows) | held-out action MAE rad | straight-driving MAE |",
        "|---|---|---|---|",
    ]
    for k, x in done:
        lines.append(f"| {k} | {pretrain_batch(r.scale, k)} | {fmt(x['eval']['action_mae_rad'])} | "
                     f"{fmt(x['eval']['action_mae_straight_rad'])} |")  # fmt: skip
    maes = [x["eval"]["action_mae_rad"] for _, x in done]
    monotone = all(a >= b for a, b in zip(maes, maes[1:], strict=False))
    lines += [
        "",
        r.figure("seq_len_action_mae.png", lambda p: plots.metric_curves(
            {f"K = {k}": x.get("curve", []) for k, x in done}, "action_mae_rad", "held-out action MAE (rad)",
            "action MAE during pretraining, by K", p)),
        "",
    ]  # fmt: skip
    missing = r.missing(ids)
    if missing:
        lines += [f"**Pending**: {', '.join(f'`{m}`' for m in missing)}.", ""]
    if len(done) >= 2:
        verdicts.append(
            f"| Sequence length: longer K gives lower action MAE | {one_run_verdict(monotone)}"
            f"{'' if monotone else ' (not monotone)'}{' (partial)' if missing else ''} | holds (figure) |"
        )
    else:
        verdicts.append("| Sequence length: longer K gives lower action MAE | pending | holds (figure) |")
    return lines
