"""Faults under load: what the stack survives, how fast it heals, and whether it ever lies.

    python loadtests/chaos.py --robots 8 --check [--json F] [--faults kill-backbone,flood,...]

Serves the default model with a real `pact up` (the supervisor under test) and drives a fleet of
simulated robots at 13 Hz on loopback. Then, one at a time, with a quiet spell between: ``kill
-9`` of the backbone, of each head kind (alone, then beside a second replica), of the monitor
and of the gateway; ``SIGSTOP`` of the policy head for 2 s; a robot publishing at ten times its
rate; a robot sending garbage at 1 kHz; a robot restarting (seq back to 0). Three fault-free
phases (first, middle, last) give the spread the robot faults are held to.

For each fault: recovery (fault -> first answer to a scan sent after it, per robot: p50/max;
the robot's own for a robot fault), deadline misses and the longest run of scans left without
an action of the robots not involved, pose jumps, and wrong outputs (loadtests/ledger.py):
zero is the target for every fault. After the restart, the restarted robot's first actions are
also recomputed in this process from its new scans alone (``stale_window``: an action from a
window still holding its previous life's steps).
``--check`` exits 1 unless the done-when of the reliability work holds (docs/loadtest.md).

``--links`` (root): the stack split across the network test bed instead, router and heads on
one host, the backbone on another, the fleet on a third behind a Wi-Fi link, and link faults
(``LINK_FAULTS``: a loss burst, a delay spike, a blackout of the fleet's link, the backbone's
host cut off from the router's) judged on the same ledger (loadtests/chaos_links.py).
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from rich.progress import Progress

from clients.stack import peer_options
from loadtests.bundles import prepare_model
from loadtests.ledger import WRONG_KINDS, Ledger, Output, Sent
from loadtests.traffic import ScanPool, scan_pool
from loadtests.upstack import UpStack, live_instances
from loadtests.verdict import add_report_options, check, conclude
from server import protocol as p
from server.supervisor import ServiceGroup
from server.transport import declare_fast_publisher, open_session
from sim.sensor import SCAN_RATE_HZ, BeamLayout

FLOOD_FACTOR = 10
GARBAGE_HZ = 1000.0
STOP_S = 2.0
POSE_JUMP_M = 1.0  # a pose this far from the previous one of the same robot: odometry started over
BACKBONE_RECOVERY_S = 5.0
REPLICA_LOST_MAX = 2
LINGER_S = 0.5
LINK_RECOVERY_S = 1.0  # a robot acts again this soon after its link is back
# Faults of a link (``--links``: the stack across the network test bed), each for STOP_S.
LOSS_BURST = 0.30
DELAY_SPIKE_MS = 200.0
LINK_FAULTS = {
    "link-loss-burst": f"the fleet's Wi-Fi link loses {100 * LOSS_BURST:.0f} % more of its packets each way",
    "link-delay-spike": f"the fleet's Wi-Fi link takes {DELAY_SPIKE_MS:.0f} ms more round trip",
    "link-blackout": "the fleet's Wi-Fi link is cut both ways",
    "partition-backbone": "the backbone's host is cut off from the router's",
}


# -- the fleet ---------------------------------------------------------------------------------


@dataclass
class Robot:
    name: str
    publisher: object
    phase_s: float
    lives: list[tuple[np.ndarray, np.ndarray]]  # the (ranges, actions) stream of each life, the last one current
    seq: int = 0
    flood: bool = False

    @property
    def life(self) -> int:
        return len(self.lives) - 1

    def scan_of(self, life: int, seq: int) -> tuple[np.ndarray, np.ndarray]:
        """(ranges, a_{t-1}) of scan ``seq`` in ``life``: what the robot sent."""
        ranges, actions = self.lives[life]
        k = seq % ranges.shape[0]
        return ranges[k], np.atleast_1d(actions[k - 1] if seq > 0 else 0.0).astype(np.float32)


@dataclass
class Fleet:
    """Robots at 13 Hz on one session, every scan filed in the ledger; a robot may flood or
    restart on request (the fault under test), and an extra sender may spray garbage."""

    session: object
    pool: ScanPool
    ledger: Ledger
    robots: list[Robot] = field(default_factory=list)
    layout: BeamLayout = field(default_factory=BeamLayout.default)
    stop: threading.Event = field(default_factory=threading.Event)
    restart_requests: set[str] = field(default_factory=set)
    thread: threading.Thread | None = None

    @classmethod
    def start(cls, session, pool: ScanPool, names: list[str], seed: int = 0, own: dict | None = None) -> Fleet:
        """``own``: robot -> a session of its own (its certificate), else every robot on ``session``."""
        rng = np.random.default_rng(seed)
        ledger = Ledger(set(names))
        fleet = cls(session, pool, ledger)
        for i, name in enumerate(names):
            stream = pool.robot_stream(i, int(rng.integers(pool.steps)))
            publisher = declare_fast_publisher((own or {}).get(name, session), p.scan_key(name), "scan")
            fleet.robots.append(Robot(name, publisher, float(rng.uniform(0, 1 / SCAN_RATE_HZ)), [stream]))
        fleet.thread = threading.Thread(target=fleet._run, name="fleet", daemon=True)
        fleet.thread.start()
        return fleet

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=2)

    def _publish(self, robot: Robot) -> None:
        ranges, applied = robot.scan_of(robot.life, robot.seq)
        now = p.now_ns()
        g = self.layout
        scan = p.Scan(robot.seq, now, g.angle_min, g.angle_increment, g.range_min, g.range_max, ranges, applied, now)
        self.ledger.file_sent(Sent(robot.name, robot.life, robot.seq, now, now))
        robot.publisher.put(p.encode_scan(scan))
        robot.seq += 1

    def _run(self) -> None:
        period = 1.0 / SCAN_RATE_HZ
        t0 = time.perf_counter()
        due = [t0 + r.phase_s for r in self.robots]
        while not self.stop.is_set():
            i = int(np.argmin(due))
            delay = due[i] - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
            robot = self.robots[i]
            if robot.name in self.restart_requests:  # a new life: seq 0, another place in the map
                self.restart_requests.discard(robot.name)
                robot.seq = 0
                robot.lives.append(tuple(np.roll(a, a.shape[0] // 3, axis=0) for a in robot.lives[-1]))
                self.ledger.file_restart(robot.name, p.now_ns(), robot.life)
            self._publish(robot)
            due[i] += period / FLOOD_FACTOR if robot.flood else period

    def garbage(self, robot: str, until: threading.Event) -> threading.Thread:
        """Random bytes on ``pact/<robot>/scan`` at 1 kHz until ``until`` is set."""

        def spray() -> None:
            publisher = declare_fast_publisher(self.session, p.scan_key(robot))
            rng = np.random.default_rng(1)
            next_at = time.perf_counter()
            while not until.is_set():
                publisher.put(rng.integers(0, 256, int(rng.integers(1, 2000)), np.uint8).tobytes())
                next_at += 1 / GARBAGE_HZ
                time.sleep(max(0.0, next_at - time.perf_counter()))
            publisher.undeclare()

        thread = threading.Thread(target=spray, name="garbage", daemon=True)
        thread.start()
        return thread


def watch_outputs(session, ledger: Ledger, own: dict | None = None) -> list:
    """One subscriber per output kind over every robot, filing each output in the ledger (with
    ``own``, robot -> its session: per robot on its own, as the access control allows)."""

    def on_output(topic: str, decode: Callable) -> Callable:
        def callback(sample) -> None:
            received = p.now_ns()
            try:
                m = decode(sample.payload.to_bytes())
            except p.ProtocolError:
                return
            pose = (m.x, m.y, m.theta) if topic == "pose" else None
            action = tuple(float(v) for v in m.action) if topic == "action" else None
            robot = p.robot_from_key(sample.key_expr)
            ledger.file_output(Output(topic, robot, m.robot, m.seq, m.stamp_ns, m.replica, received, pose, action))

        return callback

    if own:
        return [
            robot_session.declare_subscriber(p.robot_key(robot, topic), on_output(topic, p.DECODERS[head]))
            for robot, robot_session in own.items()
            for head, topic in p.HEAD_OUTPUT_TOPICS.items()
        ]
    return [
        session.declare_subscriber(p.output_subscription(head), on_output(topic, p.DECODERS[head]))
        for head, topic in p.HEAD_OUTPUT_TOPICS.items()
    ]


# -- one phase -----------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fault:
    name: str
    topic: str = "action"  # the output whose recovery is timed
    involved: tuple[str, ...] = ()  # robots taking part in the fault (their misses are not judged)


def fault_list(robots: list[str]) -> list[Fault]:
    faults = [Fault("none-1"), Fault("kill-backbone")]
    for kind, topic in p.HEAD_OUTPUT_TOPICS.items():
        faults.append(Fault(f"kill-{kind}", topic))
    faults.append(Fault("none-2"))
    for kind, topic in p.HEAD_OUTPUT_TOPICS.items():
        faults.append(Fault(f"kill-{kind}-with-replica", topic))
    faults += [Fault("kill-monitor"), Fault("kill-gateway"), Fault("sigstop-policy")]
    faults += [Fault("flood", involved=(robots[0],)), Fault("garbage"), Fault("robot-restart", involved=(robots[1],))]
    return [*faults, Fault("none-3")]


def run_phase(stack, fleet: Fleet, session, fault: Fault, observe_s: float) -> dict:
    """Inject ``fault`` now; watch ``observe_s``; return its figures. ``stack``: an UpStack, or a
    chaos_links.LinkStack for a link fault."""
    extra: dict = {}
    start_ns = p.now_ns()
    kind = fault.name.removeprefix("kill-").removesuffix("-with-replica")
    if fault.name.startswith("kill-"):
        stack.signal(kind, signal.SIGKILL)
    if fault.name in ("kill-monitor", "kill-gateway"):
        extra["role_recovery_s"] = wait_role_back(stack, session, kind, start_ns, observe_s)
    elif fault.name == "sigstop-policy":
        stack.signal("policy", signal.SIGSTOP)
        time.sleep(STOP_S)
        stack.signal("policy", signal.SIGCONT)
        extra["resumed_ns"] = p.now_ns()  # recovery counts from the resume
    elif fault.name == "flood":
        fleet.robots[0].flood = True
    elif fault.name == "garbage":
        done = threading.Event()
        fleet.garbage("garbage0", done)
    elif fault.name == "robot-restart":
        fleet.restart_requests.add(fault.involved[0])
    elif fault.name in LINK_FAULTS:  # a stack on the network test bed (loadtests/chaos_links.py)
        stack.link_fault(fault.name, True)
        time.sleep(STOP_S)
        stack.link_fault(fault.name, False)
        extra["resumed_ns"] = p.now_ns()  # recovery counts from the link's return
    time.sleep(observe_s)
    end_ns = p.now_ns()
    if fault.name == "flood":
        fleet.robots[0].flood = False
    if fault.name == "garbage":
        done.set()
    time.sleep(LINGER_S)  # answers to the last scans of the phase are still on their way
    resumed_ns = extra.pop("resumed_ns", start_ns)
    result = {**figures(fleet.ledger, fault, start_ns, end_ns, resumed_ns), **extra}
    if fault.name == "robot-restart":
        wrong = result["wrong_outputs"]
        wrong["stale_window"] = stale_windows(stack.bundle, fleet, fault.involved[0], start_ns, end_ns)
        wrong["total"] += wrong["stale_window"]
    return result


def wait_role_back(stack: UpStack, session, role: str, since_ns: int, timeout_s: float) -> float | None:
    """Seconds from ``since_ns`` until the killed monitor (liveliness) or gateway (HTTP) is back."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        time.sleep(0.1)
        back = stack.gateway_answers() if role == "gateway" else live_instances(session, "monitor") > 0
        if back and stack.children().get(role):
            return (p.now_ns() - since_ns) / 1e9
    return None


