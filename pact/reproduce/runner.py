"""Runs the reproduction: every experiment unit in order, skipping the finished ones (their
JSON exists), with a progress bar over units, an up-front time estimate from timed training
steps, and the manifest (command, scale, seed, hardware, wall time per unit) kept current so a
killed run resumes where it stopped; then writes the report."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from tqdm import tqdm

from pact.reproduce import attention, h1, h2, h3, model_size, pretraining, prompting
from pact.reproduce.common import Context, Unit
from pact.reproduce.scale import Scale
from pact.reproduce.store import ResultStore, hardware


class ReproduceError(ValueError):
    """A request the runner cannot honour (mixed scales in one out dir, an unknown group)."""


GROUPS = {
    "pretrain": pretraining,
    "h1": h1,
    "h2": h2,
    "h3": h3,
    "model_size": model_size,
    "prompting": prompting,
    "attention": attention,
}


# The groups each modality runs: the Habitat rows are H1-H3 (and the pretraining they need); the
# depth / K sweeps, prompting and attention are MuSHR-only figures in the paper.
MODALITY_GROUPS = {"lidar": tuple(GROUPS), "rgb": ("pretrain", "h1", "h2", "h3")}

# Run order: the paper's main claims first, so a run cut short has them; a unit's dependencies
# (the pretraining runs) run when it first asks for them.
RUN_ORDER = ("data", "attention", "prompting", "h1", "h3", "h2", "model_size", "pretrain")


def all_units(scale: Scale) -> list[Unit]:
    """Every unit of the scale's modality, in RUN_ORDER."""
    units = [u for g in MODALITY_GROUPS[scale.modality] for u in GROUPS[g].units(scale)]
    return sorted(units, key=lambda u: RUN_ORDER.index(u.group))


def time_training_step(cfg, kind: str, batch: int, repeats: int = 1) -> tuple[float, float]:
    """(wall s, CPU s / torch threads) of one training step of ``cfg`` after a warm-up step
    (synthetic batch; ``frozen``: only a head trains). The second is what a quiet machine gives
    if the intra-op threads run in parallel: process CPU time does not grow with others' load."""
    import torch

    from model.bench import synthetic_batch
    from model.modeling_pact import PactModel
    from model.training import PactLosses

    torch.manual_seed(0)
    model = PactModel(cfg).train()
    frozen = kind == "frozen"
    terms = ("odometry",) if frozen else ("state", "action", "odometry", "mapping")
    if frozen:
        model.requires_grad_(False)
        model.heads["odometry"].requires_grad_(True)
        model.state_tokenizer.eval()
        model.trunk.eval()
    losses = PactLosses(model, terms, frozen_backbone=frozen)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-4)
    batch_data = synthetic_batch(cfg, batch)
    times = []
    for _ in range(repeats + 1):
        t, c = time.perf_counter(), time.process_time()
        out = losses(batch_data)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
        times.append((time.perf_counter() - t, (time.process_time() - c) / torch.get_num_threads()))
    return min(times[1:])


def estimate_s(units: list[Unit], store: ResultStore) -> dict[str, Any]:
    """Training seconds still to do, at the current load and on a quiet machine, from one timed
    step of each distinct (config, kind, batch)."""
    per_step: dict[tuple, tuple[float, float]] = {}
    wall = quiet = 0.0
    for unit in units:
        if store.has(unit.id):
            continue
        for cfg, kind, batch, steps in unit.cost:
            key = (cfg, kind, batch)
            if key not in per_step:
                per_step[key] = time_training_step(cfg, kind, batch)
            wall += per_step[key][0] * steps
            quiet += per_step[key][1] * steps
    return {"training_s": round(wall, 1), "training_quiet_s": round(quiet, 1), "timed_configs": len(per_step),
            "load_average": os.getloadavg()}  # fmt: skip


