"""`pact security init`: a CA, a certificate per server role and robot, and their Zenoh configs."""

from __future__ import annotations

import shutil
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
    from server.security.acl import SERVER_ROLES, check_robot_ids
    from server.security.certs import ROUTER_HOSTS, create_ca, issue
    from server.security.layout import SecurityDir, write_configs

    fleet = check_robot_ids([r.strip() for r in robots.split(",") if r.strip()])
    layout = SecurityDir(out, mount)
    if not layout.ca.private_key.exists():
        create_ca(layout.ca, days)
        typer.echo(f"new CA: {layout.ca.certificate}")
    for gone in sorted(set(layout.robots()) - set(fleet)):
        shutil.rmtree(out / gone, ignore_errors=True)
        typer.echo(f"removed robot {gone}: the access control no longer admits it")
    for name in (*SERVER_ROLES, *fleet):
        if name in reissue or not layout.identity(name).certificate.exists():
            issue(layout.ca, name, layout.identity(name), (*ROUTER_HOSTS, *hosts) if name == "router" else (), days)
            typer.echo(f"issued {name}")
    write_configs(layout, fleet, router_endpoint)
    typer.echo(f"configs: {out}/<identity>/zenoh.json5 (router: {router_endpoint}); private keys are mode 0600")


def register(app: typer.Typer) -> None:
    """Add `pact security ...` to the root app."""
    security = typer.Typer(help="mTLS identities and access control for the Zenoh network.", no_args_is_help=True)
    security.command("init")(init)
    app.add_typer(security, name="security")
