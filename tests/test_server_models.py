"""Model lifecycle: versions of a model repository served side by side, robots moved between
them without a missed scan, canaries, rollback (server/models.py, server/protocol/models.py).

The stack tests run the real `pact up --models` and the real `pact model` CLI, with robots
publishing scans at 13 Hz and checking which version answered each one."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from pathlib import Path

import httpx
import pytest
from server_fixtures import Driver, RobotFleet, wait_until

from clients.stack import endpoint
from loadtests.upstack import UpStack
from server import protocol as p
from server.launch import StackPlan
from server.models import CanaryCheck, RepositoryError, first_version, scan_repository
from server.ownership import Members
from server.supervisor import ServiceGroup, python_command

V1, V2 = p.ModelRef("pact", "1"), p.ModelRef("pact", "2")


# -- the rule and the assignment ---------------------------------------------------------------------


def test_a_model_is_name_slash_version_and_its_tag_is_one_key_chunk():
    ref = p.ModelRef.parse("pact-default/1.2")
    assert (ref.name, ref.version, ref.tag) == ("pact-default", "1.2", "pact-default.1.2")
    assert p.ModelRef.from_tag(ref.tag) == ref
    assert p.model_of_instance(p.tagged_instance("backbone-h-1-ab", ref)) == "pact-default/1.2"
    assert p.model_of_instance("backbone-h-1-ab") == ""  # a stack of one bundle
    for bad in ("pact", "pa.ct/1", "pact/", "pact/-1", "pact/1/2", "pa*ct/1"):
        with pytest.raises(ValueError):
            p.ModelRef.parse(bad)


def test_a_canary_takes_its_robots_and_a_stable_growing_fraction_of_the_rest():
    ten = p.Rule("pact/1", "pact/2", frozenset({"named"}), 0.1)
    thirty = p.Rule("pact/1", "pact/2", frozenset(), 0.3)
    robots = [f"r{i}" for i in range(2000)]
    in_ten = {r for r in robots if ten.model_for(r) == "pact/2"}
    in_thirty = {r for r in robots if thirty.model_for(r) == "pact/2"}
    assert ten.model_for("named") == "pact/2"
    assert 150 < len(in_ten) < 250 and 500 < len(in_thirty) < 700
    assert in_ten <= in_thirty  # widening a canary keeps the robots it had
    with pytest.raises(ValueError):
        p.Rule("pact/1", "", frozenset({"r1"}))  # canary robots need a canary


def test_an_assignment_applies_to_the_scans_stamped_from_its_moment_and_travels_whole():
    a = p.Assignment(2, p.Rule("pact/2"), since_ns=1_000, previous=p.Rule("pact/1"))
    assert a.model_for("r", 999) == "pact/1" and a.model_for("r", 1_000) == "pact/2"
    assert p.decode_assignment(p.encode_assignment(a)) == a
    assert a.models() == {"pact/1", "pact/2"}
    assert p.switch_stamp(5, 6) == 5 and p.switch_stamp(0, 10**12) == 10**12  # a robot clock far off
    with pytest.raises(p.ProtocolError, match="bad_field|canary"):
        p.decode_assignment(p.encode_status({"epoch": 1, "since_ns": 0, "rule": {"stable": "x"}}))


def test_a_backbone_of_a_version_owns_only_its_assigned_robots_and_none_before_an_assignment():
    me = p.tagged_instance("backbone-a", V2)
    members = Members(me, follows=True, serving_from_ns=0)
    live = members.live()
    assert not members.owns("r1", live, 10)  # no assignment yet: nothing
    members.assignment = p.Assignment(2, p.Rule("pact/1", "pact/2", frozenset({"r1"})), 100, p.Rule("pact/1"))
    assert not members.owns("r1", live, 50, stamp_ns=50)  # a scan stamped before the switch: v1's
    assert members.owns("r1", live, 150, stamp_ns=150) and not members.owns("r2", live, 150, stamp_ns=150)
    assert not members.settled("r1") and members.settled("r2")
    untagged = Members("backbone-b", serving_from_ns=0)  # a stack of one bundle ignores assignments
    assert untagged.owns("r1", untagged.live(), 10)


def test_a_canary_is_rolled_back_on_latency_or_bad_actions_once_it_has_enough_of_them():
    check = CanaryCheck(max_p99_ratio=1.5, slack_ms=2.0, max_bad_rate=0.01, min_actions=100)
    stable = {"actions": 1000, "bad": 1, "p99": 10.0}
    assert check.verdict({"actions": 50, "bad": 50, "p99": 90.0}, stable) is None  # too few to judge
    assert check.verdict({"actions": 200, "bad": 0, "p99": 16.0}, stable) is None  # within 1.5 x + 2 ms
    assert "p99" in check.verdict({"actions": 200, "bad": 0, "p99": 18.0}, stable)
    assert "late or withheld" in check.verdict({"actions": 200, "bad": 5, "p99": 10.0}, stable)


# -- the repository ----------------------------------------------------------------------------------


@pytest.fixture(scope="session")
def repository(tmp_path_factory) -> Path:
    """pact/1 and pact/2: two small random models (two trunks), exported with their identity."""
    import torch

    from export.exporter import export_bundle
    from model.configuration_pact import preset
    from model.modeling_pact import PactModel

    root = tmp_path_factory.mktemp("models")
    for model, seed in ((V1, 0), (V2, 1)):
        torch.manual_seed(seed)
        export_bundle(PactModel(preset("small", n_layer=1)), root / model.name / model.version,
                      identity=(model.name, model.version))  # fmt: skip
    return root


def test_the_repository_lists_versions_in_order_and_says_why_one_cannot_be_served(repository, tmp_path):
    root = tmp_path / "models"
    shutil.copytree(repository, root)
    shutil.copytree(root / "pact" / "2", root / "pact" / "10")  # its manifest still says pact/2
    (root / "pact" / "3").mkdir()  # an export that never finished
    versions = scan_repository(root)
    assert [str(v.model) for v in versions] == ["pact/1", "pact/2", "pact/3", "pact/10"]
    problems = {str(v.model): v.problem for v in versions}
    assert problems["pact/1"] == problems["pact/2"] == ""
    assert "names it pact/2, not pact/10" in problems["pact/10"] and "not found" in problems["pact/3"]
    assert versions[0].trunk != versions[1].trunk and len(versions[0].content_sha256) == 64
    assert str(first_version(root, None).model) == "pact/2"  # the newest that can be served
    with pytest.raises(RepositoryError, match="cannot be served"):
        first_version(root, p.ModelRef("pact", "10"))
    with pytest.raises(RepositoryError, match="no pact/9"):
        first_version(root, p.ModelRef("pact", "9"))


def test_each_version_runs_its_own_backbone_and_heads_told_their_version(repository):
    plan = StackPlan(None, models=repository, heads_together=True)
    assert plan.names() == ["monitor", "gateway"]  # the versions' processes are the controller's
    commands = plan.version_commands(V2, repository / "pact" / "2")
    assert list(commands) == ["backbone@pact.2", "heads@pact.2"]
    for command in commands.values():
        assert command[command.index("--model") + 1] == "pact/2" and "--listen" not in command[-6:-4]
    with pytest.raises(ValueError, match="either one bundle or a model repository"):
        StackPlan(repository, models=repository)


# -- a running stack ---------------------------------------------------------------------------------


class ModelStack:
    """`pact up --models` on free ports, a fleet of robots driven at 13 Hz in the background,
    and the `pact model` CLI."""

    def __init__(self, group: ServiceGroup, root: Path, robots: list[str]):
        self.stack = UpStack(group, None, together=True, models=(root, str(V1)))
        self.robots = robots
        self.fleet = RobotFleet(endpoint(self.stack.port), [])
        self.fleet.handshake(topics=("action",), timeout=120)
        self.driver = Driver(self.fleet)
        self.driver.scans(robots, 1)
        self.running = threading.Event()
        self.thread = threading.Thread(target=self._drive, daemon=True)
        self.running.set()
        self.thread.start()

    def _drive(self) -> None:
        while self.running.is_set():
            self.driver.scans(self.robots, 1)

    def model(self, *args: str, ok: bool = True) -> dict | str:
        """``pact model ARGS``: its JSON answer, or (``ok`` False) its error line."""
        command = python_command("pact", "model", *args, "--connect", endpoint(self.stack.port), "--json")
        done = subprocess.run(command, capture_output=True, text=True, timeout=300)
        assert (done.returncode == 0) == ok, done.stderr
        return json.loads(done.stdout) if ok else done.stderr.strip()

    def versions_since(self, robot: str, seq: int) -> list[str]:
        """The version that answered each of ``robot``'s scans from ``seq`` on, in order."""
        actions = sorted((a for a in self.fleet.outputs(robot, "action") if a.seq >= seq), key=lambda a: a.seq)
        return [p.model_of_instance(a.replica) for a in actions]

    def settle(self, seconds: float = 1.5) -> dict[str, int]:
        """Drive on for ``seconds``; each robot's next sequence number from before."""
        mark = dict(self.driver.seq)
        time.sleep(seconds)
        return mark

    def stop(self, answered: list[str] | None = None) -> None:
        """Stop driving; every scan of the ``answered`` robots (default all) got its action."""
        self.running.clear()
        self.thread.join()
        self.driver.wait_outputs(self.robots if answered is None else answered, topics=("action",), timeout=20)
        self.fleet.close()

    def backbone_pid(self, model: p.ModelRef) -> int | None:
        for pid in self.stack.children().get("backbone", []):
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode().split("\0")
            if "--model" in argv and argv[argv.index("--model") + 1] == str(model):
                return pid
        return None


