"""Prompting (the paper's generative property): closed-loop runs that all start from the same
pose, whose first 15 actions are a prompt, straight or turning, that the car really drives;
then the default pretrained policy drives on, its window still holding the prompt. The state
distributions of the two prompt kinds are what the paper's heatmaps show.

Runs differ only in their prompt: straight = N(0, 0.02) rad per step; turning = a constant
steer of 0.08-0.2 rad (a 40-100 degree turn over the prompt's ~2.9 m), left and right
alternating. The start is the most open of 50 random poses (highest 20th percentile of the
ranges in the front half of the scan), so a turning prompt has room to finish. Poses are
stored in the start pose's frame (x forward, y left), so the heatmap needs no map.

The model is the checked-in default (``model/default``: PACT trained with the pretraining
terms plus the heads; the result records which version). The reproduction's own pretrained
policy (a few hundred steps) is barely better than steering 0 in open loop, so it would drive
into the nearest wall whatever the prompt.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pact.reproduce import paper
from pact.reproduce.common import DEFAULT_MODEL, Context, Unit, default_model_identity, load
from pact.reproduce.render import Results, Side, beats, cell_verdict, fmt, model_text, one_run_verdict, pending
from pact.reproduce.scale import Scale

UNIT = "prompting"
PROMPT_STEPS = 15
KINDS = ("straight", "turning")
TURN_RAD = (0.08, 0.2)
START_TRIES = 50


def prompt(kind: str, i: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "straight":
        return rng.normal(0.0, 0.02, PROMPT_STEPS)
    sign = 1.0 if i % 2 == 0 else -1.0
    return np.full(PROMPT_STEPS, sign * rng.uniform(*TURN_RAD))


def open_start(sim, tries: int = START_TRIES) -> tuple[np.ndarray, np.ndarray]:
    """(start, goal) of the random pose with the most room ahead: the farthest 20th-percentile
    range over the beams within 90 degrees of forward."""
    best = (-1.0, None, None)
    for _ in range(tries):
        start = sim.reset()
        r = sim.scan()
        n = len(r)
        r = np.where(np.isposinf(r), 10.0, r)[n // 4 : 3 * n // 4]  # REP 117: +inf = no return; beam n/2 = ahead
        score = float(np.percentile(np.where(np.isfinite(r), r, 0.0), 20))
        if score > best[0]:
            best = (score, start, sim.goal.copy())
    return best[1], best[2]


def to_start_frame(poses: np.ndarray, start: np.ndarray) -> np.ndarray:
    c, s = np.cos(start[2]), np.sin(start[2])
    d = poses[:, :2] - start[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def drive_prompted(sim, policy, start: np.ndarray, goal: np.ndarray, actions: np.ndarray, steps: int):
    """Drive ``actions`` then the policy for ``steps`` more; -> (world poses, policy actions, crashed)."""
    sim.reset(start=start, goal=goal)
    policy.reset()
    poses, generated = [sim.pose.copy()], []
    for t in range(len(actions) + steps):
        a = policy.act(sim.scan())
        if t < len(actions):
            a = float(actions[t])
        else:
            generated.append(a)
        policy.applied(a)
        result = sim.step(a)
        poses.append(np.asarray(result.pose, dtype=np.float64))
        if result.crashed:
            return np.array(poses), generated, True
    return np.array(poses), generated, False


def lateral_after_prompt(poses: np.ndarray) -> float | None:
    """Mean |lateral offset| (m) of the poses the policy drove, from the line the car was on when
    the prompt ended (its pose and heading then): how far the generated course bends, without
    the prompt's own turn. None when the run crashed before the policy drove."""
    after = to_start_frame(poses[PROMPT_STEPS:], poses[PROMPT_STEPS]) if len(poses) > PROMPT_STEPS + 1 else None
    return None if after is None else float(np.mean(np.abs(after[1:, 1])))


def run(ctx: Context) -> dict[str, Any]:
    from model.evaluation import RollingPolicy, simulator_factory

    s = ctx.scale
    policy = RollingPolicy(load(DEFAULT_MODEL))
    make_sim = simulator_factory(str(ctx.data), None)
    sim = make_sim(ctx.seed + 20_000)
    start, goal = open_start(sim)
    rng = np.random.default_rng(ctx.seed)
    out: dict[str, Any] = {"model": "model/default", "model_identity": default_model_identity(),
                           "start_pose": start.tolist(), "prompt_steps": PROMPT_STEPS,
                           "steps_after": s.prompt_steps}  # fmt: skip
    for kind in KINDS:
        runs = []
        for i in range(s.prompt_runs):
            p = prompt(kind, i, rng)
            poses, generated, crashed = drive_prompted(sim, policy, start, goal, p, s.prompt_steps)
            runs.append({"prompt": np.round(p, 4).tolist(), "xy": np.round(to_start_frame(poses, start), 3).tolist(),
                         "generated": np.round(generated, 4).tolist(), "crashed": crashed,
                         "lateral_after_prompt_m": lateral_after_prompt(poses)})  # fmt: skip
        gen = [abs(a) for r in runs for a in r["generated"][:PROMPT_STEPS]]
        # > 0: the model keeps steering the way the prompt did
        along = [a * np.sign(np.mean(r["prompt"])) for r in runs for a in r["generated"][:PROMPT_STEPS]]
        out[kind] = {
            "runs": runs,
            "mean_abs_steer_next15_rad": float(np.mean(gen)) if gen else None,
            "mean_steer_along_prompt_next15_rad": float(np.mean(along)) if along else None,
            "crash_rate": float(np.mean([r["crashed"] for r in runs])),
            "mean_abs_lateral_m": float(np.mean([abs(y) for r in runs for _, y in r["xy"]])),
            "lateral_after_prompt_m": [r["lateral_after_prompt_m"] for r in runs],
        }
    return out


