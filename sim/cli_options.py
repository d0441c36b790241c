"""Command-line pieces the `pact sim` and `pact sim habitat` commands share (typer options are
plain values, so one definition serves every command that records a dataset)."""

from __future__ import annotations

import typer

MAP = typer.Option(..., "--map", help="A map_server YAML file, or 'procedural' (a generated office).")
EPISODES = typer.Option(..., "--episodes", min=1, help="Number of expert episodes to record.")
DATASET_OUT = typer.Option(..., "--out", help="New (or empty) dataset directory.")
PNG_OUT = typer.Option(..., "--out", help="PNG file to write.")
WORKERS = typer.Option(1, "--workers", min=1, help="Parallel worker processes.")
SEED = typer.Option(0, "--seed", help="Seeds the procedural map and the episodes (episode i uses (seed, i)).")


def fail(message: str) -> None:
    """A usage error the user can act on: the message on stderr, exit status 2, no traceback."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)
