"""`pact model list|status|deploy|rollback`: drive a running `pact up --models DIR` over Zenoh.

Each command is one query to the stack's controller (server/models.py) on
``pact/service/models/control``; with ``--secure DIR`` it goes over mTLS as the ``operator``
identity, which the router lets ask only that.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from server import protocol as p
from server.models import CONTROL_TIMEOUT_S, describe
from server.transport import DEFAULT_ENDPOINT

model_app = typer.Typer(
    help="Model versions of a running `pact up --models DIR`: list them, see which robots each serves, roll one "
    "out (to canary robots, a fraction, or all) and back (docs/server.md, Model lifecycle).",
    no_args_is_help=True,
)

CONNECT = typer.Option(
    None,
    "--connect",
    help=f"The stack's Zenoh endpoint (default {DEFAULT_ENDPOINT}; with --secure its router's, tls/localhost:7447).",
    show_default=False,
)
SECURE = typer.Option(
    None, "--secure", exists=True, file_okay=False, help="The stack's `pact security init` directory: ask over mTLS."
)
JSON = typer.Option(False, "--json", help="Print the controller's whole answer as JSON.")


def ask(request: p.ModelRequest, connect: str | None, secure: Path | None) -> dict[str, Any]:
    """The controller's answer to ``request``; a one-line error (exit 1) when it refuses or none answers."""
    from server.security.layout import DEFAULT_ROUTER_ENDPOINT, SecurityDir
    from server.transport import ZenohOptions, open_session

    if secure is not None:
        endpoint = connect or DEFAULT_ROUTER_ENDPOINT
        options = ZenohOptions(mode="client", connect=[endpoint], config_file=SecurityDir(secure).config("operator"))
    else:
        endpoint = connect or DEFAULT_ENDPOINT
        options = ZenohOptions(mode="client", connect=[endpoint], router_timeout_s=5.0)
    try:
        session = open_session(options)
    except Exception as err:  # zenoh.ZError: nothing listens there
        raise _fail(f"cannot reach the stack at {endpoint}: {err}") from None
    try:
        replies = session.get(p.MODEL_CONTROL_KEY, payload=p.encode_model_request(request), timeout=CONTROL_TIMEOUT_S)
        for reply in replies:
            if reply.ok is not None:
                return p.decode_status(reply.ok.payload.to_bytes())
            err = p.decode_reply_error(reply.err.payload.to_bytes())
            raise _fail(err.reason if err is not None else f"the controller did not answer ({reply.err.payload})")
    finally:
        session.close()
    raise _fail(f"no model controller answered at {endpoint}: is `pact up --models DIR` running there?")


def _fail(message: str) -> typer.Exit:
    typer.secho(f"error: {message}", fg="red", err=True)
    return typer.Exit(1)


def _print_status(status: dict[str, Any]) -> None:
    a = status.get("assignment")
    typer.echo(f"repository {status['repository']}")
    if a is not None:
        rule = p.Rule(a["stable"], a["canary"], frozenset(a["robots"]), a["fraction"])
        typer.echo(f"assignment {a['epoch']}: {describe(rule)}")
    for v in status["versions"]:
        typer.echo(f"  {v['model']:<24} {v['state']:<9} trunk {v['trunk']}  {', '.join(v['processes'])}")
    if status.get("previous"):
        typer.echo(f"rollback returns to {status['previous']}")
    for model, stats in sorted(status.get("models", {}).items()):
        p99 = stats.get("e2e_policy", {}).get("p99")
        late = f"{stats['misses']} late" + (f", e2e p99 {p99:.1f} ms" if p99 is not None else "")
        typer.echo(f"  {model or '(untagged)':<24} {stats['actions']} actions, {late}, {stats['errors']} errors")
    robots = status.get("robots", {})
    if robots:
        typer.echo(f"robots: {', '.join(f'{r}={m}' for r, m in sorted(robots.items()))}")
    for event in status.get("events", [])[-5:]:
        typer.echo(f"  event: {event['message']}")


def _show(status: dict[str, Any], as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(status, indent=2, sort_keys=True))
    else:
        _print_status(status)


@model_app.command("list")
def list_models(connect: str = CONNECT, secure: Path = SECURE, as_json: bool = JSON) -> None:
    """The repository's versions: trunk, content hash, whether served, or why one cannot be."""
    answer = ask(p.ModelRequest("list"), connect, secure)
    if as_json:
        typer.echo(json.dumps(answer, indent=2, sort_keys=True))
        return
    typer.echo(f"repository {answer['repository']}")
    for v in answer["versions"]:
        state = "served" if v["served"] else ("cannot serve: " + v["problem"] if v["problem"] else "")
        content = v["content_sha256"][:12] or "-"
        typer.echo(f"  {v['model']:<24} trunk {v['trunk'] or '-':<16} content {content:<12} {state}")


@model_app.command("status")
def status(connect: str = CONNECT, secure: Path = SECURE, as_json: bool = JSON) -> None:
    """What is served, for which robots, and each version's actions, deadline misses and errors."""
    _show(ask(p.ModelRequest("status"), connect, secure), as_json)


@model_app.command("deploy")
def deploy(
    model: str = typer.Argument(..., metavar="NAME/VERSION", help="A version in the repository (pact model list)."),
    robots: str = typer.Option(None, "--robots", help="Canary robots, comma-separated: r1,r2."),
    fraction: float = typer.Option(0.0, "--fraction", min=0.0, max=1.0, help="Canary share of robots, e.g. 0.1."),
    all_robots: bool = typer.Option(False, "--all", help="Every robot: the version becomes the stable one."),
    auto_rollback: bool = typer.Option(
        False,
        "--auto-rollback",
        help="Roll the canary back by itself if its latency or its share of late or withheld actions is worse than "
        "the stable version's (server.models.CanaryCheck), or one of its processes dies.",
    ),
    connect: str = CONNECT,
    secure: Path = SECURE,
    as_json: bool = JSON,
) -> None:
    """Start NAME/VERSION beside the served version, warm it, then move the chosen robots to it
    without a missed scan; with --all the old version stays up, serving nobody, as the standby
    a rollback returns to."""
    chosen = tuple(r.strip() for r in (robots or "").split(",") if r.strip())
    request = p.ModelRequest("deploy", model, chosen, fraction, all_robots, auto_rollback)
    _show(ask(request, connect, secure), as_json)


@model_app.command("rollback")
def rollback(connect: str = CONNECT, secure: Path = SECURE, as_json: bool = JSON) -> None:
    """The canary's robots back to the stable version; with no canary, every robot back to the
    version stable before (its standby, or started again if it had stopped)."""
    _show(ask(p.ModelRequest("rollback"), connect, secure), as_json)
