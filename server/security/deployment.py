"""Issue, update and renew one deployment directory: what `pact security init` and `pact security
renew` do (the load test's secure run calls it too).

The CA key is needed only to sign: once the fleet is issued it belongs offline, and a later run
that signs is handed it with ``ca_key``. A CA certificate without its key is never replaced by a
new CA, which would cut off every identity it signed.
"""

from __future__ import annotations

import datetime as dt
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

from server.security.acl import SERVER_ROLES, check_robot_ids
from server.security.certs import (
    RENEW_WITHIN_DAYS,
    ROUTER_HOSTS,
    VALID_DAYS,
    check_ca_key,
    create_ca,
    expires,
    issue,
    renew,
)
from server.security.layout import DEFAULT_ROUTER_ENDPOINT, KeyPair, SecurityDir, write_configs
from server.transport import endpoint_host


def signing_ca(layout: SecurityDir, ca_key: Path | None) -> KeyPair:
    """The CA to sign with: its certificate here and its key here or at ``ca_key``; a new CA when
    ``layout`` has none. ValueError when the certificate is here without its key."""
    if not layout.ca.certificate.exists():
        if ca_key is not None:
            raise ValueError(f"--ca-key given, but {layout.ca.certificate} (its certificate) is not there")
        create_ca(layout.ca)
        return layout.ca
    ca = KeyPair(layout.ca.certificate, ca_key or layout.ca.private_key)
    if not ca.private_key.exists():
        raise ValueError(
            f"{layout.ca.certificate} has no key beside it (kept offline?): pass --ca-key PATH to sign with it; "
            "a new CA would cut off every identity this one signed"
        )
    check_ca_key(ca)
    return ca


def init_deployment(
    out: Path,
    robots: Sequence[str],
    router_endpoint: str = DEFAULT_ROUTER_ENDPOINT,
    hosts: Sequence[str] = (),
    mount: Path | None = None,
    reissue: Sequence[str] = (),
    days: int = VALID_DAYS,
    ca_key: Path | None = None,
    router_rate_hz: float | None = None,
    say: Callable[[str], None] = lambda _: None,
) -> SecurityDir:
    """A CA (kept when ``out`` has one), a certificate per server role and robot (kept when
    present, replaced for ``reissue``), and every identity's config (``router_rate_hz``: the
    router's per-robot rate limit; None keeps the deployment's). Robots no longer listed lose
    their directory and their place in the access control. The CA key is read only when there is
    something to sign."""
    fleet = check_robot_ids(list(robots))
    layout = SecurityDir(out, mount)
    new = not layout.ca.certificate.exists()
    to_issue = [n for n in (*SERVER_ROLES, *fleet) if n in reissue or not layout.identity(n).certificate.exists()]
    ca = signing_ca(layout, ca_key) if to_issue or new else layout.ca
    if new:
        say(f"new CA: {layout.ca.certificate} (keep {layout.ca.private_key} offline once the fleet is issued)")
    for gone in sorted(set(layout.robots()) - set(fleet)):
        shutil.rmtree(out / gone, ignore_errors=True)
        say(f"removed robot {gone}: the access control no longer admits it")
    for name in to_issue:
        # The router's certificate names every host it is dialled by: the endpoint's own too.
        names = (
            tuple(dict.fromkeys((*ROUTER_HOSTS, endpoint_host(router_endpoint), *hosts))) if name == "router" else ()
        )
        issue(ca, name, layout.identity(name), names, dt.timedelta(days=days))
        say(f"issued {name} (until {expires(layout.identity(name).certificate):%Y-%m-%d})")
    write_configs(layout, fleet, router_endpoint, router_rate_hz)
    return layout


def renew_deployment(
    out: Path,
    within_days: float = RENEW_WITHIN_DAYS,
    days: int = VALID_DAYS,
    ca_key: Path | None = None,
    say: Callable[[str], None] = lambda _: None,
) -> list[str]:
    """Re-sign (same keys) every identity whose certificate ends within ``within_days``, for
    ``days`` from now; returns the identities renewed."""
    layout = SecurityDir(out)
    if not layout.ca.certificate.exists():
        raise ValueError(f"{out} is not a deployment directory: no {layout.ca.certificate}")
    soon = dt.datetime.now(dt.UTC) + dt.timedelta(days=within_days)
    due = [n for n in (*SERVER_ROLES, *layout.robots()) if expires(layout.identity(n).certificate) <= soon]
    if not due:
        return []
    ca = signing_ca(layout, ca_key)
    for name in due:
        renew(ca, layout.identity(name), dt.timedelta(days=days))
        say(f"renewed {name} (until {expires(layout.identity(name).certificate):%Y-%m-%d})")
    ca_end = expires(layout.ca.certificate)
    if ca_end <= soon:
        say(f"the CA itself ends {ca_end:%Y-%m-%d}: plan a new CA (pact security init into a new directory)")
    return due