def figures(ledger: Ledger, fault: Fault, start_ns: int, end_ns: int, recover_from_ns: int) -> dict:
    """The phase's figures; recovery counts from ``recover_from_ns`` (the fault, or a SIGCONT)."""
    budget_ns = 1e9 / SCAN_RATE_HZ
    answers = ledger.answers("action")
    timed = ledger.answers(fault.topic)
    recovery, misses, scans, longest_lost, jumps = [], 0, 0, 0, 0
    for robot in sorted(ledger.robots):
        sent = ledger.scans(robot, start_ns, end_ns)
        if robot in fault.involved or not fault.involved:
            later = [s for s in sent if s.sent_ns >= recover_from_ns]
            after = [timed[robot, s.stamp_ns] for s in later if (robot, s.stamp_ns) in timed]
            recovery.append((min(after) - recover_from_ns) / 1e9 if after else math.inf)
        before = ledger.of("pose", robot, 0, start_ns)[-1:]  # a jump across the fault counts too
        poses = before + ledger.of("pose", robot, start_ns, end_ns)
        jumps += sum(math.dist(a.pose[:2], b.pose[:2]) > POSE_JUMP_M for a, b in zip(poses, poses[1:], strict=False))
        if robot in fault.involved:
            continue
        run = 0
        for s in sent:
            got = answers.get((robot, s.stamp_ns))
            run = 0 if got is not None else run + 1
            longest_lost = max(longest_lost, run)
            scans += 1
            misses += got is None or got - s.sent_ns > budget_ns
    wrong = ledger.wrong(start_ns, end_ns)
    return {
        "recovery_s": {"p50": float(np.median(recovery)), "max": float(max(recovery))},
        "uninvolved_scans": scans,
        "uninvolved_misses": misses,
        "max_consecutive_lost": longest_lost,
        "pose_jumps": int(jumps),
        "wrong_outputs": {"total": sum(wrong.values()), **{k: wrong[k] for k in WRONG_KINDS}},
    }