@pytest.fixture
def model_stack(repository, tmp_path):
    with ServiceGroup(tmp_path / "logs") as group:
        stack = ModelStack(group, repository, ["r1", "r2", "r3"])
        try:
            yield stack
        finally:
            stack.running.clear()
            stack.thread.join()
            stack.fleet.close()


def test_a_version_rolls_out_to_a_canary_then_to_all_then_back_and_every_scan_is_answered(model_stack):
    s = model_stack
    listed = {v["model"]: v for v in s.model("list")["versions"]}
    assert listed["pact/1"]["served"] and not listed["pact/2"]["served"]
    start = s.settle()
    assert all(set(s.versions_since(r, start[r])) == {"pact/1"} for r in s.robots)

    canary = s.model("deploy", "pact/2", "--robots", "r1")
    assert canary["assignment"]["canary"] == "pact/2" and canary["robots"]["r1"] == "pact/2"
    mark = s.settle()
    assert set(s.versions_since("r1", mark["r1"])) == {"pact/2"}
    assert set(s.versions_since("r2", mark["r2"])) == {"pact/1"}
    served = httpx.get(f"http://127.0.0.1:{s.stack.gateway_port}/models", timeout=10).json()
    assert {v["model"]: v["state"] for v in served["versions"]} == {"pact/1": "stable", "pact/2": "canary"}
    assert served["robots"]["r1"] == "pact/2" and served["robots"]["r2"] == "pact/1"

    v1_backbone = s.backbone_pid(V1)
    full = s.model("deploy", "pact/2", "--all")
    assert full["assignment"]["stable"] == "pact/2" and full["previous"] == "pact/1"
    mark = s.settle(3.5)  # past the drain: pact/1 stays up as the standby, serving nobody
    assert all(set(s.versions_since(r, mark[r])) == {"pact/2"} for r in s.robots)
    states = {v["model"]: v["state"] for v in s.model("status")["versions"]}
    assert states == {"pact/1": "standby", "pact/2": "stable"}
    assert s.backbone_pid(V1) == v1_backbone

    back = s.model("rollback")
    assert back["assignment"]["stable"] == "pact/1" and "rolled back pact/2 to pact/1" in back["events"][-1]["message"]
    assert s.backbone_pid(V1) == v1_backbone, "the rollback started pact/1 again"
    assert sum("started pact/1" in e["message"] for e in back["events"]) == 1
    mark = s.settle()
    assert all(set(s.versions_since(r, mark[r])) == {"pact/1"} for r in s.robots)
    # Each robot went v1 -> (v2 ->) v1 in order: never back and forth on the way.
    for robot in s.robots:
        answered = s.versions_since(robot, 0)
        assert [m for i, m in enumerate(answered) if i == 0 or m != answered[i - 1]] == ["pact/1", "pact/2", "pact/1"]
    s.stop()


