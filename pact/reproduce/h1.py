"""H1: odometry ATE and mapping MSE of Scratch F / Scratch T / PACT F / PACT T at three
finetuning data sizes (the paper's Tables I and II), with a convergence curve per run.

Every variant trains the same head for the same steps at the same learning rate on the first N
training episodes; "Scratch" starts from random weights (seed-identical for F and T), "PACT"
from the default pretrained run; F trains only the head, T everything.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from pact.reproduce import paper
from pact.reproduce.common import Context, Unit, load, open_loop, run_summary, train_run
from pact.reproduce.pretraining import default_pretrain_id, epochs
from pact.reproduce.render import Results, Side, Tally, beats, fmt, none_done, side
from pact.reproduce.scale import Scale

TASKS = {"odometry": "ate_m", "mapping": "map_mse"}  # task -> the metric the paper reports
VARIANTS = ("scratch-F", "scratch-T", "pact-F", "pact-T")
# task -> the baselines its table shows: (column name, eval key)
BASELINES = {
    "odometry": (("zero motion", "ate_zero_motion_m"),),
    "mapping": (("mean map", "map_mse_mean_map"), ("scan lookup", "map_mse_scan_lookup")),
}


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


# H1 claims, each a test on one row of a table (variant -> Side, or the paper's number): (name, test).
# "At least as good" has no margin to test non-inferiority against, so the rule reads it as
# "beats": it holds when the interval says better, is contradicted when it says worse.
H1_CLAIMS: tuple[tuple[str, Callable[[dict], Any]], ...] = (
    ("PACT F beats Scratch F", lambda v: beats(v["pact-F"], v["scratch-F"])),
    ("PACT T at least as good as Scratch T", lambda v: beats(v["pact-T"], v["scratch-T"])),
    ("trainable beats frozen (PACT T < PACT F)", lambda v: beats(v["pact-T"], v["pact-F"])),
)


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The H1 section of REPORT.md (tables, convergence figure, notes); appends its verdicts."""
    from pact.reproduce import plots  # matplotlib: only when a report is drawn

    ids = [u.id for u in units(r.scale)]
    title = "H1: PACT representation vs training from scratch"
    if (pending := none_done(r, ids, title, "H1: PACT F/T beat Scratch", verdicts, "see H1")) is not None:
        return pending
    missing = r.missing(ids)
    claims = paper.CONVERGENCE_CLAIM + (f"; {paper.HABITAT_FT_GAP_CLAIM}" if r.rgb else "")
    lines = ["## H1: PACT representation vs training from scratch", "", f"Paper: {claims}.", ""]
    tally_ours = {(task, c): Tally() for task in TASKS for c, _ in H1_CLAIMS}
    tally_paper = {(task, c): Tally() for task in TASKS for c, _ in H1_CLAIMS}
    for task, table, unit in (("odometry", r.paper.h1_odometry_ate, "ATE m"),
                              ("mapping", r.paper.h1_mapping_mse, "MSE")):  # fmt: skip
        lines += [f"### {task} ({unit}, lower is better; ours / paper)", ""]
        baseline_keys = BASELINES[task]
        lines += ["| train episodes (ours / paper) | " + " | ".join(VARIANTS) + " | "
                  + " | ".join(name for name, _ in baseline_keys) + " |",
                  "|---|" + "---|" * (len(VARIANTS) + len(baseline_keys))]  # fmt: skip
        for n, pn in zip(r.scale.data_sizes, r.paper.sizes, strict=True):
            vals = {v: (r.get(unit_id(task, v, n)) or {}).get("value") for v in VARIANTS}
            stored = next((x["eval"] for v in VARIANTS if (x := r.get(unit_id(task, v, n)))), {})
            base = " | ".join(fmt(stored.get(key)) for _, key in baseline_keys)
            best = min((x for x in vals.values() if x is not None), default=None)
            cells_txt = []
            for v in VARIANTS:
                ours = fmt(vals[v])
                ours = f"**{ours}**" if vals[v] is not None and vals[v] == best else ours
                cells_txt.append(f"{ours} / {table[pn][v]:g}")
            lines.append(f"| {n} / {pn} | " + " | ".join(cells_txt) + f" | {base} |")
            sides = {v: side(r.get(unit_id(task, v, n)), TASKS[task]) for v in VARIANTS}
            for claim, test in H1_CLAIMS:
                tally_ours[(task, claim)].add(test(sides))
                tally_paper[(task, claim)].add(test(table[pn]))
        lines.append("")
    lines += [
        "Baselines: odometry = integrating zero motion; mapping = the per-cell mean map of the held-out steps, "
        "and the scan lookup (each cell predicted by how often cells the newest scan shows the same way, free, hit "
        "or unobserved, are occupied; — in results stored before it was kept). Bold: the best of our four."
        + (
            f" The paper's {', '.join(map(str, rows))}-episode rows are not compared (no counterpart)."
            if (rows := [n for n in r.paper.all_sizes if n not in r.paper.sizes])
            else ""
        ),
        "",
        *_notes(r),
    ]
    for (task, claim), tally in tally_ours.items():
        verdicts.append(f"| H1 {task}: {claim} | {tally.verdict()} | {tally_paper[(task, claim)].verdict()} |")
    n = r.scale.data_sizes[-1]
    curves = {task: {v: (r.get(unit_id(task, v, n)) or {}).get("curve", []) for v in VARIANTS} for task in TASKS}
    if any(p for by in curves.values() for p in by.values()):
        head_start = Tally()
        for task, by in curves.items():
            for mode in ("F", "T"):
                pact, scratch = by.get(f"pact-{mode}"), by.get(f"scratch-{mode}")
                key = TASKS[task]
                head_start.add(beats(Side(pact[0][key]), Side(scratch[0][key])) if pact and scratch else None)
        verdicts.append(f"| H1 (convergence): PACT starts better (first checkpoint, largest data size) | "
                        f"{head_start.verdict()} | holds (figure) |")  # fmt: skip
        ep = epochs(r, r.scale.finetune_steps, r.scale.batch_size, n)
        lines += [
            f"Convergence (held-out metric on {r.scale.curve_trajectories} trajectories at each checkpoint, "
            f"{n} training episodes; {r.scale.finetune_steps} steps = {fmt(ep, 2)} epochs of them):",
            "",
            r.figure("h1_convergence.png", lambda p: plots.convergence(curves, n, p)),
            "",
        ]
    if missing:
        lines += [f"Pending cells: {len(missing)} ({', '.join(missing[:4])}{' …' if len(missing) > 4 else ''}).", ""]
    return lines


