"""`pact eval`, `pact compare` and `pact probe`: what a trained run is worth (and the run
loading the training commands share)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from model.cli.options import DATA_HELP


def load_run(run: Path):
    """Load a run directory or exit with the checkpoint's own error message."""
    from model.checkpoint import CheckpointError, load_checkpoint

    try:
        return load_checkpoint(run)
    except CheckpointError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(code=2) from None


def store_eval(run: Path, metrics: dict, result: dict) -> None:
    """Keep an evaluation beside the training metrics in RUN/metrics.json (atomically)."""
    from model.checkpoint import METRICS_FILE, atomic_write_bytes

    atomic_write_bytes(run / METRICS_FILE, (json.dumps({**metrics, "eval": result}, indent=2) + "\n").encode())


def register(app: typer.Typer) -> None:
    """Add `pact eval`, `pact compare` and `pact probe` to the root app."""

    @app.command("compare")
    def compare(
        run_a: str = typer.Argument(
            ..., help="the reference run directory (or model/default); several seeds of one setting: A1,A2,A3"
        ),
        run_b: str = typer.Argument(..., help="the run compared with it (likewise A1,A2,A3 for seeds)"),
        data: str = typer.Option(..., "--data", help=DATA_HELP),
        deployments: int = typer.Option(50, help="closed-loop deployments, the same starts for both (0: skip)"),
        max_steps: int = typer.Option(2600, help="closed-loop step cap per deployment"),
        map_source: str = typer.Option(
            None, "--map", help="closed-loop map: procedural | YAML (default: the dataset's)"
        ),
        json_out: Path = typer.Option(None, "--json", help="also write the comparison here"),
    ) -> None:
        """B against A on the same trajectories and starts: each metric's paired difference, its
        standard error, whether B is worse beyond it, and a 95 % bootstrap interval over
        trajectories and seeds with its verdict on "B beats A" (holds | contradicted | inconclusive)."""
        from model.compare import compare_runs

        sides = [[load_run(Path(run))[0] for run in side.split(",")] for side in (run_a, run_b)]
        result = compare_runs(*sides, data, deployments, max_steps, map_source)
        result |= {"a": run_a.split(","), "b": run_b.split(",")}
        text = json.dumps(result, indent=2)
        typer.echo(text)
        if json_out:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(text + "\n")

    @app.command("eval")
    def evaluate(
        run: Path = typer.Argument(..., help="run directory (or model/default)"),
        data: str = typer.Option(..., "--data", help=DATA_HELP),
        splits: str = typer.Option("val,test", help="comma-separated held-out splits"),
        trajectory_steps: int = typer.Option(100, help="steps per odometry trajectory"),
        max_trajectories: int = typer.Option(None, help="use only the first N trajectories"),
        deployments: int = typer.Option(10, help="closed-loop deployments (0: skip)"),
        max_steps: int = typer.Option(2600, help="closed-loop step cap per deployment"),
        delay: float = typer.Option(0.0, help="injected inference delay in seconds (closed loop)"),
        map_source: str = typer.Option(
            None, "--map", help="closed-loop map: procedural | YAML (default: the dataset's)"
        ),
        figures: Path = typer.Option(None, help="write model_*.png figures into this directory"),
        save: bool = typer.Option(False, help="store the result under `eval` in RUN/metrics.json"),
    ) -> None:
        """Odometry ATE and RPE beside zero motion, dead reckoning and ICP scan matching; mapping MSE,
        action MAE and closed-loop metres, each beside its baseline; every trajectory's values under
        ``per_trajectory``. Empty splits are skipped and named; a dataset without a map skips the
        closed loop and says why (``--map`` drives on another)."""
        import re

        from model.evaluation import evaluate_run

        model, metrics = load_run(run)
        try:
            result = evaluate_run(model, data, tuple(splits.split(",")), trajectory_steps, max_trajectories,
                                  deployments, max_steps, delay, map_source,
                                  figures_dir=str(figures) if figures else None)  # fmt: skip
        except ValueError as err:  # an empty or unreadable dataset, a bad split or delay: the user's to fix
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(code=2) from None
        for key in ("empty_splits", "closed_loop_skipped", "action_metrics_left_out"):
            if key in result:
                typer.echo(f"note: {key.replace('_', ' ')}: {result[key]}", err=True)
        # every list of numbers on one line: per_trajectory holds one number per trajectory
        typer.echo(re.sub(r"\[\s+([^][{}]*?)\s+\]", lambda m: "[" + " ".join(m[1].split()) + "]",
                          json.dumps(result, indent=2)))  # fmt: skip
        if save:
            store_eval(run, metrics, result)

    @app.command("probe")
    def probe(
        run: Path = typer.Argument(..., help="run directory (or model/default)"),
        data: str = typer.Option(..., "--data", help=DATA_HELP),
        train_episodes: int = typer.Option(40, help="training episodes the probes are fitted on"),
        splits: str = typer.Option("val,test", help="comma-separated held-out splits they are scored on"),
        seed: int = typer.Option(0, help="seeds the random model compared with RUN"),
        json_out: Path = typer.Option(None, "--json", help="also write the result here"),
    ) -> None:
        """Linear probes of RUN's frozen features and a random model's, at the tokenizer and the
        trunk: how well the pose delta and the input action read out of them (RMSE, 95 % interval)."""
        from model.data import load_episodes
        from model.probe import format_table, probe_models, random_like

        model, _ = load_run(run)
        train = load_episodes(data, "train", limit=train_episodes, scan=model.cfg.scan)
        heldout = [ep for split in splits.split(",") for ep in load_episodes(data, split, scan=model.cfg.scan)]
        result = probe_models({"run": model, "random": random_like(model, seed)}, train, heldout)
        typer.echo(format_table(result))
        if json_out:
            json_out.parent.mkdir(parents=True, exist_ok=True)
            json_out.write_text(json.dumps({"run": str(run), "data": data, "probes": result}, indent=2) + "\n")
