"""H1: localization ATE and mapping MSE of Scratch F / Scratch T / PACT F / PACT T at three
finetuning data sizes (the paper's Tables I and II), with a convergence curve per run.

Every variant trains the same head for the same steps at the same learning rate on the first N
training episodes; "Scratch" starts from random weights (seed-identical for F and T), "PACT"
from the default pretrained run; F trains only the head, T everything.
"""

from __future__ import annotations

from typing import Any

from pact.reproduce.common import Context, Unit, load, open_loop, run_summary, train_run
from pact.reproduce.pretraining import default_pretrain_id
from pact.reproduce.scale import Scale

TASKS = {"localization": "ate_m", "mapping": "map_mse"}  # task -> the metric the paper reports
VARIANTS = ("scratch-F", "scratch-T", "pact-F", "pact-T")


def unit_id(task: str, variant: str, episodes: int) -> str:
    return f"h1.{task}.{variant}.n{episodes}"


def finetune_unit(scale: Scale, task: str, variant: str, episodes: int, uid: str | None = None,
                  pretrain: str | None = None, group: str = "h1") -> Unit:  # fmt: skip
    """One head finetune + its held-out evaluation (H3 reuses this with another ``pretrain``)."""
    uid = uid or unit_id(task, variant, episodes)
    init, mode = variant.split("-")
    pretrain = pretrain or default_pretrain_id(scale)
    cfg = scale.model_config()

    def run(ctx: Context) -> dict[str, Any]:
        init_dir = ctx.result(pretrain)["run"] if init == "pact" else None
        path = train_run(ctx, uid, cfg=None if init_dir else cfg, curve=True, mode="finetune", task=task,
                         freeze=mode == "F", init=init_dir, steps=ctx.scale.finetune_steps, lr=ctx.scale.finetune_lr,
                         max_episodes=episodes, action_noise=0.0)  # fmt: skip
        metrics = open_loop(load(path), ctx.heldout())
        return {"task": task, "variant": variant, "episodes": episodes, "init": init_dir or "scratch",
                "metric": TASKS[task], "value": metrics[TASKS[task]], "eval": metrics, **run_summary(path)}  # fmt: skip

    kind = "frozen" if mode == "F" else "full"
    return Unit(uid, group, run, ((cfg, kind, scale.batch_size, scale.finetune_steps),))


def units(scale: Scale) -> list[Unit]:
    """Frozen variants first (a head only: minutes), then the trainable ones (the whole network)."""
    order = [v for v in VARIANTS if v.endswith("F")] + [v for v in VARIANTS if v.endswith("T")]
    return [finetune_unit(scale, t, v, n) for v in order for t in TASKS for n in scale.data_sizes]
