"""The container images built and run for real, with podman (slow: CI runs them).

- `docker/images.sh` (what `make images` runs) builds pact-train and pact-serving; the serving
  image is at most 400 MB and its own check (docker/check_serving.py) passes inside it;
- deploy/k8s/ runs under `podman kube play` over mTLS with its Secrets, and a robot on this host
  is answered every scan for 10 s through it;
- docker/compose.yaml runs under podman-compose: a robot on this host is served every scan for
  10 s, the HEALTHCHECKs say healthy, then unhealthy once the backbone stops serving (frozen),
  and a `kill -9` of the backbone's process is restarted by the restart policy and the robot is
  served again; with compose.secure.yaml over it, a robot with its own certificate is served.
"""

from __future__ import annotations

import base64
import json
import os
import secrets
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from server_fixtures import ROOT, Driver, RobotFleet, wait_until

from loadtests.containers import ComposeStack, podman, podman_env

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(shutil.which("podman") is None, reason="podman is not installed (make install adds it as root)"),
]
SERVING_IMAGE = "pact-serving:latest"
MAX_SERVING_BYTES = 400e6


@pytest.fixture(scope="module")
def images() -> None:
    """Both images, built as `make images` builds them (cached layers make a rebuild quick)."""
    result = subprocess.run(
        ["bash", "docker/images.sh"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=1500,
        env={**podman_env(), "ENGINE": "podman"},
    )
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    assert "images: pact-serving:latest" in result.stdout


@pytest.mark.timeout(1800)
def test_serving_image_is_slim_and_holds_no_torch_or_simulator(images):
    size = int(podman("image", "inspect", "--format", "{{.Size}}", SERVING_IMAGE).stdout)
    assert size <= MAX_SERVING_BYTES, f"pact-serving is {size / 1e6:.0f} MB"
    check = podman("run", "--rm", "--entrypoint", "python", SERVING_IMAGE, "/opt/pact/check_serving.py", check=False)
    assert check.returncode == 0, check.stdout + check.stderr
    torch = podman("run", "--rm", "--entrypoint", "python", SERVING_IMAGE, "-c", "import torch", check=False)
    assert "No module named 'torch'" in torch.stderr
    # The train image has what the serving one leaves out, and exported the bundle the serving one serves.
    train = podman("run", "--rm", "--entrypoint", "python", "pact-train:latest", "-c", "import torch, sim.simulator")
    assert train.returncode == 0


@pytest.fixture
def compose_stack(images, tmp_path):
    with ComposeStack(tmp_path) as stack:
        yield stack


def drive(driver: Driver, robot: str, seconds: float, rate_hz: float = 13.0) -> None:
    """``seconds`` of scans at ``rate_hz``, then every one of them answered with an action."""
    driver.scans([robot], rounds=int(seconds * rate_hz), rate_hz=rate_hz)
    driver.wait_outputs([robot], topics=("action",), timeout=15)


@pytest.mark.timeout(1800)
def test_compose_stack_under_podman_serves_a_robot_and_restarts_a_killed_backbone(compose_stack):
    stack = compose_stack
    try:
        stack.wait_healthy()
        fleet = RobotFleet(f"tcp/127.0.0.1:{stack.router_port}", ["r1"])
        fleet.handshake(topics=("action",))
        driver = Driver(fleet)
        drive(driver, "r1", seconds=10)  # 130 scans, each answered

        # Frozen, the backbone still runs but serves nothing: its health check turns unhealthy.
        backbone = stack.main_process("backbone")
        os.kill(backbone, signal.SIGSTOP)
        wait_until(
            lambda: stack.healthy("backbone") is False and stack.health("backbone") == "unhealthy",
            90,
            "the frozen backbone reported unhealthy",
            every=1.0,
        )

        # kill -9: the restart policy brings it back, and the robot is served again.
        restarts = stack.restarts("backbone")
        os.kill(backbone, signal.SIGKILL)
        wait_until(lambda: stack.restarts("backbone") > restarts, 60, "the backbone container restarted", every=0.5)
        wait_until(lambda: stack.healthy("backbone"), 90, "the restarted backbone healthy", every=1.0)
        fleet.handshake(topics=("action",))
        first = driver.seq["r1"]
        driver.scans(["r1"], rounds=26)
        wait_until(
            lambda: {a.seq for a in fleet.outputs("r1", "action")} >= set(range(first, driver.seq["r1"])),
            15,
            "every scan after the restart answered",
        )
        fleet.close()
    except AssertionError as err:
        raise AssertionError(f"{err}\n{stack.logs()}") from None


class KubeStack:
    """deploy/k8s/ under `podman kube play` on a network of its own. podman has no Services: each
    manifest is played with its Service's name as its pods' network alias, and the router gets
    a fixed address, which its certificate names, so a robot on this host can dial it. podman
    4.3 re-encodes a Secret's data into its volume (the files read as base64), so each Secret
    `pact security k8s-secrets` makes is written out as a folder of its files and mounted from
    there: the Pods see the same files at the same paths."""

    FILES = {
        "router.yaml": "pact-router",
        "backbone.yaml": None,
        "heads.yaml": None,
        "monitor.yaml": "pact-monitor",
        "gateway.yaml": "pact-gateway",
    }

    def __init__(self, tmp_path: Path):
        from server.security.deployment import init_deployment
        from server.security.kubernetes import K8S_MOUNT, secret, secret_manifests

        a, b = secrets.randbelow(100) + 100, secrets.randbelow(250) + 1
        self.network, self.subnet = f"pact-kube-{secrets.token_hex(3)}", f"10.{a}.{b}.0/24"
        self.router_ip = f"10.{a}.{b}.10"
        self.layout = init_deployment(tmp_path / "sec", ["robot1"], "tls/pact-router:7447", [self.router_ip], K8S_MOUNT)
        token = secret("pact-gateway-token", {"token": secrets.token_hex(16).encode()})
        self.secrets = tmp_path / "secrets"
        for doc in [*secret_manifests(self.layout), token]:
            folder = self.secrets / doc["metadata"]["name"]
            folder.mkdir(parents=True)
            for key, value in doc["data"].items():
                (folder / key).write_bytes(base64.b64decode(value))
        self.manifests = tmp_path / "k8s"
        self.manifests.mkdir()
        for name in self.FILES:
            docs = list(yaml.safe_load_all((ROOT / "deploy" / "k8s" / name).read_text()))
            for doc in docs:
                for volume in doc["spec"].get("template", {}).get("spec", {}).get("volumes", []):
                    secret_name = volume.pop("secret")["secretName"]
                    volume["hostPath"] = {"path": str(self.secrets / secret_name), "type": "Directory"}
            (self.manifests / name).write_text(yaml.safe_dump_all(docs))

    def up(self) -> None:
        podman("network", "create", "--subnet", self.subnet, self.network)
        for name, alias in self.FILES.items():
            network = f"{self.network}:alias={alias}" if alias else self.network
            extra = ["--ip", self.router_ip] if name == "router.yaml" else []
            podman("kube", "play", "--network", network, *extra, str(self.manifests / name), timeout=180)

    def down(self) -> None:
        for name in reversed(self.FILES):
            podman("kube", "down", str(self.manifests / name), check=False)
        podman("network", "rm", "-f", self.network, check=False)

    def robot_options(self, tmp_path: Path):
        """robot1's identity as this host sees its files, dialling the router's address."""
        from server.security.layout import SecurityDir, zenoh_config
        from server.transport import ZenohOptions

        config = zenoh_config(SecurityDir(self.layout.root), "robot1", f"tls/{self.router_ip}:7447", ["robot1"])
        path = tmp_path / "robot1.json5"
        path.write_text(json.dumps(config))
        return ZenohOptions(config_file=path)

    def logs(self) -> str:
        pods = podman("pod", "ps", "--format", "{{.Name}}", check=False).stdout.split()
        out = []
        for pod in pods:
            for container in podman(
                "ps", "-a", "--filter", f"pod={pod}", "--format", "{{.Names}}", check=False
            ).stdout.split():
                tail = podman("logs", "--tail", "15", container, check=False)
                out.append(f"--- {container}\n{tail.stdout}{tail.stderr}")
        return "\n".join(out)


def keeps_answering(client, first: int, seconds: float, within_s: float, rate_hz: float = 13.0) -> int:
    """Publish ``seconds`` of scans from seq ``first``; every one published more than
    ``within_s`` after the first is answered. Returns the next seq."""
    ranges, seqs = np.full(720, 4.0, np.float32), range(first, first + int(seconds * rate_hz))
    for seq in seqs:
        client.publish_scan(seq, ranges, 0.0)
        time.sleep(1 / rate_hz)
    late = set(range(first + int(within_s * rate_hz), seqs.stop))
    wait_until(lambda: late <= set(client.replies("action")), 10, f"an action for scans {min(late)}..{max(late)}")
    return seqs.stop


@pytest.mark.timeout(1800)
def test_kubernetes_manifests_under_podman_kube_play_serve_a_robot(images, tmp_path):
    from security_fixtures import served_end_to_end

    from clients.client import PactClient

    stack, client = KubeStack(tmp_path), None
    try:
        stack.up()
        client = PactClient("robot1", stack.robot_options(tmp_path), outputs=("action",))
        assert client.wait_served(120), "no backbone subscribed to robot1's scans"
        served_end_to_end(client, topics=("action",), timeout_s=60)
        ranges, rate_hz = np.full(720, 4.0, np.float32), 13.0
        seqs = range(int(10 * rate_hz))  # 10 s of scans, each answered
        for seq in seqs:
            client.publish_scan(seq, ranges, 0.0)
            time.sleep(1 / rate_hz)
        wait_until(lambda: set(seqs) <= set(client.replies("action")), 15, "an action for every scan")
        for pod in ("pact-router-pod-0", "pact-backbone-pod-0", "pact-head-policy-pod-0", "pact-monitor-pod-0"):
            container = podman("ps", "--filter", f"pod={pod}", "--format", "{{.Names}}").stdout.split()
            health = [c for c in container if not c.endswith("-infra")]
            assert health and all(podman("healthcheck", "run", c, check=False).returncode == 0 for c in health), pod
        # The two backbone replicas fail over: kill -9 each in turn (one of them serves robot1),
        # and robot1 is answered again within 3 s while the killed one restarts.
        seq = seqs.stop
        for replica in ("pact-backbone-pod-0-backbone", "pact-backbone-pod-1-backbone"):
            # From the host, as a crash or the OOM killer would (podman restarts no `podman kill`).
            os.kill(int(podman("inspect", "--format", "{{.State.Pid}}", replica).stdout), signal.SIGKILL)
            seq = keeps_answering(client, seq, seconds=6.0, within_s=3.0)
            wait_until(
                lambda r=replica: podman("healthcheck", "run", r, check=False).returncode == 0,
                90,
                f"{replica} restarted and healthy",
                every=1.0,
            )
    except AssertionError as err:
        raise AssertionError(f"{err}\n{stack.logs()}") from None
    finally:
        if client is not None:
            client.close()
        stack.down()


@pytest.mark.timeout(1800)
def test_secure_compose_stack_under_podman_serves_a_robot_over_mtls(images, tmp_path):
    """compose.yaml + compose.secure.yaml: each service as its identity's user with only its own
    files mounted (`pact security init --chown`), a host robot on its own certificate."""
    from security_fixtures import served_end_to_end

    from clients.client import PactClient
    from server.security.deployment import init_deployment
    from server.security.layout import SecurityDir, zenoh_config
    from server.transport import ZenohOptions

    layout = init_deployment(tmp_path / "security", ["robot1"], "tls/router:7447", mount=Path("/security"))
    layout.chown_for_containers()
    stack = ComposeStack(tmp_path, ("compose.yaml", "compose.secure.yaml"), PACT_SECURITY_DIR=str(layout.root))
    robot = tmp_path / "robot1.json5"  # robot1's identity as this host sees its files
    config = zenoh_config(SecurityDir(layout.root), "robot1", f"tls/localhost:{stack.router_port}", ["robot1"])
    robot.write_text(json.dumps(config))
    with stack:
        client = PactClient("robot1", ZenohOptions(config_file=robot), outputs=("action",))
        try:
            stack.wait_healthy()
            assert client.wait_served(60), "no backbone subscribed to robot1's scans"
            served_end_to_end(client, topics=("action",), timeout_s=60)
            ranges, rate_hz = np.full(720, 4.0, np.float32), 13.0
            seqs = range(int(10 * rate_hz))
            for seq in seqs:
                client.publish_scan(seq, ranges, 0.0)
                time.sleep(1 / rate_hz)
            wait_until(lambda: set(seqs) <= set(client.replies("action")), 15, "an action for every scan")
        except AssertionError as err:
            raise AssertionError(f"{err}\n{stack.logs()}") from None
        finally:
            client.close()