def test_commands_that_cannot_be_carried_out_say_why_in_one_line(model_stack):
    s = model_stack
    assert "no pact/9 in the repository" in s.model("deploy", "pact/9", "--all", ok=False)
    assert "already the stable version" in s.model("deploy", "pact/1", "--all", ok=False)
    assert "give --robots, --fraction or --all" in s.model("deploy", "pact/2", ok=False)
    assert "nothing to roll back to" in s.model("rollback", ok=False)
    s.stop()


def test_a_kill_9_of_the_new_backbone_mid_rollout_leaves_every_robot_on_the_old_version(model_stack):
    s = model_stack
    killed = []

    def kill_when_it_starts() -> None:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and not killed:
            pid = s.backbone_pid(V2)
            if pid is not None:
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)
            time.sleep(0.01)

    killer = threading.Thread(target=kill_when_it_starts)
    killer.start()
    error = s.model("deploy", "pact/2", "--all", ok=False)
    killer.join()
    assert killed and "was not deployed" in error and "no robot moved" in error
    mark = s.settle()
    assert all(set(s.versions_since(r, mark[r])) == {"pact/1"} for r in s.robots)
    assert [v["model"] for v in s.model("status")["versions"]] == ["pact/1"]
    again = s.model("deploy", "pact/2", "--robots", "r2")  # the stack survived: the version deploys now
    assert again["robots"]["r2"] == "pact/2"
    mark = s.settle()
    assert set(s.versions_since("r2", mark["r2"])) == {"pact/2"}
    s.stop()


