"""Kubernetes Secrets from a secure deployment directory, for deploy/k8s/ to mount.

One Secret per server identity, ``pact-<identity>`` (its certificate, private key and Zenoh
configs), and ``pact-ca`` with the CA certificate alone: the CA key never leaves the directory.
Robots' identities stay out; robots are not in the cluster.
"""

from __future__ import annotations

import base64
from pathlib import Path
from typing import Any

import yaml

from server.security.layout import CONTAINER_UIDS, SecurityDir

# Where deploy/k8s/ mounts the Secrets: `pact security init --mount` must have named it.
K8S_MOUNT = Path("/security")
CA_SECRET = "pact-ca"


def secret_name(identity: str) -> str:
    return f"pact-{identity}"


def secret(name: str, files: dict[str, bytes]) -> dict[str, Any]:
    """An Opaque Secret holding ``files`` (name -> content)."""
    data = {key: base64.b64encode(value).decode() for key, value in sorted(files.items())}
    return {"apiVersion": "v1", "kind": "Secret", "metadata": {"name": name}, "type": "Opaque", "data": data}


def secret_manifests(layout: SecurityDir) -> list[dict[str, Any]]:
    """``pact-ca`` and one Secret per server identity of ``layout``; raises ValueError when its
    configs do not name files under :data:`K8S_MOUNT`, where the Pods will see them."""
    config = layout.config("backbone")
    if not config.exists():
        raise ValueError(f"{layout.root} holds no identities (run `pact security init --mount {K8S_MOUNT}` first)")
    if f"{K8S_MOUNT}/backbone/" not in config.read_text():
        raise ValueError(f"{layout.root} was issued for another mount; re-run `pact security init --mount {K8S_MOUNT}`")
    manifests = [secret(CA_SECRET, {"ca.pem": layout.ca.certificate.read_bytes()})]
    for identity in CONTAINER_UIDS:
        directory = layout.root / identity
        files = {path.name: path.read_bytes() for path in sorted(directory.iterdir()) if path.is_file()}
        manifests.append(secret(secret_name(identity), files))
    return manifests


def secrets_yaml(layout: SecurityDir) -> str:
    return yaml.safe_dump_all(secret_manifests(layout), sort_keys=False)