# How each simulator moves (why its odometry is nearly dead reckoning) and why its token does
# not carry the local map at CPU budgets, for the H1 notes.
_MOTION = {
    "lidar": "The car drives at a constant 2.5 m/s in every recording",
    "rgb": "The agent moves by one of three fixed steps (0.25 m forward, 10 deg left or right; a forward step "
    "into a wall leaves it in place)",
}
_MAP_TOKEN = {
    "lidar": "the 128-d token of a 32-64-128 PointNet over 180 points does not carry a 64x64 map (the 3000-step "
    "default model gets only 7% under the mean map, docs/model.md)",
    "rgb": "the {cfg.n_embd}-d token of a base-{cfg.resnet_base_width} ResNet-18 on one {cfg.image_size}x"
    "{cfg.image_size} frame does not carry the 64x64 (15 m) local map, "
    "most of which is behind or beside the 90-deg camera (the 2000-step joint rgb model gets 2% under the mean "
    "map, docs/model.md)",
}


def _paper_same(r: Results) -> str:
    """The paper's rows where Scratch F also localizes better than PACT F (Habitat has them)."""
    rows = [(n, v) for n, v in r.paper.h1_odometry_ate.items() if v["scratch-F"] < v["pact-F"]]
    if not rows:
        return ""
    cells = ", ".join(f"{n}: {v['scratch-F']:g} vs {v['pact-F']:g}" for n, v in rows)
    return f" The paper's {r.paper.robot} table shows the same ordering (Scratch F vs PACT F m, {cells})."


def _notes(r: Results) -> list[str]:
    """What the H1 numbers say about our task itself, stated only when the numbers show it."""
    n = r.scale.data_sizes[-1]
    get = {(t, v): x for t in TASKS for v in VARIANTS if (x := r.get(unit_id(t, v, n)))}
    notes = []
    sf, pf = get.get(("odometry", "scratch-F")), get.get(("odometry", "pact-F"))
    if sf and pf and sf["value"] < pf["value"]:
        notes.append(
            f"- **Odometry is mostly dead reckoning here.** {_MOTION[r.scale.modality]}, so a step's pose delta "
            f"is {'almost ' if r.rgb else ''}a function of the {'action' if r.rgb else 'steering'} the trunk "
            f"receives as its action input. A frozen *random* trunk keeps that input readable (Scratch F: "
            f"{fmt(sf['value'])} m at {n} "
            f"episodes), the pretrained one less so (PACT F: {fmt(pf['value'])} m): a random trunk's blocks start "
            "near zero, so its residual stream passes the action embedding through, while pretraining reshapes it"
            + (
                ". Linear probes measure this and rule out the causal-confusion guard's action noise as the cause "
                "([probes.md](probes.md)). "
                if not r.rgb
                else ". "
            )
            + "So on our data odometry tests how well a representation keeps the action token more than "
            "perception." + _paper_same(r)
        )
    maps = {v: x for (t, v), x in get.items() if t == "mapping"}
    if maps:
        best = min(x["value"] for x in maps.values())
        mean_map = next(iter(maps.values()))["eval"]["map_mse_mean_map"]
        if best > 0.97 * mean_map:
            notes.append(
                f"- **No variant maps better than the per-cell mean map** (best {fmt(best)} vs {fmt(mean_map)} at "
                f"{n} episodes): at this budget {_MAP_TOKEN[r.scale.modality].format(cfg=r.scale.model_config())}, so "
                "the mapping comparison is "
                "between models that have not learned the task."
            )
    return [*notes, ""] if notes else []
