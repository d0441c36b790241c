"""Subcommands owned by this package, registered on the root `pact` app."""

import typer


def register(app: typer.Typer) -> None:
    """Add this package's subcommands to ``app`` (none yet)."""
