"""deploy/k8s/: what holds without a cluster (tests/test_images.py runs them under podman kube play).

Every manifest passes the Kubernetes schemas (kubernetes-validate, strict); each Deployment
runs a real `pact` command as its identity's user, mounts the CA certificate and its own
identity's Secret (those `pact security k8s-secrets` writes, never the CA key), and has probes
and resource requests; the monitor is scraped; the backbone has the two replicas of failover.
"""

from __future__ import annotations

import base64
import subprocess
import sys

import kubernetes_validate
import pytest
import yaml
from server_fixtures import ROOT

from server.security.deployment import init_deployment
from server.security.kubernetes import CA_SECRET, K8S_MOUNT, secret_manifests, secret_name
from server.security.layout import CONTAINER_GID, CONTAINER_UIDS

K8S = ROOT / "deploy" / "k8s"
MANIFESTS = sorted(p for p in K8S.glob("*.yaml") if p.name != "kustomization.yaml")
DOCS = [doc for path in MANIFESTS for doc in yaml.safe_load_all(path.read_text())]
DEPLOYMENTS = {doc["metadata"]["name"]: doc for doc in DOCS if doc["kind"] == "Deployment"}
GATEWAY_TOKEN_SECRET = "pact-gateway-token"


def pod(name: str) -> dict:
    return DEPLOYMENTS[name]["spec"]["template"]["spec"]


@pytest.mark.parametrize("doc", DOCS, ids=lambda d: f"{d['kind']}/{d['metadata']['name']}")
def test_manifest_passes_the_kubernetes_schema(doc):
    kubernetes_validate.validate(doc, kubernetes_validate.latest_version(), strict=True)


def test_kustomization_lists_every_manifest():
    kustomization = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert sorted(kustomization["resources"]) == [p.name for p in MANIFESTS]


def test_every_serving_role_is_deployed_with_probes_and_requests():
    roles = {"router", "backbone", "head-policy", "head-odometry", "head-mapping", "monitor", "gateway"}
    assert set(DEPLOYMENTS) == {f"pact-{role}" for role in roles}
    assert DEPLOYMENTS["pact-backbone"]["spec"]["replicas"] == 2
    for name in DEPLOYMENTS:
        (container,) = pod(name)["containers"]
        assert container["livenessProbe"] and container["readinessProbe"], name
        assert {"cpu", "memory"} <= set(container["resources"]["requests"]), name
        assert container["image"] == "pact-serving:latest", name
    annotations = DEPLOYMENTS["pact-monitor"]["spec"]["template"]["metadata"]["annotations"]
    assert annotations["prometheus.io/scrape"] == "true"
    monitor_args = pod("pact-monitor")["containers"][0]["args"]
    assert annotations["prometheus.io/port"] == monitor_args[monitor_args.index("--metrics-port") + 1]
    gateway = pod("pact-gateway")["containers"][0]
    assert gateway["readinessProbe"]["httpGet"]["path"] == "/v2/health/ready"


@pytest.mark.parametrize("name", sorted(DEPLOYMENTS))
def test_each_deployment_runs_as_its_identity_with_its_own_secret(name):
    spec = pod(name)
    (container,) = spec["containers"]
    config = next(e["value"] for e in container["env"] if e["name"] == "ZENOH_CONFIG")
    identity = config.split("/")[2]  # /security/<identity>/zenoh.json5
    assert config == f"{K8S_MOUNT}/{identity}/zenoh.json5"
    assert spec["securityContext"]["runAsUser"] == CONTAINER_UIDS[identity]
    assert spec["securityContext"]["runAsGroup"] == CONTAINER_GID
    secrets = {v["name"]: v["secret"]["secretName"] for v in spec["volumes"]}
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    expected = {f"{K8S_MOUNT}/ca": CA_SECRET, f"{K8S_MOUNT}/{identity}": secret_name(identity)}
    if name == "pact-gateway":
        expected[f"{K8S_MOUNT}/gateway-token"] = GATEWAY_TOKEN_SECRET
    assert {mounts[volume]: secret for volume, secret in secrets.items()} == expected
    # podman 4.3's kube play crashes on a Secret volume without an explicit `optional`.
    assert all(v["secret"]["optional"] is False for v in spec["volumes"])


@pytest.mark.parametrize("name", sorted(DEPLOYMENTS))
def test_each_deployment_command_exists(name):
    (container,) = pod(name)["containers"]
    argv = [sys.executable, "-m", "pact", *container["args"], "--help"]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr


def test_k8s_secrets_hold_each_identity_and_never_the_ca_key(tmp_path):
    layout = init_deployment(tmp_path / "sec", ["robot1"], "tls/pact-router:7447", mount=K8S_MOUNT)
    manifests = secret_manifests(layout)
    for doc in manifests:
        kubernetes_validate.validate(doc, kubernetes_validate.latest_version(), strict=True)
    by_name = {doc["metadata"]["name"]: doc["data"] for doc in manifests}
    assert set(by_name) == {CA_SECRET, *(secret_name(i) for i in CONTAINER_UIDS)}  # no robot
    assert set(by_name[CA_SECRET]) == {"ca.pem"}
    ca_key = layout.ca.private_key.read_bytes()
    for data in by_name.values():
        assert all(base64.b64decode(value) != ca_key for value in data.values())
    assert (
        base64.b64decode(by_name[secret_name("backbone")]["key.pem"])
        == layout.identity("backbone").private_key.read_bytes()
    )
    # Every Secret a Deployment mounts is one of them (or the gateway's token, made by hand).
    mounted = {v["secret"]["secretName"] for name in DEPLOYMENTS for v in pod(name)["volumes"]}
    assert mounted == set(by_name) | {GATEWAY_TOKEN_SECRET}


def test_k8s_secrets_refuse_a_directory_issued_for_another_mount(tmp_path):
    init_deployment(tmp_path / "sec", ["robot1"], "tls/pact-router:7447")
    argv = [sys.executable, "-m", "pact", "security", "k8s-secrets", "--out", str(tmp_path / "sec")]
    result = subprocess.run(argv, capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 2
    assert "--mount /security" in result.stderr and "Traceback" not in result.stderr
