"""The files of one secure deployment (`pact security init --out DIR`) and their Zenoh configs.

    DIR/ca/ca.pem, ca.key               the CA (keep ca.key offline once the fleet is issued)
    DIR/<identity>/cert.pem, key.pem    one per server role and per robot (common name = identity)
    DIR/<identity>/zenoh.json5          its Zenoh config: mTLS, TLS links only; the router's also
                                        holds the access control (server.security.acl)
    DIR/router/probe.json5              the router's identity as a client, for its health check (the
                                        access control in a client would filter its own queries)
    DIR/robots.json                     the robots the access control admits

Every identity but the router is a Zenoh client of the router: the router is the one place the
access control is enforced, and a client cannot open links that bypass it. This module does
not import ``cryptography`` (only ``certs`` does), so `pact up --secure` needs only paths.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.security.acl import SERVER_ROLES, access_control, check_robot_ids
from server.security.limits import router_limits, router_link_rx

DEFAULT_ROUTER_ENDPOINT = "tls/localhost:7447"
# Each identity's user id in the containers (docker/compose.secure.yaml runs each service as its
# identity's): a process can read its own private key and no other. Robots share one.
CONTAINER_UIDS = {"router": 10010, "backbone": 10011, "head": 10012, "monitor": 10013, "gateway": 10014}
ROBOT_UID = 10020
CONTAINER_GID = 10001  # the image's `pact` group (docker/Dockerfile)


@dataclass(frozen=True)
class KeyPair:
    """Where one identity's PEM files lie."""

    certificate: Path
    private_key: Path


@dataclass(frozen=True)
class SecurityDir:
    """Paths inside one deployment directory. ``mount``: where processes will see ``root``
    (a container's bind mount); the configs name files under it. Default: ``root`` itself."""

    root: Path
    mount: Path | None = None

    @property
    def ca(self) -> KeyPair:
        return KeyPair(self.root / "ca" / "ca.pem", self.root / "ca" / "ca.key")

    def identity(self, name: str) -> KeyPair:
        return KeyPair(self.root / name / "cert.pem", self.root / name / "key.pem")

    def config(self, name: str) -> Path:
        return self.root / name / "zenoh.json5"

    @property
    def router_probe_config(self) -> Path:
        return self.root / "router" / "probe.json5"

    @property
    def robots_file(self) -> Path:
        return self.root / "robots.json"

    def robots(self) -> list[str]:
        return json.loads(self.robots_file.read_text()) if self.robots_file.exists() else []

    @property
    def router_rate_file(self) -> Path:
        return self.root / "router-rate.json"

    def router_rate(self) -> float:
        """The router's per-robot rate limit, Hz (0: none; server.security.limits)."""
        return json.loads(self.router_rate_file.read_text()) if self.router_rate_file.exists() else 0.0

    def chown_for_containers(self) -> None:
        """Each identity's directory and files to its container user (:data:`CONTAINER_UIDS`,
        robots :data:`ROBOT_UID`): the one process that may read a private key is its own. The CA
        key stays with the user running this (and belongs offline)."""
        for name in (*CONTAINER_UIDS, *self.robots()):
            uid = CONTAINER_UIDS.get(name, ROBOT_UID)
            directory = self.root / name
            for path in (directory, *directory.iterdir()):
                os.chown(path, uid, CONTAINER_GID)

    def seen(self, path: Path) -> str:
        """``path`` as the processes see it."""
        base = self.mount or self.root.resolve()
        return str(base / path.resolve().relative_to(self.root.resolve()))


SECURE_LINKS = ("tls", "quic")


def zenoh_config(
    layout: SecurityDir,
    name: str,
    router_endpoint: str,
    robots: list[str],
    client: bool = True,
    router_rate_hz: float = 0.0,
) -> dict[str, Any]:
    """Identity ``name``'s Zenoh config: a client of the router at ``router_endpoint``, waiting
    until it is up; or (``client`` False, the router) listening there with the access control
    and the limits (a per-robot rate with ``router_rate_hz``)."""
    pair = layout.identity(name)
    tls = {
        "root_ca_certificate": layout.seen(layout.ca.certificate),
        "enable_mtls": True,
        # Every identity can connect (the router too: its health probe is a client).
        "connect_certificate": layout.seen(pair.certificate),
        "connect_private_key": layout.seen(pair.private_key),
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,  # an ended certificate ends its links too (renew before)
    }
    # QUIC carries the same TLS (certificates, mTLS, names), so a robot may take either link.
    link = {"protocols": list(SECURE_LINKS), "tls": tls}
    conf: dict[str, Any] = {"scouting": {"multicast": {"enabled": False}}, "transport": {"link": link}}
    if not client:
        tls.update(listen_certificate=layout.seen(pair.certificate), listen_private_key=layout.seen(pair.private_key))
        link["rx"] = router_link_rx()
        conf.update(mode="router", listen={"endpoints": [router_endpoint]}, access_control=access_control(robots))
        conf.update(router_limits(robots, router_rate_hz))  # cut at the router (server.security.limits)
    else:
        conf.update(mode="client", connect={"endpoints": [router_endpoint], "timeout_ms": -1})
    return conf


def write_configs(
    layout: SecurityDir,
    robots: list[str],
    router_endpoint: str = DEFAULT_ROUTER_ENDPOINT,
    router_rate_hz: float | None = None,
) -> None:
    """Every identity's config and the robot list (the router's access control names them all);
    ``router_rate_hz`` None keeps the deployment's router rate limit."""
    check_robot_ids(robots)
    if router_rate_hz is not None:
        layout.router_rate_file.write_text(json.dumps(float(router_rate_hz)) + "\n")
    rate = layout.router_rate()

    def write(path: Path, conf: dict[str, Any]) -> None:
        path.write_text(json.dumps(conf, indent=2) + "\n")

    for name in (*SERVER_ROLES, *robots):
        router = name == "router"
        write(layout.config(name), zenoh_config(layout, name, router_endpoint, robots, not router, rate))
    write(layout.router_probe_config, zenoh_config(layout, "router", router_endpoint, robots))
    layout.robots_file.write_text(json.dumps(robots) + "\n")
