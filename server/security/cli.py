"""`pact security init`: a CA, a certificate per server role and robot, and their Zenoh configs."""

from __future__ import annotations

from pathlib import Path

import typer

from server.security.layout import DEFAULT_ROUTER_ENDPOINT


def init(
    robots: str = typer.Option(..., "--robots", help="Robot ids the access control admits, comma-separated."),
    out: Path = typer.Option(..., "--out", file_okay=False, help="Deployment directory (an existing CA is kept)."),
    router_endpoint: str = typer.Option(DEFAULT_ROUTER_ENDPOINT, help="Where the router listens, everyone connects."),
    hosts: list[str] = typer.Option([], "--host", help="Another name or IP the router is dialled by (repeatable)."),
    mount: Path = typer.Option(None, help="Where processes see --out (a container's bind mount, e.g. /security)."),
    reissue: list[str] = typer.Option(
        [], "--reissue", help="Identity whose key and certificate are replaced: rotation (repeatable)."
    ),
    days: int = typer.Option(365, min=1, help="Validity of new certificates (days)."),
) -> None:
    """Issue what a secure deployment needs (docs/security.md): identities that exist are kept,
    --reissue replaces one, robots no longer listed lose their directory and their access."""
    from server.security.deployment import init_deployment

    fleet = [r.strip() for r in robots.split(",") if r.strip()]
    init_deployment(out, fleet, router_endpoint, hosts, mount, reissue, days, say=typer.echo)
    typer.echo(f"configs: {out}/<identity>/zenoh.json5 (router: {router_endpoint}); private keys are mode 0600")


def register(app: typer.Typer) -> None:
    """Add `pact security ...` to the root app."""
    security = typer.Typer(help="mTLS identities and access control for the Zenoh network.", no_args_is_help=True)
    security.command("init")(init)
    app.add_typer(security, name="security")
