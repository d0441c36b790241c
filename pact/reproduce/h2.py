"""H2: joint multi-head training from scratch (policy + odometry + mapping + the
pretraining terms, one network) against the frozen PACT representation with lightweight heads,
at the three data sizes (the paper's Table III).

The frozen-PACT side is H1's PACT F runs: with the backbone frozen the heads do not interact,
so training them one at a time is training them together.
"""

from __future__ import annotations

from typing import Any

from pact.reproduce import h1
from pact.reproduce.common import Context, Unit, load, open_loop, run_summary, train_run
from pact.reproduce.pretraining import DATA_UNIT, epochs
from pact.reproduce.render import Results, Side, Tally, beats, fmt, none_done, one_run_verdict
from pact.reproduce.scale import Scale


def unit_id(episodes: int) -> str:
    return f"h2.joint.n{episodes}"


def _joint_unit(scale: Scale, episodes: int) -> Unit:
    uid, cfg = unit_id(episodes), scale.model_config()

    def run(ctx: Context) -> dict[str, Any]:
        ctx.result(DATA_UNIT)
        path = train_run(ctx, uid, cfg=cfg, curve=False, mode="joint", steps=ctx.scale.joint_steps,
                         max_episodes=episodes, action_noise=ctx.scale.action_noise)  # fmt: skip
        metrics = open_loop(load(path), ctx.heldout())
        frozen = {h1.TASKS[t]: ctx.result(h1.unit_id(t, "pact-F", episodes)) for t in h1.TASKS}
        return {
            "episodes": episodes,
            "steps": ctx.scale.joint_steps,
            "eval": metrics,
            "joint": {k: metrics[k] for k in frozen},
            "pact-F": {k: result["value"] for k, result in frozen.items()},
            "pact-F_per_trajectory": {
                k: result["eval"].get("per_trajectory", {}).get(k) for k, result in frozen.items()
            },
            **run_summary(path),
        }

    return Unit(uid, "h2", run, ((cfg, "full", scale.batch_size, scale.joint_steps),))


def units(scale: Scale) -> list[Unit]:
    return [_joint_unit(scale, n) for n in scale.data_sizes]


def section(r: Results, verdicts: list[str]) -> list[str]:
    """The H2 section of REPORT.md (joint training vs frozen PACT, the gap by data size); appends its verdicts."""
    ids = [u.id for u in units(r.scale)]
    title = "H2: frozen PACT with heads vs joint multi-head training from scratch"
    claim = "H2: frozen PACT + heads beats joint training from scratch"
    if (pending := none_done(r, ids, title, claim, verdicts)) is not None:
        return pending
    lines = [
        "## H2: frozen PACT with heads vs joint multi-head training from scratch",
        "",
        f"Joint: one network from random weights trained on policy, odometry, mapping and the pretraining "
        f"terms together for {r.scale.joint_steps} steps on the first N episodes. Frozen PACT: the default "
        f"pretrained representation ({r.scale.pretrain_steps} steps on all training episodes) with an odometry "
        f"and a mapping head each trained {r.scale.finetune_steps} steps on the same N episodes (H1's PACT F).",
        "",
        "| train episodes (ours / paper) | joint ATE m | joint map MSE | frozen PACT ATE m | frozen PACT map MSE |",
        "|---|---|---|---|---|",
    ]
    ours, theirs = Tally(), Tally()
    for n, pn in zip(r.scale.data_sizes, r.paper.sizes, strict=True):
        res, p = r.get(unit_id(n)), r.paper.h2_joint[pn]
        for k in ("ate_m", "map_mse"):
            theirs.add(beats(p["pact-F"][k], p["joint"][k]))
            ours.add(beats(*_sides(res, k)) if res else None)
        if not res:
            lines.append(f"| {n} / {pn} | pending | | | |")
            continue
        j, f = res["joint"], res["pact-F"]
        lines.append(
            f"| {n} / {pn} | {fmt(j['ate_m'])} / {p['joint']['ate_m']:g} | {fmt(j['map_mse'])} / "
            f"{p['joint']['map_mse']:g} | {fmt(f['ate_m'])} / {p['pact-F']['ate_m']:g} | "
            f"{fmt(f['map_mse'])} / {p['pact-F']['map_mse']:g} |"
        )
    lines += ["", "Each cell: ours / paper.", ""]
    done = [x for n in r.scale.data_sizes if (x := r.get(unit_id(n)))]
    if done and all(x["joint"]["ate_m"] < x["pact-F"]["ate_m"] for x in done):
        n0 = r.scale.data_sizes[0]
        ep = epochs(r, r.scale.joint_steps, r.scale.batch_size, n0)
        lines += [
            f"Why joint training wins odometry here: it optimises the odometry loss through the whole network "
            f"for {r.scale.joint_steps} steps ({fmt(ep, 2)} epochs even of the {n0}-episode set), while the frozen "
            f"side gets {r.scale.finetune_steps} head steps on a representation whose action token is less "
            "readable (see the H1 note on dead reckoning); a task that is nearly a function of the action input "
            "does not need much data, so a low-data advantage of pretraining has little room to show.",
            "",
        ]
    gaps = [(n, x) for n in r.scale.data_sizes if (x := r.get(unit_id(n)))]
    if len(gaps) >= 2:
        txt = "; ".join(f"{n} episodes: ATE {_gap(x, 'ate_m'):+.0f}%, map MSE {_gap(x, 'map_mse'):+.0f}%"
                        for n, x in gaps)  # fmt: skip
        theirs_gap = [r.paper.h2_joint[pn] for pn in r.paper.sizes]
        paper_txt = ", ".join(f"{_gap(p, 'ate_m'):+.0f}%" for p in theirs_gap)
        lines += [f"How much lower frozen PACT is than joint training (positive = PACT better): {txt}. "
                  f"The paper's gap is largest at the smallest size (ATE {paper_txt}).", ""]  # fmt: skip
        low = _gap(gaps[0][1], "ate_m") + _gap(gaps[0][1], "map_mse")
        high = _gap(gaps[-1][1], "ate_m") + _gap(gaps[-1][1], "map_mse")
        paper_low = _gap(theirs_gap[0], "ate_m") + _gap(theirs_gap[0], "map_mse")
        paper_high = _gap(theirs_gap[-1], "ate_m") + _gap(theirs_gap[-1], "map_mse")
        gap_verdict = (f"| H2: the gap is largest in the low-data regime | {one_run_verdict(low > high)} | "
                       f"{one_run_verdict(paper_low > paper_high)} |")  # fmt: skip
    verdicts.append(f"| H2: frozen PACT + heads beats joint training from scratch | {ours.verdict()} | "
                    f"{theirs.verdict()} |")  # fmt: skip
    if len(gaps) >= 2:
        verdicts.append(gap_verdict)
    return lines


def _sides(res: dict[str, Any], key: str) -> tuple[Side, Side]:
    """Frozen PACT's and joint training's ``key`` in one H2 result, with their per-trajectory values."""
    frozen_items = res.get("pact-F_per_trajectory", {}).get(key)
    return Side(res["pact-F"][key], frozen_items), Side(
        res["joint"][key], res["eval"].get("per_trajectory", {}).get(key)
    )


def _gap(res: dict[str, Any], key: str) -> float:
    """Percent by which frozen PACT is below joint training from scratch (positive: PACT better)."""
    return (res["joint"][key] - res["pact-F"][key]) / res["joint"][key] * 100