def stale_windows(bundle: Path, fleet: Fleet, robot_name: str, start_ns: int, end_ns: int) -> int:
    """Actions among the restarted robot's first K after its restart that differ from the same
    model run here on its new life's scans alone (the backbone's window must have started over)."""
    from export.bundle import load_bundle
    from server.backbone import BackboneCore

    graphs = load_bundle(bundle, graphs=["tokenizer", "trunk", "policy"])
    core = BackboneCore(graphs)
    robot = next(r for r in fleet.robots if r.name == robot_name)
    stale = 0
    for out in fleet.ledger.of("action", robot_name, start_ns, end_ns):
        scan = fleet.ledger.sent.get((robot_name, out.stamp_ns))
        if scan is None or scan.life != robot.life or scan.seq >= core.K:
            continue
        steps = [robot.scan_of(robot.life, seq) for seq in range(scan.seq + 1)]
        request = p.PredictRequest(np.stack([r for r, _ in steps]), np.stack([a for _, a in steps]))
        embedding = core.predict(p.encode_predict_request(request))
        expected = graphs.heads["policy"](embedding.states[-1:])[0]
        stale += not np.allclose(out.action, expected, atol=1e-4)
    return stale


# -- the run -------------------------------------------------------------------------------------


def run(robots: int, faults: list[str] | None, observe_s: float, settle_s: float, log_dir: Path) -> dict:
    bundle, _ = prepare_model(0, 0, None, Path("model/default"))
    names = [f"c{i}" for i in range(robots)]
    chosen = [f for f in fault_list(names) if faults is None or f.name in faults or f.name.startswith("none")]
    print("simulating the robots' scans ...", flush=True)
    pool = scan_pool(trajectories=min(robots, 4), steps=400)
    results: dict = {"robots": robots, "rate_hz": SCAN_RATE_HZ, "observe_s": observe_s, "faults": {}}
    with ServiceGroup(log_dir) as group:
        stack = UpStack(group, bundle, together=False)  # each head kind is killed on its own
        session = open_session(peer_options(stack.port))
        fleet = None
        try:
            group.wait_until(lambda: live_instances(session, "backbone") > 0, 120, "the backbone")
            fleet = Fleet.start(session, pool, names)
            subscribers = watch_outputs(session, fleet.ledger)
            group.wait_until(lambda: all_answered(fleet), 180, "every robot's first action, pose and map")
            time.sleep(settle_s)
            with Progress() as progress:
                task = progress.add_task("faults", total=len(chosen))
                for fault in chosen:
                    progress.update(task, description=fault.name)
                    kind = fault.name.removeprefix("kill-").removesuffix("-with-replica")
                    if fault.name.endswith("-with-replica"):
                        stack.add_replica(kind)
                        group.wait_until(lambda k=kind: live_instances(session, f"head/{k}") >= 2, 120, "a replica")
                        time.sleep(1.0)
                    results["faults"][fault.name] = run_phase(stack, fleet, session, fault, observe_s)
                    if fault.name.endswith("-with-replica"):
                        stack.remove_replica(kind)
                    group.wait_until(lambda: whole(stack), 60, "every server back")
                    time.sleep(settle_s)
                    progress.advance(task)
            for s in subscribers:
                s.undeclare()
        finally:
            if fleet is not None:
                fleet.close()
            session.close()
    results["checks"] = checks(results["faults"])
    return results


