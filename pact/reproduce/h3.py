"""H3: which pretraining objective gives the best frozen representation: state-only,
action-only or state+action pretraining, each frozen, with localization and mapping heads
trained on all training episodes (the paper's Table IV). The state+action cell is H1's PACT F
at the largest data size."""

from __future__ import annotations

from typing import Any

from pact.reproduce import h1
from pact.reproduce.common import Context, Unit
from pact.reproduce.pretraining import default_pretrain_id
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