def test_an_armed_canary_whose_backbone_dies_is_rolled_back_by_itself(model_stack):
    s = model_stack
    s.model("deploy", "pact/2", "--robots", "r3", "--auto-rollback")
    os.kill(s.backbone_pid(V2), signal.SIGKILL)
    wait_until(lambda: not s.model("status")["assignment"]["canary"], 20, "the canary rolled back")
    events = [e["message"] for e in s.model("status")["events"]]
    assert any("canary failing: backbone@pact.2" in e for e in events), events
    mark = s.settle()
    assert set(s.versions_since("r3", mark["r3"])) == {"pact/1"}
    s.stop(answered=["r1", "r2"])  # r3's scans while its canary backbone was dead went unanswered


def test_pact_model_without_a_stack_is_a_one_line_error():
    command = python_command("pact", "model", "status", "--connect", "tcp/127.0.0.1:1")
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert done.returncode == 1 and done.stderr.startswith("error: ") and len(done.stderr.strip().splitlines()) == 1


def test_a_secure_repository_stack_rolls_out_over_mtls_and_only_the_operator_may_command_it(repository, tmp_path):
    """`pact up --models --secure`: the controller, each version's processes and the robots are
    clients of the router with their own certificates; `pact model --secure` asks as the
    operator, and a robot that asks the controller itself gets no answer."""
    import numpy as np
    from security_fixtures import identity, security_init, served_end_to_end
    from server_fixtures import free_port

    from clients.client import PactClient
    from server.security.layout import SecurityDir
    from server.transport import open_session

    endpoint = f"tls/localhost:{free_port()}"
    security_init(tmp_path / "sec", "--robots", "r1,r2", "--router-endpoint", endpoint)
    layout = SecurityDir(tmp_path / "sec")
    up = ["up", "--models", str(repository), "--serve", "pact/1", "--secure", str(layout.root), "--endpoint", endpoint,
          "--metrics-port", str(free_port()), "--gateway-port", str(free_port()), "--heads-together"]  # fmt: skip
    with ServiceGroup(tmp_path / "logs") as group:
        group.start("pact-up", python_command("pact", *up))
        with PactClient("r1", identity(layout, "r1")) as r1, PactClient("r2", identity(layout, "r2")) as r2:
            for robot in (r1, r2):
                served_end_to_end(robot, ("action",), timeout_s=120)
            command = python_command("pact", "model", "deploy", "pact/2", "--robots", "r1", "--secure",
                                     str(layout.root), "--connect", endpoint, "--json")  # fmt: skip
            done = subprocess.run(command, capture_output=True, text=True, timeout=300)
            assert done.returncode == 0, done.stderr
            assert json.loads(done.stdout)["robots"]["r1"] == "pact/2"
            ranges = np.full(720, 4.0, np.float32)
            for seq in range(20):
                for robot in (r1, r2):
                    robot.publish_scan(seq, ranges, 0.0)
                time.sleep(1 / 13)
            got = {}
            for robot in (r1, r2):
                reply = robot.wait("action", 19, timeout_s=10)
                assert reply is not None, f"{robot.robot_id} got no action for its last scan"
                got[robot.robot_id] = p.model_of_instance(reply.message.replica)
            assert got == {"r1": "pact/2", "r2": "pact/1"}
            session = open_session(identity(layout, "r2"))
            try:
                request = p.encode_model_request(p.ModelRequest("deploy", "pact/2", all=True))
                assert list(session.get(p.MODEL_CONTROL_KEY, payload=request, timeout=2.0)) == []
            finally:
                session.close()