def whole(stack: UpStack) -> bool:
    roles = stack.children()
    return all(roles.get(r) for r in ("backbone", *p.HEAD_KINDS, "monitor", "gateway"))


def all_answered(fleet: Fleet) -> bool:
    time.sleep(0.5)
    got = {(o.topic, o.key_robot) for o in fleet.ledger.outputs}
    return all((t, r.name) in got for t in p.HEAD_OUTPUT_TOPICS.values() for r in fleet.robots)


def checks(faults: dict) -> list[dict]:
    """The done-when of the reliability work, one line each."""
    out = [
        check(f"{name}: no wrong outputs", f["wrong_outputs"]["total"] == 0, json.dumps(f["wrong_outputs"]))
        for name, f in faults.items()
    ]
    if "kill-backbone" in faults:
        worst = faults["kill-backbone"]["recovery_s"]["max"]
        ok = worst <= BACKBONE_RECOVERY_S
        out.append(check("kill-backbone: every robot acts again within 5 s", ok, f"max {worst:.2f} s"))
    for name, f in faults.items():
        if name in LINK_FAULTS:
            worst = f["recovery_s"]["max"]
            detail = f"max {worst:.2f} s after the link came back"
            out.append(
                check(f"{name}: every robot acts again within {LINK_RECOVERY_S:g} s", worst <= LINK_RECOVERY_S, detail)
            )
        if name.endswith("-with-replica"):
            lost = f["max_consecutive_lost"]
            out.append(
                check(f"{name}: at most {REPLICA_LOST_MAX} actions lost in a row", lost <= REPLICA_LOST_MAX, f"{lost}")
            )
            out.append(check(f"{name}: no pose jump", f["pose_jumps"] == 0, f"{f['pose_jumps']}"))
    calm = [f["uninvolved_misses"] / max(1, f["uninvolved_scans"]) for n, f in faults.items() if n.startswith("none")]
    for name in ("flood", "garbage"):
        if name in faults and calm:
            f = faults[name]
            rate = f["uninvolved_misses"] / max(1, f["uninvolved_scans"])
            detail = f"{rate:.4f} vs no-fault {min(calm):.4f}..{max(calm):.4f}"
            out.append(check(f"{name}: the other robots miss no more than without faults", rate <= max(calm), detail))
    return out