def _select(units: list[Unit], only: list[str] | None, modality: str = "lidar") -> list[Unit]:
    if not only:
        return units
    groups = MODALITY_GROUPS[modality]
    unknown = [g for g in only if g not in groups]
    if unknown:
        raise ReproduceError(f"unknown group(s) {', '.join(unknown)} for {modality}; groups are {', '.join(groups)}")
    return [u for u in units if u.group in only or (u.group == "data")]


def _stored_settings(manifest: dict[str, Any]) -> dict[str, Any]:
    """The scale and seed a manifest holds, with Scale fields added since it was written at their
    defaults (so a results dir of an older version still resumes)."""
    defaults = {f.name: f.default for f in dataclasses.fields(Scale) if f.default is not dataclasses.MISSING}
    scale = {**json.loads(json.dumps(defaults)), **(manifest.get("scale") or {})}
    return {"scale": scale, "seed": manifest.get("seed")}


def reproduce(
    scale: Scale,
    out: Path,
    work: Path,
    seed: int = 0,
    data: Path | None = None,
    only: list[str] | None = None,
    estimate: bool = True,
    command: str = "pact reproduce",
    threads: int = 1,
) -> Path:
    """Run (or resume) every unit into ``out``/data, then write ``out``/REPORT.md and figures.

    ``threads``: PyTorch intra-op threads. One by default: on a shared 2-core machine a 2-thread
    step spends most of its time waiting for its descheduled twin (several times slower than
    one thread under load)."""
    import torch

    from pact.reproduce.report import write_report

    torch.set_num_threads(threads)
    store = ResultStore(out)
    previous = store.manifest()
    settings = json.loads(json.dumps({"scale": dataclasses.asdict(scale), "seed": seed}))  # as stored
    if previous and _stored_settings(previous) != settings:
        raise ReproduceError(
            f"{store.dir} holds results of scale {previous['scale']['name']!r}, seed {previous['seed']}: "
            "use another --out (and --work-dir), or the same --scale and --seed to resume"
        )
    data_dir = Path(data) if data else work / "data"
    units = all_units(scale)
    ctx = Context(scale, seed, out, work, data_dir, store, units={u.id: u for u in units})
    todo = _select(units, only, scale.modality)
    manifest: dict[str, Any] = {
        **settings,
        "command": previous.get("command") or command,
        "data_dir": str(data_dir),
        "work_dir": str(work),
        "hardware": hardware(),
        "started": previous.get("started") or time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "sessions": previous.get("sessions", []),
        "units": {u.id: u.group for u in units},
    }
    session = {"start": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "argv": sys.argv[1:]}
    if estimate:
        est = estimate_s(todo, store)
        session["estimate"] = est
        print(
            f"estimate: {est['training_s'] / 60:.0f} min of training left at the current load (load average "
            f"{est['load_average'][0]:.1f}), ~{est['training_quiet_s'] / 60:.0f} min on a quiet machine; "
            "evaluation, export and closed loop come on top",
            flush=True,
        )
    manifest["sessions"] = [*manifest["sessions"], session]
    store.write_manifest(manifest)

    bar = tqdm(total=len(todo), initial=sum(store.has(u.id) for u in todo), desc="reproduce", unit="exp",
               position=0, dynamic_ncols=True)  # fmt: skip
    t_session = time.perf_counter()

    def done(unit_id: str, wall: float) -> None:
        bar.update(1)
        tqdm.write(f"[{time.strftime('%H:%M:%S')}] done {unit_id} in {wall:.0f} s")
        session["wall_s"] = round(time.perf_counter() - t_session, 1)
        store.write_manifest(manifest)

    ctx.on_unit_done = done
    for unit in todo:
        if not store.has(unit.id):
            bar.set_postfix_str(unit.id)
            ctx.result(unit.id)
    bar.close()
    session["wall_s"] = round(time.perf_counter() - t_session, 1)
    session["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    store.write_manifest(manifest)
    return write_report(out)
