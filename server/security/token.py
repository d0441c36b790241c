"""The gateway's bearer token: where it comes from and when it is required.

HTTP is not Zenoh, so the mTLS identities do not reach it; a gateway bound beyond loopback
answers only requests carrying ``Authorization: Bearer <token>`` (``/healthz`` stays open for
load balancers and container health checks). On loopback a token is optional.
"""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

TOKEN_ENV = "PACT_GATEWAY_TOKEN"
MIN_TOKEN_CHARS = 16


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` keeps the gateway on this machine (0.0.0.0 and names do not)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def load_token(token_file: Path | None) -> str | None:
    """The token from ``token_file`` (its first line), else ``$PACT_GATEWAY_TOKEN``, else None."""
    text = token_file.read_text() if token_file else os.environ.get(TOKEN_ENV, "")
    token = next((line.strip() for line in text.splitlines() if line.strip()), "")
    if token and len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"the gateway token must have at least {MIN_TOKEN_CHARS} characters")
    return token or None


def required_token(host: str, token_file: Path | None) -> str | None:
    """The token the gateway on ``host`` enforces; beyond loopback one is required."""
    token = load_token(token_file)
    if token is None and not is_loopback(host):
        raise ValueError(
            f"the gateway binds {host}, beyond loopback: give it a bearer token (--token-file FILE or ${TOKEN_ENV})"
        )
    return token