def print_summary(results: dict) -> None:
    print(f"\n{'fault':<28}{'recovery p50/max s':>20}{'misses (others)':>17}{'lost run':>10}{'wrong':>7}")
    for name, f in results["faults"].items():
        r = f["recovery_s"]
        misses = f"{f['uninvolved_misses']}/{f['uninvolved_scans']}"
        print(f"{name:<28}{r['p50']:>9.2f} /{r['max']:>6.2f}{misses:>20}{f['max_consecutive_lost']:>10}"
              f"{f['wrong_outputs']['total']:>7}")  # fmt: skip
        if "role_recovery_s" in f:
            print(f"{'':<28}the {name.removeprefix('kill-')} was back after {f['role_recovery_s']} s")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawTextHelpFormatter
    )
    parser.add_argument("--robots", type=int, default=8, help="simulated robots at 13 Hz (default 8; at least 2)")
    parser.add_argument("--faults", type=lambda s: s.split(","), help="only these faults (comma-separated; "
                        f"default all: {', '.join(f.name for f in fault_list(['a', 'b']))})")  # fmt: skip
    parser.add_argument("--observe", type=float, default=8.0, help="seconds watched after each fault (default 8)")
    parser.add_argument("--settle", type=float, default=2.0, help="quiet seconds between faults (default 2)")
    link_faults = "\n".join(f"  {name}: {what}" for name, what in LINK_FAULTS.items()).replace("%", "%%")  # argparse
    parser.add_argument("--links", action="store_true", help="link faults instead, the stack split across the network "
                        f"test bed (root; loadtests/chaos_links.py):\n{link_faults}")  # fmt: skip
    add_report_options(parser)
    args = parser.parse_args(argv)
    if args.robots < 2 and not args.links:
        parser.error("--robots must be at least 2 (one floods, one restarts)")
    if args.logs:
        args.logs.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        if args.links:
            from loadtests.chaos_links import run_links
            from loadtests.netbed import NetBedError

            signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind: the test bed is removed
            try:
                results = run_links(args.robots, args.faults, args.observe, args.settle, args.logs or Path(tmp))
            except NetBedError as err:
                print(f"error: {err}", file=sys.stderr)
                return 2
        else:
            results = run(args.robots, args.faults, args.observe, args.settle, args.logs or Path(tmp))
    return conclude(results, args, print_summary)


if __name__ == "__main__":
    sys.exit(main())
