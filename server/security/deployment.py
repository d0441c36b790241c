"""Issue (or update) one deployment directory: what `pact security init` does, also called by
the load test's secure run."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

from server.security.acl import SERVER_ROLES, check_robot_ids
from server.security.certs import ROUTER_HOSTS, VALID_DAYS, create_ca, issue
from server.security.layout import DEFAULT_ROUTER_ENDPOINT, SecurityDir, write_configs


def init_deployment(
    out: Path,
    robots: Sequence[str],
    router_endpoint: str = DEFAULT_ROUTER_ENDPOINT,
    hosts: Sequence[str] = (),
    mount: Path | None = None,
    reissue: Sequence[str] = (),
    days: int = VALID_DAYS,
    say: Callable[[str], None] = lambda _: None,
) -> SecurityDir:
    """A CA (kept when ``out`` has one), a certificate per server role and robot (kept when
    present, replaced for ``reissue``), and every identity's config. Robots no longer listed lose
    their directory and their place in the access control."""
    fleet = check_robot_ids(list(robots))
    layout = SecurityDir(out, mount)
    if not layout.ca.private_key.exists():
        create_ca(layout.ca, days)
        say(f"new CA: {layout.ca.certificate}")
    for gone in sorted(set(layout.robots()) - set(fleet)):
        shutil.rmtree(out / gone, ignore_errors=True)
        say(f"removed robot {gone}: the access control no longer admits it")
    for name in (*SERVER_ROLES, *fleet):
        if name in reissue or not layout.identity(name).certificate.exists():
            issue(layout.ca, name, layout.identity(name), (*ROUTER_HOSTS, *hosts) if name == "router" else (), days)
            say(f"issued {name}")
    write_configs(layout, fleet, router_endpoint)
    return layout
