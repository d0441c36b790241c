"""H3: which pretraining objective gives the best frozen representation: state-only,
action-only or state+action pretraining, each frozen, with odometry and mapping heads
trained on all training episodes (the paper's Table IV). The state+action cell is H1's PACT F
at the largest data size."""

from __future__ import annotations

from typing import Any

from pact.reproduce import h1
from pact.reproduce.common import Context, Unit
from pact.reproduce.pretraining import default_pretrain_id
from pact.reproduce.render import Results, Tally, beats, fmt, pending, side
from pact.reproduce.scale import Scale

OBJECTIVES = ("state", "action", "state+action")
SUMMARY_UNIT = "h3.summary"


def cell_id(scale: Scale, objective: str, task: str) -> str:
    if objective == "state+action":
        return h1.unit_id(task, "pact-F", scale.data_sizes[-1])
    return f"h3.{task}.{objective}"


def units(scale: Scale) -> list[Unit]:
    n = scale.data_sizes[-1]
    cells = [
        h1.finetune_unit(scale, task, "pact-F", n, cell_id(scale, o, task), default_pretrain_id(scale, o), "h3")
        for o in OBJECTIVES
        if o != "state+action"
        for task in h1.TASKS
    ]

    def summary(ctx: Context) -> dict[str, Any]:
        table = {o: {h1.TASKS[t]: ctx.result(cell_id(ctx.scale, o, t))["value"] for t in h1.TASKS} for o in OBJECTIVES}
        return {"episodes": n, "table": table}

    return [*cells, Unit(SUMMARY_UNIT, "h3", summary)]


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The H3 section of REPORT.md (one row per pretraining objective); appends its verdict."""
    res = r.get(SUMMARY_UNIT)
    if not res:
        verdicts.append("| H3: state+action pretraining beats state-only and action-only | pending | holds |")
        ids = [cell_id(r.scale, o, t) for o in OBJECTIVES for t in h1.TASKS] + [SUMMARY_UNIT]
        return pending("H3: pretraining objective", r.missing(ids))
    t = res["table"]
    lines = [
        "## H3: pretraining objective (frozen representation, heads trained on it)",
        "",
        f"Each objective pretrained {r.scale.pretrain_steps} steps; odometry and mapping heads trained "
        f"{r.scale.finetune_steps} steps on {res['episodes']} training episodes on the frozen result.",
        "",
        "| objective | ATE m (ours / paper) | map MSE (ours / paper) |",
        "|---|---|---|",
    ]
    for o in OBJECTIVES:
        p = r.paper.h3_objectives[o]
        lines.append(f"| {o} | {fmt(t[o]['ate_m'])} / {p['ate_m']:g} | {fmt(t[o]['map_mse'])} / {p['map_mse']:g} |")
    base = {k: (r.get(cell_id(r.scale, "state", task)) or {}).get("eval", {}).get(key)
            for k, task, key in (("ate_m", "odometry", "ate_zero_motion_m"),
                                 ("map_mse", "mapping", "map_mse_mean_map"))}  # fmt: skip
    lines.append(f"| trivial baseline (zero motion / mean map) | {fmt(base['ate_m'])} | {fmt(base['map_mse'])} |")
    ours, theirs = Tally(), Tally()
    cells = {
        (o, key): side(r.get(cell_id(r.scale, o, task)), key) for o in OBJECTIVES for task, key in h1.TASKS.items()
    }
    for k in ("ate_m", "map_mse"):  # state+action against each single objective: two cells per metric
        p = r.paper.h3_objectives
        for other in ("state", "action"):
            ours.add(beats(cells[("state+action", k)], cells[(other, k)]))
            theirs.add(beats(p["state+action"][k], p[other][k]))
    best = {k: _best(t, k, cells) for k in ("ate_m", "map_mse")}
    lines += ["", f"Best objective on our data: odometry {best['ate_m']}, mapping {best['map_mse']}.", ""]
    trivial = [o for o in OBJECTIVES if base["ate_m"] and t[o]["ate_m"] >= 0.97 * base["ate_m"]]
    if trivial:
        lines += [
            f"- {', '.join(f'`{o}`' for o in trivial)} localizes no better than integrating zero motion "
            f"({', '.join(fmt(t[o]['ate_m']) for o in trivial)} vs {fmt(base['ate_m'])} m); our reading, not measured "
            "separately: without the action-prediction term nothing in pretraining asks the trunk to keep the "
            "action input readable for a frozen head.",
            "",
        ]
    verdicts.append(f"| H3: state+action pretraining beats state-only and action-only | {ours.verdict()} | "
                    f"{theirs.verdict()} |")  # fmt: skip
    return lines


def _best(table: dict[str, dict[str, float]], key: str, cells: dict) -> str:
    """The objective with the lowest ``key``, and the ones its interval does not separate it from."""
    best = min(OBJECTIVES, key=lambda o: table[o][key])
    unseparated = [o for o in OBJECTIVES if o != best and beats(cells[(best, key)], cells[(o, key)]).verdict != "holds"]
    return f"`{best}`" + (
        f" (not separated by a 95 % interval from {', '.join(f'`{o}`' for o in unseparated)})" if unseparated else ""
    )
