"""`pact security init|renew|k8s-secrets`: a CA, a certificate per server role and robot, their
Zenoh configs, renewing the short-lived certificates before they end, and the same identities as
Kubernetes Secrets."""

from __future__ import annotations

from pathlib import Path

import typer

from server.security.certs import RENEW_WITHIN_DAYS, VALID_DAYS
from server.security.layout import DEFAULT_ROUTER_ENDPOINT
from server.security.limits import SUGGESTED_RATE_HZ

CA_KEY = typer.Option(
    None,
    "--ca-key",
    exists=True,
    dir_okay=False,
    help="The CA's private key where it is kept offline (needed only to sign; default: DIR/ca/ca.key).",
)
DAYS = typer.Option(VALID_DAYS, min=1, help="Validity of new certificates (days; never past the CA's own end).")


def init(
    robots: str = typer.Option(..., "--robots", help="Robot ids the access control admits, comma-separated."),
    out: Path = typer.Option(..., "--out", file_okay=False, help="Deployment directory (an existing CA is kept)."),
    router_endpoint: str = typer.Option(DEFAULT_ROUTER_ENDPOINT, help="Where the router listens, everyone connects."),
    hosts: list[str] = typer.Option([], "--host", help="Another name or IP the router is dialled by (repeatable)."),
    mount: Path = typer.Option(None, help="Where processes see --out (a container's bind mount, e.g. /security)."),
    reissue: list[str] = typer.Option(
        [], "--reissue", help="Identity whose key and certificate are replaced: rotation (repeatable)."
    ),
    days: int = DAYS,
    ca_key: Path = CA_KEY,
    chown: bool = typer.Option(
        False, "--chown", help="Give each identity's directory to its container user (root only; compose.secure.yaml)."
    ),
    router_rate_limit: float = typer.Option(
        None,
        "--router-rate-limit",
        min=0.0,
        help=f"Messages a second each robot's scan and image keys pass at the router (e.g. {SUGGESTED_RATE_HZ:g}); "
        "0: none. By interval, so scans arriving bunched lose all but the first (docs/security.md). "
        "Default: the deployment's (none for a new one).",
        show_default=False,
    ),
) -> None:
    """Issue what a secure deployment needs (docs/security.md): identities that exist are kept,
    --reissue replaces one, robots no longer listed lose their directory and their access."""
    from server.security.deployment import init_deployment

    fleet = [r.strip() for r in robots.split(",") if r.strip()]
    try:
        layout = init_deployment(
            out, fleet, router_endpoint, hosts, mount, reissue, days, ca_key, router_rate_limit, say=typer.echo
        )
        if chown:
            layout.chown_for_containers()
    except (ValueError, PermissionError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"configs: {out}/<identity>/zenoh.json5 (router: {router_endpoint}); private keys are mode 0600")


def renew(
    out: Path = typer.Option(..., "--out", exists=True, file_okay=False, help="Deployment directory."),
    within_days: float = typer.Option(RENEW_WITHIN_DAYS, "--within", help="Renew certificates ending within (days)."),
    days: int = DAYS,
    ca_key: Path = CA_KEY,
) -> None:
    """Re-sign the certificates that end soon, keeping their keys (run it from cron). Processes use
    a renewed certificate from their next link; a link whose certificate ends is closed."""
    from server.security.deployment import renew_deployment

    try:
        renewed = renew_deployment(out, within_days, days, ca_key, say=typer.echo)
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    if not renewed:
        typer.echo(f"nothing ends within {within_days:g} days")


def k8s_secrets(
    out: Path = typer.Option(..., "--out", exists=True, file_okay=False, help="Deployment directory."),
) -> None:
    """Print the Kubernetes Secrets deploy/k8s/ mounts: the CA certificate (never its key) and one
    per server identity. Issue DIR with --mount /security; then `... | kubectl apply -f -`."""
    from server.security.kubernetes import secrets_yaml
    from server.security.layout import SecurityDir

    try:
        typer.echo(secrets_yaml(SecurityDir(out)), nl=False)
    except ValueError as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None


def register(app: typer.Typer) -> None:
    """Add `pact security ...` to the root app."""
    security = typer.Typer(help="mTLS identities and access control for the Zenoh network.", no_args_is_help=True)
    security.command("init")(init)
    security.command("renew")(renew)
    security.command("k8s-secrets")(k8s_secrets)
    app.add_typer(security, name="security")
