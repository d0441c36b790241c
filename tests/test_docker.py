"""docker/: what can be checked without a Docker engine.

- hadolint passes on every Dockerfile;
- every compose service's command exists (`pact <command> --help` exits 0);
- the compose topology itself, run as local processes: the router service's command, then
  every server service's command with the router's address pointed at loopback, their
  healthcheck commands, and a robot in client mode that gets an action back for each scan;
- the same for the secure variant (compose.secure.yaml over compose.yaml): identities from
  `pact security init` in a temporary folder standing in for the /security mount, each
  service's $ZENOH_CONFIG, mTLS to the router and its access control.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from server_fixtures import ROOT, free_port, small_bundle, wait_until  # noqa: F401

from clients.client import PactClient
from server.security.layout import CONTAINER_GID, CONTAINER_UIDS, ROBOT_UID
from server.transport import ZenohOptions

DOCKER = ROOT / "docker"


class ComposeLoader(yaml.SafeLoader):
    """YAML with Compose's merge tags: ``!override`` replaces what the file below set."""


ComposeLoader.add_constructor("!override", lambda loader, node: loader.construct_sequence(node))
COMPOSE = yaml.safe_load((DOCKER / "compose.yaml").read_text())
SERVICES = COMPOSE["services"]
ROUTER_ADDRESS = "tcp/router:7447"
# compose.secure.yaml's services override compose.yaml's keys (compose merges them so).
SECURE = yaml.load((DOCKER / "compose.secure.yaml").read_text(), ComposeLoader)["services"]
SECURE_SERVICES = {name: {**service, **SECURE.get(name, {})} for name, service in SERVICES.items()}
SECURE_ROUTER_ADDRESS = "tls/router:7447"
SECURITY_DIR = "${PACT_SECURITY_DIR:-./security}"  # the host folder compose.secure.yaml mounts


def pact_argv(args: list[str]) -> list[str]:
    return [sys.executable, "-m", "pact", *args]