def units(scale: Scale) -> list[Unit]:
    return [Unit(UNIT, "prompting", run)]


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The prompting section of REPORT.md (straight vs turning prompts, heatmaps); appends its verdicts."""
    from pact.reproduce import plots  # matplotlib: only when a report is drawn

    res = r.get(UNIT)
    if not res:
        verdicts.append("| Prompting: straight prompts give straighter courses | pending | holds (figure) |")
        return pending("Prompting", [UNIT])
    s, t = res["straight"], res["turning"]
    lines = [
        "## Prompting: the generative property",
        "",
        f"Paper: {paper.PROMPT_CLAIM}. Ours: `{res.get('model', 'model/default')}` ({model_text(res)}; the "
        "few-hundred-step pretrained policy of this run is barely better than steering 0 and hits the nearest "
        "wall whatever the prompt) drives "
        f"{res['steps_after']} steps after "
        f"a {res['prompt_steps']}-action prompt that the car executes, {len(s['runs'])} runs per kind, all from "
        f"start pose {[round(v, 2) for v in res['start_pose']]}, the one with the most room ahead of "
        f"{START_TRIES} random poses (straight prompt: N(0, 0.02) rad per step; turning: a constant "
        f"{TURN_RAD[0]}-{TURN_RAD[1]} rad, alternating left and right).",
        "",
        "| prompt | the 15 generated actions after the prompt: mean abs steering (rad) | … mean steering in the "
        "prompt's direction (rad) | mean abs lateral offset after the prompt, from the line it ended on (m) | "
        "crash rate |",
        "|---|---|---|---|---|",
        *(
            f"| {k} | {fmt(x['mean_abs_steer_next15_rad'])} | {fmt(x.get('mean_steer_along_prompt_next15_rad'))} | "
            f"{fmt(_mean(x.get('lateral_after_prompt_m')))} | {fmt(x['crash_rate'])} |"
            for k, x in (("straight", s), ("turning", t))
        ),
        "",
        "The lateral offset counts only the poses the policy drove, measured from the pose and heading the car had "
        "when the prompt ended, so a turning prompt's own turn is not counted as the course's (— for results stored "
        "before it was kept; runs that crashed during the prompt are left out). The straighter-course claim compares "
        "the runs' offsets, paired by run index (the same start pose), with the report's interval rule.",
        "",
        r.figure("prompting_heatmaps.png", lambda p: plots.prompting(res, p)),
        "",
    ]
    verdicts.append(f"| Prompting: straight prompts give straighter courses (smaller lateral offset after the "
                    f"prompt) | {cell_verdict(beats(*_paired_runs(s, t)))} | holds (figure) |")  # fmt: skip
    along = t.get("mean_steer_along_prompt_next15_rad")
    prompt_steer = float(np.mean([abs(a) for x in t["runs"] for a in x["prompt"]]))
    # "keeps turning" needs more than a tenth of the prompt's own steering
    keeps = along is not None and along > 0.1 * prompt_steer
    claim = f"after a turning prompt the model keeps turning the same way (> 0.1 x its {fmt(prompt_steer)} rad)"
    verdicts.append(f"| Prompting: {claim} | {one_run_verdict(keeps)} | holds (figure) |")
    return lines


def _paired_runs(straight: dict[str, Any], turning: dict[str, Any]) -> tuple[Side, Side]:
    """Both kinds' lateral offsets after the prompt, run by run, dropping a pair where either run
    crashed before the policy drove (no course to measure); no sides for results stored without them."""
    key = "lateral_after_prompt_m"
    both = zip(straight.get(key) or [], turning.get(key) or [], strict=False)
    pairs = [(a, b) for a, b in both if a is not None and b is not None]
    if not pairs:
        return Side(None), Side(None)
    a, b = (list(x) for x in zip(*pairs, strict=True))
    return Side(float(np.mean(a)), a), Side(float(np.mean(b)), b)


def _mean(values: list[float | None] | None) -> float | None:
    kept = [v for v in values or [] if v is not None]
    return float(np.mean(kept)) if kept else None
