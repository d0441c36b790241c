"""REPORT.md and its figures, generated from the stored result JSONs alone.

Every table puts our number next to the paper's; every claim gets a verdict computed from our
numbers (holds / does not hold / partly), and sections whose experiments have not finished are
marked pending with the units they wait for.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pact.reproduce import h1, h2, h3, model_size, paper, plots, prompting
from pact.reproduce.attention import UNIT as ATTENTION_UNIT
from pact.reproduce.pretraining import DATA_UNIT, default_layers_k, default_pretrain_id, pretrain_batch, pretrain_id
from pact.reproduce.scale import Scale
from pact.reproduce.store import ResultStore

REPORT = "REPORT.md"


@dataclass
class Results:
    """The stored results of one reproduction plus the scale they were made at."""

    records: dict[str, dict[str, Any]]
    manifest: dict[str, Any]
    scale: Scale
    figures: Path
    written: list[str] = field(default_factory=list)

    @property
    def paper(self) -> paper.PaperTables:
        """The paper's sub-tables for this reproduction's modality (MuSHR for lidar, Habitat for rgb)."""
        return paper.TABLES[self.scale.modality]

    @property
    def rgb(self) -> bool:
        return self.scale.modality == "rgb"

    def get(self, unit_id: str) -> dict[str, Any] | None:
        rec = self.records.get(unit_id)
        return rec["result"] if rec else None

    def missing(self, ids: list[str]) -> list[str]:
        return [i for i in ids if i not in self.records]

    def figure(self, name: str, draw: Callable[[Path], Path]) -> str:
        draw(self.figures / name)
        self.written.append(name)
        return f"![{name}]({name})"


def _f(v: float | None, digits: int = 4) -> str:
    if v is None:
        return "—"
    return f"{v:.{digits}g}" if abs(v) < 1 else f"{v:.{max(1, digits - 1)}f}"


def _pending(title: str, missing: list[str]) -> list[str]:
    head = ", ".join(f"`{m}`" for m in missing[:6]) + (" …" if len(missing) > 6 else "")
    return [f"## {title}", "", f"**Pending**: waiting for {len(missing)} experiment(s): {head}.", ""]


def _verdict(holds: int, total: int) -> str:
    if total == 0:
        return "not measured"
    if holds == total:
        return "**holds**"
    return "**does not hold**" if holds == 0 else f"**holds in {holds} of {total} cells**"


@dataclass
class Tally:
    """One claim tested cell by cell: how many measured cells agree, how many are ties (within
    TIE of each other, which one seed cannot order), how many are still pending."""

    holds: int = 0
    total: int = 0
    ties: int = 0
    pending: int = 0
    tie_rule: str = "within 1%"  # how a tie is defined, for the verdict text (see TIE)

    def add(self, ok: bool | str | None) -> None:
        if ok is None:
            self.pending += 1
            return
        self.total += 1
        self.ties += ok == "tie"
        self.holds += ok is True

    def verdict(self) -> str:
        if self.total == 0 and self.pending:
            return "pending"
        notes = [f"{self.ties} of {self.total} {self.tie_rule}, a tie"] if self.ties else []
        notes += [f"{self.pending} cells pending"] if self.pending else []
        return _verdict(self.holds, self.total) + (f" ({'; '.join(notes)})" if notes else "")


TIE = 0.01  # relative difference below which "a beats b" is not claimed either way


def _lt(a: float | None, b: float | None, or_equal: bool = False) -> bool | str | None:
    """a < b (a <= b with ``or_equal``); within TIE of each other: "tie" (True with ``or_equal``:
    "at least as good" includes a tie); None while either is missing."""
    if a is None or b is None:
        return None
    if abs(a - b) <= TIE * max(abs(a), abs(b)):
        return True if or_equal else "tie"
    return a < b


# H1 claims, each a test on one row of a table (variant -> value): (name, test).
H1_CLAIMS: tuple[tuple[str, Callable[[dict], bool | str | None]], ...] = (
    ("PACT F beats Scratch F", lambda v: _lt(v["pact-F"], v["scratch-F"])),
    ("PACT T at least as good as Scratch T", lambda v: _lt(v["pact-T"], v["scratch-T"], or_equal=True)),
    ("trainable beats frozen (PACT T < PACT F)", lambda v: _lt(v["pact-T"], v["pact-F"])),
)


def _epochs(r: Results, steps: int, batch: int, episodes: int) -> float | None:
    data = r.get(DATA_UNIT)
    if not data:
        return None
    steps_per_ep = data["total_steps"] / data["episodes"]
    return steps * batch / max(1.0, episodes * steps_per_ep)


# ----------------------------------------------------------------------------------------------
# Sections.


def header(r: Results) -> list[str]:
    m, s = r.manifest, r.scale
    hw = m.get("hardware", {})
    data = r.get(DATA_UNIT) or {}
    sessions = m.get("sessions", [])
    total = sum(x.get("wall_s", 0) for x in sessions)
    lines = [
        f"# Reproducing PACT's {'Habitat rows on our RGB simulator' if r.rgb else 'findings on our simulator'}",
        "",
        "Generated by `pact reproduce` from the JSON results in [`data/`](data/) "
        f"({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). Paper: Bonatti et al. 2022, "
        f"*PACT: Perception-Action Causal Transformer for Autoregressive Robotics Pre-Training* ({r.paper.robot} "
        "numbers).",
        "",
        f"- **Command**: `{m.get('command', 'pact reproduce')}` (resumable: the same command continues a killed run; "
        "`pact reproduce --report-only --out DIR` rewrites this page from the JSONs)",
        f"- **Scale**: `{s.name}`{' (rgb)' if r.rgb else ''}; **seed**: {m.get('seed', 0)} (data recording, model "
        "init, batches, dropout" + ("" if r.rgb else "; closed-loop starts use seeds 10000 + i") + ")",
        f"- **Data**: {data.get('episodes', '—')} {_recording(r)} recorded on the procedural office "
        f"`{data.get('map', '—')}` ({data.get('total_steps', '—')} perception-action pairs; splits "
        f"{data.get('splits', '—')}). Finetuning / joint-training sizes: {', '.join(map(str, s.data_sizes))} "
        f"training episodes (the paper: {', '.join(map(str, r.paper.sizes))} of {r.paper.data}{_unmatched(r)}).",
        f"- **Model**: preset `{s.preset}` ({_model_line(s)}); pretraining {s.pretrain_steps} steps, head finetuning "
        f"{s.finetune_steps} steps at peak lr {s.finetune_lr:g} for every variant, joint training {s.joint_steps} "
        f"steps, batch {s.batch_size} windows unless stated.",
        f"- **Held-out**: the val + test episodes cut into 100-step trajectories ({_heldout_count(r)})"
        + (
            "; no closed loop (the Habitat rows are open-loop tables)."
            if r.rgb
            else f"; closed loop: {s.deployments} deployments per condition, cap {s.max_closed_loop_steps} steps."
        ),
        f"- **Hardware**: {hw.get('platform', '—')}, {hw.get('cpu_count', '—')} CPU cores, Python "
        f"{hw.get('python', '—')}, torch {hw.get('torch', '—')} with {hw.get('torch_threads', '—')} intra-op "
        "thread(s); the cores were shared with other jobs, so wall times are upper bounds.",
        f"- **Wall time**: {total / 60:.1f} min in {len(sessions)} session(s) for {len(r.records)} finished "
        "experiments; per experiment in [Wall time](#wall-time).",
        _status(r),
        *_habitat_link(r),
        "",
    ]
    return lines


def _habitat_link(r: Results) -> list[str]:
    """The lidar report points to the Habitat rows when they were written beside it (the CLI's default)."""
    if r.rgb or not (r.figures / "habitat" / REPORT).is_file():
        return []
    return ["- **Habitat rows** (H1-H3 on first-person RGB): [habitat/REPORT.md](habitat/REPORT.md), written by "
            "`pact reproduce --modality rgb`."]  # fmt: skip


def _status(r: Results) -> str:
    planned = r.manifest.get("units", {})
    done = sum(u in r.records for u in planned)
    if done == len(planned):
        return f"- **Status**: complete, all {done} experiments finished."
    return (
        f"- **Status**: **incomplete**, {done} of {len(planned)} experiments finished; sections and verdicts "
        "marked *pending* wait for the rest (the command above resumes where it stopped)."
    )


def _recording(r: Results) -> str:
    """What the recorded episodes are, from the recorder's own config in the data unit's result."""
    if not r.rgb:
        return "expert episodes"
    dart = ((r.get(DATA_UNIT) or {}).get("record") or {}).get("dart_prob", 0)
    return (
        "PointNav expert episodes (`sim.habitat`: A* shortest-path follower, first-person RGB, actions stop / "
        "forward 0.25 m / turn 10 deg"
        + (f"; DART: {dart:.0%} of the steps execute a random move, labelled with the expert's action" if dart else "")
        + ")"
    )


def _unmatched(r: Results) -> str:
    rows = [n for n in r.paper.all_sizes if n not in r.paper.sizes]
    return f"; its {', '.join(map(str, rows))}-episode row has no counterpart here" if rows else ""


def _model_line(s: Scale) -> str:
    cfg = s.model_config()
    if cfg.observation == "rgb":
        return (
            f"{cfg.n_layer} layers, {cfg.n_head} heads, width {cfg.n_embd}, K = {cfg.context_steps}, ResNet-18 of base "
            f"width {cfg.resnet_base_width} on {cfg.image_size}x{cfg.image_size} frames, {cfg.num_discrete_actions} "
            "discrete actions; the paper: 12 layers, 8 heads, width 128, K = 16, ResNet-18 on 224x224 frames"
        )
    return (
        f"{cfg.n_layer} layers, {cfg.n_head} heads, width {cfg.n_embd}, K = {cfg.context_steps}, every "
        f"{cfg.beam_stride}th beam, PointNet {'-'.join(map(str, cfg.pointnet_point_mlp))}; the paper: 12 layers, "
        "8 heads, width 128, K = 16, 720 beams, PointNet 64-128-1024"
    )


def _heldout_count(r: Results) -> str:
    pre = r.get(default_pretrain_id(r.scale))
    return f"{pre['eval']['trajectories']} trajectories" if pre else "—"


def _none_done(
    r: Results, ids: list[str], title: str, claim: str, verdicts: list[str], paper_says: str = "holds"
) -> list[str] | None:
    """The pending section (and a pending verdict) when none of ``ids`` has finished, else None."""
    missing = r.missing(ids)
    if len(missing) < len(ids):
        return None
    verdicts.append(f"| {claim} | pending | {paper_says} |")
    return _pending(title, missing)


def h1_section(r: Results, verdicts: list[str]) -> list[str]:
    ids = [u.id for u in h1.units(r.scale)]
    title = "H1: PACT representation vs training from scratch"
    if (pending := _none_done(r, ids, title, "H1: PACT F/T beat Scratch", verdicts, "see H1")) is not None:
        return pending
    missing = r.missing(ids)
    claims = paper.CONVERGENCE_CLAIM + (f"; {paper.HABITAT_FT_GAP_CLAIM}" if r.rgb else "")
    lines = ["## H1: PACT representation vs training from scratch", "", f"Paper: {claims}.", ""]
    tally_ours = {(task, c): Tally() for task in h1.TASKS for c, _ in H1_CLAIMS}
    tally_paper = {(task, c): Tally() for task in h1.TASKS for c, _ in H1_CLAIMS}
    for task, table, unit in (("localization", r.paper.h1_localization_ate, "ATE m"),
                              ("mapping", r.paper.h1_mapping_mse, "MSE")):  # fmt: skip
        lines += [f"### {task} ({unit}, lower is better; ours / paper)", ""]
        baseline_key = "ate_zero_motion_m" if task == "localization" else "map_mse_mean_map"
        lines += ["| train episodes (ours / paper) | " + " | ".join(h1.VARIANTS) + " | trivial baseline |",
                  "|---|" + "---|" * (len(h1.VARIANTS) + 1)]  # fmt: skip
        for n, pn in zip(r.scale.data_sizes, r.paper.sizes, strict=True):
            vals = {v: (r.get(h1.unit_id(task, v, n)) or {}).get("value") for v in h1.VARIANTS}
            base = next((x["eval"][baseline_key] for v in h1.VARIANTS if (x := r.get(h1.unit_id(task, v, n)))), None)
            best = min((x for x in vals.values() if x is not None), default=None)
            cells_txt = []
            for v in h1.VARIANTS:
                ours = _f(vals[v])
                ours = f"**{ours}**" if vals[v] is not None and vals[v] == best else ours
                cells_txt.append(f"{ours} / {table[pn][v]:g}")
            lines.append(f"| {n} / {pn} | " + " | ".join(cells_txt) + f" | {_f(base)} |")
            for claim, test in H1_CLAIMS:
                tally_ours[(task, claim)].add(test(vals))
                tally_paper[(task, claim)].add(test(table[pn]))
        lines.append("")
    lines += [
        "Trivial baselines: localization = integrating zero motion, mapping = the per-cell mean map of the "
        "held-out steps. Bold: the best of our four."
        + (
            f" The paper's {', '.join(map(str, rows))}-episode rows are not compared (no counterpart)."
            if (rows := [n for n in r.paper.all_sizes if n not in r.paper.sizes])
            else ""
        ),
        "",
        *h1_notes(r),
    ]
    for (task, claim), tally in tally_ours.items():
        verdicts.append(f"| H1 {task}: {claim} | {tally.verdict()} | {tally_paper[(task, claim)].verdict()} |")
    n = r.scale.data_sizes[-1]
    curves = {
        task: {v: (r.get(h1.unit_id(task, v, n)) or {}).get("curve", []) for v in h1.VARIANTS} for task in h1.TASKS
    }
    if any(p for by in curves.values() for p in by.values()):
        head_start = Tally()
        for task, by in curves.items():
            for mode in ("F", "T"):
                pact, scratch = by.get(f"pact-{mode}"), by.get(f"scratch-{mode}")
                key = h1.TASKS[task]
                head_start.add(_lt(pact[0][key], scratch[0][key]) if pact and scratch else None)
        verdicts.append(f"| H1 (convergence): PACT starts better (first checkpoint, largest data size) | "
                        f"{head_start.verdict()} | holds (figure) |")  # fmt: skip
        ep = _epochs(r, r.scale.finetune_steps, r.scale.batch_size, n)
        lines += [
            f"Convergence (held-out metric on {r.scale.curve_trajectories} trajectories at each checkpoint, "
            f"{n} training episodes; {r.scale.finetune_steps} steps = {_f(ep, 2)} epochs of them):",
            "",
            r.figure("h1_convergence.png", lambda p: plots.convergence(curves, n, p)),
            "",
        ]
    if missing:
        lines += [f"Pending cells: {len(missing)} ({', '.join(missing[:4])}{' …' if len(missing) > 4 else ''}).", ""]
    return lines


def _gap(res: dict[str, Any], key: str) -> float:
    """Percent by which frozen PACT is below joint training from scratch (positive: PACT better)."""
    return (res["joint"][key] - res["pact-F"][key]) / res["joint"][key] * 100


# How each simulator moves (why its localization is nearly dead reckoning) and why its token does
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
    rows = [(n, v) for n, v in r.paper.h1_localization_ate.items() if v["scratch-F"] < v["pact-F"]]
    if not rows:
        return ""
    cells = ", ".join(f"{n}: {v['scratch-F']:g} vs {v['pact-F']:g}" for n, v in rows)
    return f" The paper's {r.paper.robot} table shows the same ordering (Scratch F vs PACT F m, {cells})."


def h1_notes(r: Results) -> list[str]:
    """What the H1 numbers say about our task itself, stated only when the numbers show it."""
    n = r.scale.data_sizes[-1]
    get = {(t, v): x for t in h1.TASKS for v in h1.VARIANTS if (x := r.get(h1.unit_id(t, v, n)))}
    notes = []
    sf, pf = get.get(("localization", "scratch-F")), get.get(("localization", "pact-F"))
    if sf and pf and sf["value"] < pf["value"]:
        notes.append(
            f"- **Localization is mostly dead reckoning here.** {_MOTION[r.scale.modality]}, so a step's pose delta "
            f"is {'almost ' if r.rgb else ''}a function of the {'action' if r.rgb else 'steering'} the trunk "
            f"receives as its action input. A frozen *random* trunk keeps that input readable (Scratch F: "
            f"{_f(sf['value'])} m at {n} "
            f"episodes), the pretrained one less so (PACT F: {_f(pf['value'])} m); our reading, not measured "
            "separately: its residual stream passes the action embedding through nearly unchanged, while "
            "pretraining (with noise on half the windows' input actions, the causal-confusion guard) reshapes it. "
            "So on our data localization tests how well a representation keeps the action token more than "
            "perception." + _paper_same(r)
        )
    maps = {v: x for (t, v), x in get.items() if t == "mapping"}
    if maps:
        best = min(x["value"] for x in maps.values())
        mean_map = next(iter(maps.values()))["eval"]["map_mse_mean_map"]
        if best > 0.97 * mean_map:
            notes.append(
                f"- **No variant maps better than the per-cell mean map** (best {_f(best)} vs {_f(mean_map)} at "
                f"{n} episodes): at this budget {_MAP_TOKEN[r.scale.modality].format(cfg=r.scale.model_config())}, so "
                "the mapping comparison is "
                "between models that have not learned the task."
            )
    return [*notes, ""] if notes else []


def h2_section(r: Results, verdicts: list[str]) -> list[str]:
    ids = [u.id for u in h2.units(r.scale)]
    title = "H2: frozen PACT with heads vs joint multi-head training from scratch"
    claim = "H2: frozen PACT + heads beats joint training from scratch"
    if (pending := _none_done(r, ids, title, claim, verdicts)) is not None:
        return pending
    lines = [
        "## H2: frozen PACT with heads vs joint multi-head training from scratch",
        "",
        f"Joint: one network from random weights trained on policy, localization, mapping and the pretraining "
        f"terms together for {r.scale.joint_steps} steps on the first N episodes. Frozen PACT: the default "
        f"pretrained representation ({r.scale.pretrain_steps} steps on all training episodes) with a localization "
        f"and a mapping head each trained {r.scale.finetune_steps} steps on the same N episodes (H1's PACT F).",
        "",
        "| train episodes (ours / paper) | joint ATE m | joint map MSE | frozen PACT ATE m | frozen PACT map MSE |",
        "|---|---|---|---|---|",
    ]
    ours, theirs = Tally(), Tally()
    for n, pn in zip(r.scale.data_sizes, r.paper.sizes, strict=True):
        res, p = r.get(h2.unit_id(n)), r.paper.h2_joint[pn]
        for k in ("ate_m", "map_mse"):
            theirs.add(_lt(p["pact-F"][k], p["joint"][k]))
            ours.add(_lt(res["pact-F"][k], res["joint"][k]) if res else None)
        if not res:
            lines.append(f"| {n} / {pn} | pending | | | |")
            continue
        j, f = res["joint"], res["pact-F"]
        lines.append(
            f"| {n} / {pn} | {_f(j['ate_m'])} / {p['joint']['ate_m']:g} | {_f(j['map_mse'])} / "
            f"{p['joint']['map_mse']:g} | {_f(f['ate_m'])} / {p['pact-F']['ate_m']:g} | "
            f"{_f(f['map_mse'])} / {p['pact-F']['map_mse']:g} |"
        )
    lines += ["", "Each cell: ours / paper.", ""]
    done = [x for n in r.scale.data_sizes if (x := r.get(h2.unit_id(n)))]
    if done and all(x["joint"]["ate_m"] < x["pact-F"]["ate_m"] for x in done):
        n0 = r.scale.data_sizes[0]
        ep = _epochs(r, r.scale.joint_steps, r.scale.batch_size, n0)
        lines += [
            f"Why joint training wins localization here: it optimises the odometry loss through the whole network "
            f"for {r.scale.joint_steps} steps ({_f(ep, 2)} epochs even of the {n0}-episode set), while the frozen "
            f"side gets {r.scale.finetune_steps} head steps on a representation whose action token is less "
            "readable (see the H1 note on dead reckoning); a task that is nearly a function of the action input "
            "does not need much data, so a low-data advantage of pretraining has little room to show.",
            "",
        ]
    gaps = [(n, x) for n in r.scale.data_sizes if (x := r.get(h2.unit_id(n)))]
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
        gap_verdict = (f"| H2: the gap is largest in the low-data regime | {_verdict(int(low > high), 1)} | "
                       f"{_verdict(int(paper_low > paper_high), 1).strip('*')} |")  # fmt: skip
    verdicts.append(f"| H2: frozen PACT + heads beats joint training from scratch | {ours.verdict()} | "
                    f"{theirs.verdict()} |")  # fmt: skip
    if len(gaps) >= 2:
        verdicts.append(gap_verdict)
    return lines


def h3_section(r: Results, verdicts: list[str]) -> list[str]:
    res = r.get(h3.SUMMARY_UNIT)
    if not res:
        verdicts.append("| H3: state+action pretraining beats state-only and action-only | pending | holds |")
        ids = [h3.cell_id(r.scale, o, t) for o in h3.OBJECTIVES for t in h1.TASKS] + [h3.SUMMARY_UNIT]
        return _pending("H3: pretraining objective", r.missing(ids))
    t = res["table"]
    lines = [
        "## H3: pretraining objective (frozen representation, heads trained on it)",
        "",
        f"Each objective pretrained {r.scale.pretrain_steps} steps; localization and mapping heads trained "
        f"{r.scale.finetune_steps} steps on {res['episodes']} training episodes on the frozen result.",
        "",
        "| objective | ATE m (ours / paper) | map MSE (ours / paper) |",
        "|---|---|---|",
    ]
    for o in h3.OBJECTIVES:
        p = r.paper.h3_objectives[o]
        lines.append(f"| {o} | {_f(t[o]['ate_m'])} / {p['ate_m']:g} | {_f(t[o]['map_mse'])} / {p['map_mse']:g} |")
    base = {k: (r.get(h3.cell_id(r.scale, "state", task)) or {}).get("eval", {}).get(key)
            for k, task, key in (("ate_m", "localization", "ate_zero_motion_m"),
                                 ("map_mse", "mapping", "map_mse_mean_map"))}  # fmt: skip
    lines.append(f"| trivial baseline (zero motion / mean map) | {_f(base['ate_m'])} | {_f(base['map_mse'])} |")
    ours, theirs = Tally(), Tally()
    for k in ("ate_m", "map_mse"):
        ours.add(_lt(t["state+action"][k], min(t["state"][k], t["action"][k])))
        p = r.paper.h3_objectives
        theirs.add(_lt(p["state+action"][k], min(p["state"][k], p["action"][k])))
    best = {k: _best(t, k) for k in ("ate_m", "map_mse")}
    lines += ["", f"Best objective on our data: localization {best['ate_m']}, mapping {best['map_mse']}.", ""]
    trivial = [o for o in h3.OBJECTIVES if base["ate_m"] and t[o]["ate_m"] >= 0.97 * base["ate_m"]]
    if trivial:
        lines += [
            f"- {', '.join(f'`{o}`' for o in trivial)} localizes no better than integrating zero motion "
            f"({', '.join(_f(t[o]['ate_m']) for o in trivial)} vs {_f(base['ate_m'])} m); our reading, not measured "
            "separately: without the action-prediction term nothing in pretraining asks the trunk to keep the "
            "action input readable for a frozen head.",
            "",
        ]
    verdicts.append(f"| H3: state+action pretraining beats state-only and action-only | {ours.verdict()} | "
                    f"{theirs.verdict()} |")  # fmt: skip
    return lines


def _best(table: dict[str, dict[str, float]], key: str) -> str:
    """The best objective for ``key``, and the ones within TIE of it (one seed cannot order those)."""
    best = min(h3.OBJECTIVES, key=lambda o: table[o][key])
    ties = [o for o in h3.OBJECTIVES if o != best and _lt(table[best][key], table[o][key]) == "tie"]
    return f"`{best}`" + (f" (tied within 1% with {', '.join(f'`{o}`' for o in ties)})" if ties else "")


def _metres(c: dict[str, Any]) -> str:
    return f"{_f(c['metres_mean'])} / {_f(c['metres_median'])} ({c['delay_steps']} scans)"


def model_size_section(r: Results, verdicts: list[str]) -> list[str]:
    ids = [model_size.closed_loop_id(n) for n in r.scale.layers]
    rows = [x for i in ids if (x := r.get(i))]
    if not rows:
        verdicts.append("| Model size: deeper models crash earlier because of their delay | pending | holds (figure) |")
        return _pending("Model size", r.missing([model_size.LATENCY_UNIT, *ids]))
    lat = r.get(model_size.LATENCY_UNIT) or {}
    straight = r.get(model_size.STRAIGHT_UNIT)
    lines = [
        f"## Model size: {' / '.join(map(str, r.scale.layers))} layers",
        "",
        f"Paper: {paper.MODEL_SIZE_CLAIM}; it measured {paper.PAPER_LATENCY_S[3] * 1e3:.0f} ms (3 layers) and "
        f"{paper.PAPER_LATENCY_S[24] * 1e3:.0f} ms (24 layers) per inference on an RTX 3090.",
        "",
        f"Each depth: our preset with that many layers, pretrained {r.scale.pretrain_steps} steps. Latency per "
        f"step, median of {lat.get('repeats', '—')} calls, 1 intra-op thread, load average at measurement "
        f"{_f((lat.get('load_average') or [None])[0], 2)}: **paper way** = our model, PyTorch eager, re-tokenizing "
        "the whole window every step + trunk + policy head; **server** = the exported bundle in ONNX Runtime, "
        "tokenizing only the newest scan + the trunk over the cached window (what `pact serve backbone` runs); "
        "**paper model** = the paper-size network (12-layer preset `paper` at this depth: 720 beams, "
        "PointNet 64-128-1024, K = 16) run the paper way, i.e. the delay the paper's own network would have on "
        "this CPU, applied to our policy. A delay of d s holds each action ceil(d / 77 ms) scans.",
        "",
        "| layers | held-out action MAE rad | paper way ms | server ms | paper model ms | metres until crash, "
        "mean / median: no delay | paper way | server | paper model |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lm = row["latency_ms"]
        lines.append(
            f"| {row['layers']} | {_f(row['action_mae_rad'])} | {_f(lm['paper_way'])} | {_f(lm['server'])} | "
            f"{_f(lm['paper_model'])} | " + " | ".join(_metres(row["closed_loop"][k]) for k in model_size.DELAYS) + " |"
        )
    if straight:
        lines += ["", f"Driving straight on the same starts: {_f(straight['metres_mean'])} / "
                      f"{_f(straight['metres_median'])} m."]  # fmt: skip
    lines.append("")
    if len(rows) >= 2:
        mae_down = rows[-1]["action_mae_rad"] < rows[0]["action_mae_rad"]
        first, last = rows[0]["closed_loop"]["paper_way"], rows[-1]["closed_loop"]["paper_way"]
        same_delay = len({x["closed_loop"]["paper_way"]["delay_steps"] for x in rows}) == 1
        lines += [
            f"Deepest vs shallowest: action MAE {_f(rows[-1]['action_mae_rad'])} vs {_f(rows[0]['action_mae_rad'])} "
            f"rad ({'lower' if mae_down else 'not lower'} for the deeper model); with its paper-way delay the deepest "
            f"model drove {_f(last['metres_mean'])} m vs {_f(first['metres_mean'])} m."
            + (
                " Every depth's paper-way delay rounds to the same number of scans, so on our CPU with our "
                "small tokenizer depth cannot crash a model earlier through delay; differences between depths are "
                "the policies themselves (and deployment noise)."
                if same_delay
                else ""
            ),
            "",
        ]
        verdicts.append(f"| Model size: deeper models have lower action MAE | {_verdict(int(mae_down), 1)} | "
                        "holds (figure) |")  # fmt: skip
        earlier = last["metres_mean"] < first["metres_mean"]
        verdicts.append(f"| Model size: deeper models crash earlier with their paper-way delay | "
                        f"{_verdict(int(earlier), 1)} | holds (figure) |")  # fmt: skip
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


def seq_len_section(r: Results, verdicts: list[str]) -> list[str]:
    layers0 = default_layers_k(r.scale)[0]
    ids = [pretrain_id("state+action", layers0, k) for k in r.scale.contexts]
    done = [(k, x) for k, i in zip(r.scale.contexts, ids, strict=True) if (x := r.get(i))]
    if not done:
        verdicts.append("| Sequence length: longer K gives lower action MAE | pending | holds (figure) |")
        return _pending("Sequence length K", r.missing(ids))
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
        lines.append(f"| {k} | {pretrain_batch(r.scale, k)} | {_f(x['eval']['action_mae_rad'])} | "
                     f"{_f(x['eval']['action_mae_straight_rad'])} |")  # fmt: skip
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
            f"| Sequence length: longer K gives lower action MAE | {_verdict(int(monotone), 1)}"
            f"{'' if monotone else ' (not monotone)'}{' (partial)' if missing else ''} | holds (figure) |"
        )
    else:
        verdicts.append("| Sequence length: longer K gives lower action MAE | pending | holds (figure) |")
    return lines


def _identity(res: dict[str, Any]) -> str:
    i = res.get("model_identity")
    if not i:
        return "the checked-in default model"
    return (
        f"the checked-in default model, weights sha256 {i['sha256']}…: {i['mode']} training, {i['steps']} steps on "
        f"`{i['data']}`; {_f(i['closed_loop_m_mean'])} m per deployment vs {_f(i['closed_loop_straight_m_mean'])} m "
        "driving straight by its own metrics"
    )


def prompting_section(r: Results, verdicts: list[str]) -> list[str]:
    res = r.get(prompting.UNIT)
    if not res:
        verdicts.append("| Prompting: straight prompts give straighter courses | pending | holds (figure) |")
        return _pending("Prompting", [prompting.UNIT])
    s, t = res["straight"], res["turning"]
    lines = [
        "## Prompting: the generative property",
        "",
        f"Paper: {paper.PROMPT_CLAIM}. Ours: `{res.get('model', 'model/default')}` ({_identity(res)}; the "
        "few-hundred-step pretrained policy of this run is barely better than steering 0 and hits the nearest "
        "wall whatever the prompt) drives "
        f"{res['steps_after']} steps after "
        f"a {res['prompt_steps']}-action prompt that the car executes, {len(s['runs'])} runs per kind, all from "
        f"start pose {[round(v, 2) for v in res['start_pose']]}, the one with the most room ahead of "
        f"{prompting.START_TRIES} random poses (straight prompt: N(0, 0.02) rad per step; turning: a constant "
        f"{prompting.TURN_RAD[0]}-{prompting.TURN_RAD[1]} rad, alternating left and right).",
        "",
        "| prompt | the 15 generated actions after the prompt: mean abs steering (rad) | … mean steering in the "
        "prompt's direction (rad) | mean abs lateral offset (m) | crash rate |",
        "|---|---|---|---|---|",
        *(
            f"| {k} | {_f(x['mean_abs_steer_next15_rad'])} | {_f(x.get('mean_steer_along_prompt_next15_rad'))} | "
            f"{_f(x['mean_abs_lateral_m'])} | {_f(x['crash_rate'])} |"
            for k, x in (("straight", s), ("turning", t))
        ),
        "",
        r.figure("prompting_heatmaps.png", lambda p: plots.prompting(res, p)),
        "",
    ]
    straighter = s["mean_abs_lateral_m"] < t["mean_abs_lateral_m"]
    verdicts.append(f"| Prompting: straight prompts give straighter courses (smaller mean lateral offset) | "
                    f"{_verdict(int(straighter), 1)} | holds (figure) |")  # fmt: skip
    along = t.get("mean_steer_along_prompt_next15_rad")
    prompt_steer = float(np.mean([abs(a) for x in t["runs"] for a in x["prompt"]]))
    # "keeps turning" needs more than a tenth of the prompt's own steering, else it is a tie
    keeps = None if along is None else ("tie" if abs(along) < 0.1 * prompt_steer else along > 0)
    tally = Tally(tie_rule="steering less than 0.1 x the prompt's")
    tally.add(keeps if keeps is not None else False)
    claim = f"after a turning prompt the model keeps turning the same way (> 0.1 x its {_f(prompt_steer)} rad)"
    verdicts.append(f"| Prompting: {claim} | {tally.verdict()} | holds (figure) |")
    return lines


def attention_section(r: Results) -> list[str]:
    res = r.get(ATTENTION_UNIT)
    if not res:
        return _pending("Attention maps", [ATTENTION_UNIT])
    return [
        "## Attention maps of the default model",
        "",
        f"`{res['model']}` ({_identity(res)}) over the first {res['context_steps']} steps of held-out trajectory "
        f"`{res['window']}`; "
        "row i attends to column j, tokens s0 a0 s1 a1 … (ticks mark the state tokens). Top: each layer averaged "
        "over heads (the paper sums its MuSHR heads); bottom: each head of the last layer.",
        "",
        r.figure("attention.png", lambda p: plots.attention(res, p)),
        "",
    ]


def wall_times(r: Results) -> list[str]:
    lines = [
        "## Wall time",
        "",
        "A unit's time includes the dependencies it started (e.g. the first H3 cell of an objective trains its "
        "pretraining run), so the column does not add up to the total.",
        "",
        "| experiment | wall s | finished (UTC) |",
        "|---|---|---|",
    ]
    order = list(r.manifest.get("units", {})) or list(r.records)
    for uid in sorted(r.records, key=lambda u: order.index(u) if u in order else len(order)):
        rec = r.records[uid]
        lines.append(f"| `{uid}` | {rec.get('wall_s', 0):.0f} | {rec.get('finished', '')} |")
    pending = [u for u in r.manifest.get("units", {}) if u not in r.records]
    if pending:
        lines += ["", f"**Pending** ({len(pending)}): " + ", ".join(f"`{u}`" for u in pending)]
    return [*lines, ""]


def why_section(r: Results) -> list[str]:
    s = r.scale
    data = r.get(DATA_UNIT)
    pre_ep = _epochs(r, s.pretrain_steps, s.batch_size, s.data_sizes[-1])
    pre = r.get(default_pretrain_id(s))
    mean_map = pre["eval"]["map_mse_mean_map"] if pre else None
    pairs = r.paper.pairs
    if r.rgb:
        world = (
            "one procedural office map rendered by a flat-shaded 64x64 stand-in of Habitat (the paper: 10 "
            "photo-realistic Habitat scenes at 224x224), an A* expert whose DART-perturbed steps show recoveries."
        )
        cfg = s.model_config()
        token = (
            f"A {cfg.n_embd}-d token of one {cfg.image_size}x{cfg.image_size} frame from a base-"
            f"{cfg.resnet_base_width} ResNet limits mapping for every variant alike."
        )
        length = "at most 25 m of forward motion"
        paper_maps = (
            "the paper's Habitat numbers are 0.053-0.37 frozen and 1.6e-4-6.4e-4 trainable, i.e. near-perfect "
            "maps, so its map target must be much emptier or scored otherwise than ours"
        )
        noise = f"held-out metrics average {_heldout_count(r)}"
    else:
        world = "one procedural office map, an MPC expert that never recovers from mistakes."
        token = "A narrow 128-d token of 180 points limits mapping for every variant alike."
        length = "~19 m"
        paper_maps = "the paper's MuSHR numbers are 0.13-0.61"
        noise = (
            "held-out metrics average a few dozen 100-step trajectories and closed loop averages "
            f"{s.deployments} deployments per condition"
        )
    return [
        "## Where a claim does not hold, why it may not (read before the verdicts)",
        "",
        f"- **Data**: {data['total_steps'] if data else '—'} pairs against the paper's ~{_count(pairs)} (~"
        f"{(data['total_steps'] / pairs * 100) if data else 0:.1f}%), {world}",
        f"- **Training budget**: pretraining {s.pretrain_steps} steps of {s.batch_size} windows = "
        f"{_f(pre_ep, 2)} epochs of our data; head finetuning {s.finetune_steps} steps. The paper trains for "
        f"many epochs on {_count(pairs)} {'pairs' if r.rgb else 'tokens'}; our comparisons are at equal (small) CPU "
        "budgets, where a randomly initialised network has had little time to catch up *or* to be overtaken.",
        f"- **Model**: the CPU preset (`{s.preset}`: {_model_line(s)}). {token}",
        f"- **Finetuning lr**: {s.finetune_lr:g} for every variant instead of the paper's 6e-5 (a choice, not "
        f"tuned: in {s.finetune_steps} steps 6e-5 would move a freshly initialised head ten times less).",
        "- **Absolute numbers are not comparable, orderings are**: ATE grows with trajectory length (ours: "
        f"100-step pieces, {length}; the paper: 30 trajectories of a length it does not state), and map MSE depends "
        "on how much of a local map is occupied and how it is scored (our per-cell mean map already scores "
        f"{_f(mean_map)}; {paper_maps}). Compare which variant wins, not the values.",
        f"- **Noise**: {noise}; differences of a few percent are within run-to-run noise (one seed per cell).",
        "",
    ]


def _count(n: float) -> str:
    return f"{n / 1e6:g}M" if n >= 1e6 else f"{n / 1e3:g}K"


def not_run_section(r: Results) -> list[str]:
    """What the Habitat rows leave out, and why (the report says so instead of showing nothing)."""
    return [
        "## Not run for the Habitat rows",
        "",
        "The paper's model-size and sequence-length studies, prompting and the closed-loop deployments are MuSHR "
        "figures (its Habitat results are Tables I-IV and an attention figure), so `pact reproduce --modality rgb` "
        "runs only the pretraining the three objectives need at the default depth and K, H1, H2 and H3. The "
        "lidar report ([../REPORT.md](../REPORT.md)) has the rest. Closed-loop PointNav of an rgb model is "
        "`pact eval` (docs/model.md), not part of this report.",
        "",
    ]


def write_report(out: Path) -> Path:
    """Write OUT/REPORT.md and OUT/*.png from OUT/data/*.json; returns the report path."""
    from pact.reproduce.scale import Scale

    store = ResultStore(out)
    manifest = store.manifest()
    if not manifest:
        raise FileNotFoundError(f"no results in {store.dir} (run `pact reproduce --out {out}` first)")
    scale_doc = dict(manifest["scale"])
    for key in ("data_sizes", "layers", "contexts"):
        scale_doc[key] = tuple(scale_doc[key])
    scale_doc["model_overrides"] = tuple(
        (k, tuple(v) if isinstance(v, list) else v) for k, v in scale_doc.get("model_overrides", ())
    )
    r = Results(store.all(), manifest, Scale(**scale_doc), Path(out))
    verdicts: list[str] = []
    body = h1_section(r, verdicts) + h2_section(r, verdicts) + h3_section(r, verdicts)
    if r.rgb:
        body += not_run_section(r)
    else:
        body += (
            model_size_section(r, verdicts)
            + seq_len_section(r, verdicts)
            + prompting_section(r, verdicts)
            + attention_section(r)
        )
    summary = [
        "## Verdicts",
        "",
        "Each claim tested cell by cell on our numbers and, with the same test, on the paper's own tables "
        '("figure": the paper shows it in a figure only, so its verdict is the paper\'s statement).',
        "",
        "| claim | our data | the paper's numbers |",
        "|---|---|---|",
        *verdicts,
        "",
    ]
    text = header(r) + summary + why_section(r) + body + wall_times(r)
    path = Path(out) / REPORT
    tmp = path.with_name(f".{REPORT}.tmp")
    tmp.write_text("\n".join(text))
    tmp.replace(path)
    return path