def test_hadolint_passes_on_every_dockerfile():
    hadolint = shutil.which("hadolint") or str(Path(sys.executable).parent / "hadolint")
    dockerfiles = sorted(DOCKER.glob("Dockerfile*"))
    assert dockerfiles
    for dockerfile in dockerfiles:
        result = subprocess.run([hadolint, str(dockerfile)], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, f"{dockerfile.name}:\n{result.stdout}{result.stderr}"


def test_compose_services_are_complete_and_stated():
    expected = {"router", "backbone", "head-policy", "head-odometry", "head-mapping", "monitor", "gateway", "robot"}
    assert expected <= set(SERVICES)
    for name, service in SERVICES.items():
        assert service["command"][0] in {"serve", "robot"}, name
        assert service.get("restart"), f"{name} states no restart policy"
        assert service.get("deploy", {}).get("resources", {}).get("limits") or name == "robot", name
    assert SERVICES["robot"]["profiles"] == ["smoke"]
    for name in expected - {"router", "robot"}:
        assert ROUTER_ADDRESS in SERVICES[name]["command"], f"{name} does not connect to the router"


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_each_service_command_exists(name):
    command = SERVICES[name]["command"]
    result = subprocess.run(pact_argv([*command, "--help"]), capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Usage" in result.stdout


def test_secure_variant_gives_every_service_its_identity_and_tls():
    assert set(SECURE) == set(SERVICES)
    for name, service in SECURE.items():
        identity = service["environment"]["ZENOH_CONFIG"].split("/")[2]  # /security/<identity>/zenoh.json5
        # The CA certificate and its own identity, nothing else (never the CA key), as its own user.
        assert service["volumes"] == [
            f"{SECURITY_DIR}/ca/ca.pem:/security/ca/ca.pem:ro",
            f"{SECURITY_DIR}/{identity}:/security/{identity}:ro",
        ], name
        assert service["user"] == f"{CONTAINER_UIDS.get(identity, ROBOT_UID)}:{CONTAINER_GID}", name
        assert not any(arg.startswith("tcp/") for arg in service["command"]), name
    assert f"--gid {CONTAINER_GID} pact" in (DOCKER / "Dockerfile").read_text()  # the image's group
    assert "PACT_GATEWAY_TOKEN" in SECURE["gateway"]["environment"]


def local_command(
    command: list[str], router: str, bundle: Path, ports: dict[str, int], security: Path | None = None
) -> list[str]:
    """A compose command as it runs on this machine: loopback router, test bundle, free ports,
    (``security``) the /security mount's files in this folder."""
    out = []
    for arg in command:
        if security is not None and arg.startswith("/security/"):
            arg = str(security) + arg[len("/security") :]
        for address in (ROUTER_ADDRESS, "tcp/0.0.0.0:7447", "tcp/127.0.0.1:7447"):
            arg = arg.replace(address, router)
        for address in (SECURE_ROUTER_ADDRESS, "tls/0.0.0.0:7447", "tls/localhost:7447"):
            arg = arg.replace(address, router)
        arg = {"/bundle": str(bundle), "0.0.0.0": "127.0.0.1"}.get(arg, arg)
        if arg == "--insecure":  # the container's all-interfaces listen: here it is loopback
            continue
        out.append(arg)
    for flag, port in ports.items():
        if flag in out:
            out[out.index(flag) + 1] = str(port)
    return out


@pytest.mark.timeout(150)
def test_compose_topology_as_local_processes_serves_a_robot(small_bundle, tmp_path):  # noqa: F811
    router = f"tcp/127.0.0.1:{free_port()}"
    robot = ZenohOptions(mode="client", connect=[router])
    run_topology(SERVICES, router, small_bundle, tmp_path, robot, lambda name: {}, None)


@pytest.mark.timeout(150)
def test_secure_compose_topology_as_local_processes_serves_a_robot(small_bundle, tmp_path):  # noqa: F811
    from server.security.deployment import init_deployment

    router = f"tls/localhost:{free_port()}"
    layout = init_deployment(tmp_path / "security", ["robot1", "lan-robot"], router)

    def env(name: str) -> dict[str, str]:
        """The service's $ZENOH_CONFIG, its /security mount pointed at the temporary folder."""
        config = SECURE_SERVICES[name]["environment"]["ZENOH_CONFIG"]
        return {"ZENOH_CONFIG": config.replace("/security", str(layout.root), 1)}

    robot = ZenohOptions(mode="client", connect=[router], config_file=layout.config("lan-robot"))
    run_topology(SECURE_SERVICES, router, small_bundle, tmp_path, robot, env, layout.root)


def run_topology(
    services: dict, router: str, bundle: Path, tmp_path: Path, robot_options, env, security: Path | None
) -> None:
    """Every service of a compose file as a local process (``env(name)``: its extra environment),
    healthy by its own healthcheck, then a robot that gets an action back for each scan."""
    import os

    ports = {"--port": free_port(), "--metrics-port": free_port()}
    names = ["router", "backbone", "head-policy", "head-odometry", "head-mapping", "monitor", "gateway"]
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str) -> None:
        argv = pact_argv(local_command(services[name]["command"], router, bundle, ports))
        log = open(tmp_path / f"{name}.log", "wb")
        environ = {**os.environ, **env(name)}
        procs[name] = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, env=environ)

    def healthy(name: str) -> bool:
        test = services[name]["healthcheck"]["test"]
        assert test[0] == "CMD" and test[1] == "pact"
        argv = pact_argv(local_command(test[2:], router, bundle, ports, security))
        environ = {**os.environ, **env(name)}
        return subprocess.run(argv, cwd=ROOT, capture_output=True, timeout=30, env=environ).returncode == 0

    try:
        # Compose starts the router first (`depends_on: service_healthy`); the backbone is started
        # before it here to show that a client-mode server waits for its router instead of exiting.
        start("backbone")
        assert not healthy("router")
        start("router")
        wait_until(lambda: healthy("router"), 60, "router healthcheck", every=0.5)
        for name in names[2:]:
            start(name)
        for name in names:
            wait_until(lambda name=name: healthy(name), 60, f"{name} healthcheck", every=0.5)

        with PactClient("lan-robot", robot_options, outputs=("action",)) as robot:
            rng = np.random.default_rng(0)
            got = []
            for seq in range(5):
                robot.publish_scan(seq, rng.uniform(0.5, 9.5, 720).astype(np.float32), 0.0)
                reply = robot.wait("action", seq, timeout_s=10.0)
                got.append(reply is not None)
            assert all(got), f"actions received per scan: {got}"
    finally:
        for proc in procs.values():
            proc.terminate()
        for name, proc in procs.items():
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
                pytest.fail(f"{name} did not stop on SIGTERM:\n{(tmp_path / f'{name}.log').read_text()[-2000:]}")


def test_the_dockerfile_healthcheck_is_a_real_pact_command():
    text = (DOCKER / "Dockerfile").read_text()
    command = json.loads(re.search(r"HEALTHCHECK[^\n]*\\\n\s*CMD (\[.*\])", text).group(1))
    assert command[0] == "pact"
    result = subprocess.run([sys.executable, "-m", "pact", *command[1:], "--help"], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
