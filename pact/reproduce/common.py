"""What every experiment group shares: the run context (scale, seed, directories, the result
store), in-process training that resumes a killed run, held-out evaluation, and convergence
points taken at each checkpoint."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pact.reproduce.scale import Scale
from pact.reproduce.store import ResultStore, write_json_atomic

CURVE_FILE = "curve.json"
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "model" / "default"  # the checked-in default model


@dataclass(frozen=True)
class Unit:
    """One resumable piece of the reproduction: ``run(ctx)`` returns its JSON result.

    ``cost`` lists the training it does as (model config, kind, batch, steps), kind being
    "full" (backbone trains) or "frozen" (only a head trains): the runner times a few steps of
    each to print an estimate before it starts.
    """

    id: str
    group: str
    run: Callable[[Context], dict[str, Any]]
    cost: tuple[tuple[Any, str, int, int], ...] = ()


@dataclass
class Context:
    """The state a reproduction's units share; ``result(id)`` runs a dependency if it is missing."""

    scale: Scale
    seed: int
    out: Path
    work: Path
    data: Path
    store: ResultStore
    units: dict[str, Unit] = field(default_factory=dict)
    on_unit_done: Callable[[str, float], None] | None = None
    _heldout: list | None = None

    def result(self, unit_id: str) -> dict[str, Any]:
        if not self.store.has(unit_id):
            if unit_id not in self.units:
                raise KeyError(f"unknown experiment unit {unit_id!r}")
            t0 = time.perf_counter()
            result = self.units[unit_id].run(self)
            wall = time.perf_counter() - t0
            self.store.put(unit_id, result, wall)
            if self.on_unit_done:
                self.on_unit_done(unit_id, wall)
        return self.store.get(unit_id)["result"]

    def run_dir(self, name: str) -> Path:
        return self.work / "runs" / name

    def heldout(self) -> list:
        """Held-out trajectories (val + test episodes cut into 100-step pieces), loaded once."""
        if self._heldout is None:
            from model.data import load_episodes
            from model.evaluation import segments

            episodes = [ep for split in ("val", "test") for ep in load_episodes(self.data, split)]
            self._heldout = segments(episodes, 100)[: self.scale.eval_trajectories]
        return self._heldout


def _finished_step(run: Path) -> int:
    try:
        return int(json.loads((run / "metrics.json").read_text())["train"]["step"])
    except (OSError, KeyError, ValueError):
        return 0


def open_loop(model, trajectories: list, keep_items: bool = True) -> dict[str, Any]:
    """ATE, map MSE, action MAE (and their baselines) of ``model`` on ``trajectories``; with
    ``keep_items`` also ``per_trajectory``, each metric trajectory by trajectory, which the
    report's confidence intervals are computed from."""
    from model.evaluation import evaluate_open_loop, per_trajectory

    summary, results = evaluate_open_loop(model, trajectories)
    out: dict[str, Any] = {k: (round(v, 6) if isinstance(v, float) else v) for k, v in summary.items()}
    if keep_items:
        out["per_trajectory"] = {k: [round(x, 6) for x in v] for k, v in per_trajectory(results).items()}
    return out


def curve_recorder(ctx: Context, run: Path) -> Callable[[int, Any], None]:
    """An ``on_checkpoint`` hook: evaluates on a few held-out trajectories and appends the point
    to RUN/curve.json (points of a killed run's last checkpoints survive into the resumed run)."""
    path = run / CURVE_FILE
    trajectories = ctx.heldout()[: ctx.scale.curve_trajectories]

    def record(step: int, model) -> None:
        modes = {m: m.training for m in model.modules()}
        try:
            point = {"step": step, **open_loop(model, trajectories, keep_items=False)}
        finally:
            for m, training in modes.items():
                m.train(training)
        points = [p for p in _read_curve(path) if p["step"] < step] + [point]
        write_json_atomic(path, points)

    return record


def _read_curve(path: Path) -> list[dict]:
    return json.loads(path.read_text()) if path.is_file() else []


def train_run(ctx: Context, name: str, *, cfg=None, curve: bool = False, **settings: Any) -> Path:
    """Train run ``name`` under WORK/runs/ in this process, resuming a killed run from its last
    checkpoint; a run that already reached its step count is not touched. ``settings`` are
    ``model.training.TrainSettings`` fields (mode, steps, ...)."""
    from model.training import TrainSettings, train

    run = ctx.run_dir(name)
    steps = settings["steps"]
    if _finished_step(run) >= steps:
        return run
    every = max(1, steps // ctx.scale.curve_points) if curve else steps
    settings.setdefault("batch_size", ctx.scale.batch_size)
    s = TrainSettings(
        data=str(ctx.data), out=str(run), seed=ctx.seed, workers=0, log_every=max(1, min(10, steps // 4)),
        ckpt_every=every, resume=True, **settings,
    )  # fmt: skip
    train(s, cfg, on_checkpoint=curve_recorder(ctx, run) if curve else None)
    return run


def run_summary(run: Path) -> dict[str, Any]:
    """The facts of a finished run the report cites: final losses, convergence points."""
    metrics = json.loads((run / "metrics.json").read_text())
    out: dict[str, Any] = {"run": str(run), "train": metrics.get("train", {})}
    if (run / CURVE_FILE).is_file():
        out["curve"] = _read_curve(run / CURVE_FILE)
    return out


def default_model_identity() -> dict[str, Any]:
    """Which checked-in default model a result used (it gets retrained): weights hash and how it was made."""
    import hashlib

    metrics = json.loads((DEFAULT_MODEL / "metrics.json").read_text())
    settings, ev = metrics.get("settings", {}), metrics.get("eval", {})
    return {
        "sha256": hashlib.sha256((DEFAULT_MODEL / "model.safetensors").read_bytes()).hexdigest()[:16],
        "mode": settings.get("mode"), "data": settings.get("data"), "steps": settings.get("steps"),
        "closed_loop_m_mean": (ev.get("closed_loop") or {}).get("metres_mean"),
        "closed_loop_straight_m_mean": (ev.get("closed_loop_straight") or {}).get("metres_mean"),
    }  # fmt: skip


def load(run: Path):
    from model.checkpoint import load_checkpoint

    return load_checkpoint(run)[0]
