"""Robots on real networks: the secure stack on a server host, each robot on its own host and link.

    python loadtests/network.py --robots 25 --profile wifi [--duration 30] [--json F] [--png F] [--check]

Builds the test bed of loadtests/netbed.py (root: network namespaces, veth links, nft, tc):
one server host running the deployment of docs/deploy.md (router with the per-robot access
control over mTLS, backbone, heads, monitor, gateway; loadtests/netserver.py) and one host per robot
(loadtests/netrobot.py), each robot's link shaped by its profile. Each robot measures its link
before the run (round trip and loss, printed beside the results), then all drive together at
13 Hz on the default model.

Scenarios (``--profile``): every link ``lan``, ``wifi``, ``poor-wifi`` or ``narrow``
(loadtests/netbed.py's PROFILES); ``blackout``: LAN links, and robot 1's link cut for
``BLACKOUT_S`` mid-run; ``mixed``: a run with every robot on Wi-Fi, then the same with robot 1
on poor Wi-Fi, so what one bad link does to the others is read side by side; ``squeezed``: LAN
links, and robot 1 on a link narrower than the outputs it takes. Every host gets the TCP
settings docs/deploy.md recommends (``--tcp-rto-min-ms``, ``--tcp-notsent-lowat`` to compare),
and the robots dial TLS over TCP or QUIC (``--link``).

Per robot: answered scans, e2e latency (p50/p99) and the link's own round trip, scans answered
within the budget after subtracting that round trip, late and lost actions, wrong outputs (an
action for another robot or another scan), and the fail-safe's stops (each stop's delay after
the last action, and how soon after the link came back the robot drove again). The PNG shows
each robot's latency over the run.
"""

from __future__ import annotations

import argparse
import json
import select
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from rich.progress import Progress

from loadtests.bundles import prepare_model
from loadtests.netbed import PROFILES, RECOMMENDED_SYSCTLS, ROUTER_NAME, LinkProfile, NetBed, NetBedError
from loadtests.traffic import scan_pool
from loadtests.verdict import add_report_options, check, conclude
from server.security.deployment import init_deployment
from server.security.layout import SECURE_LINKS as LINKS
from sim.sensor import SCAN_RATE_HZ

BUDGET_MS = 1000 / SCAN_RATE_HZ
# Room for a robot's scans (3 kB at 13 Hz: 312 kbit/s) but not for its maps coming back.
SQUEEZED = LinkProfile("squeezed", rate_kbit=384, about="384 kbit/s")
BLACKOUT_S = 2.0
RESUME_WITHIN_S = 1.0
SCENARIOS = {**{name: f"every link {p.about}" for name, p in PROFILES.items()},
             "blackout": f"LAN links; robot 1's link cut for {BLACKOUT_S:.0f} s mid-run",
             "mixed": "every robot on Wi-Fi, then the same with robot 1 on poor Wi-Fi",
             "squeezed": f"LAN links; robot 1 on {SQUEEZED.rate_kbit} kbit/s taking its maps and poses too, more than "
                         "its link carries"}  # fmt: skip
# What share of the scans must be answered within the budget (after the link's round trip).
# (blackout: the cut robot's own misses are the point; the others are held to none.)
ANSWERED_TARGET = {"lan": 0.999, "wifi": 0.999, "narrow": 0.999, "mixed": 0.999, "poor-wifi": 0.99}
MIXED_P99_WITHIN = 0.10  # the Wi-Fi robots' p99 beside a poor link, relative to the all-Wi-Fi run
START_TIMEOUT_S = 240.0  # for a host to say it is ready (the server host loads the model)


def robot_names(n: int) -> list[str]:
    return [f"r{i + 1}" for i in range(n)]


ALL_OUTPUTS = ("action", "pose", "map")


def phase_profiles(scenario: str, robots: int) -> list[tuple[str, list[LinkProfile], list[tuple[str, ...]]]]:
    """The phases of a scenario: (name, each robot's link profile, the outputs each robot takes)."""
    actions = [("action",)] * robots
    if scenario == "mixed":
        wifi, poor = PROFILES["wifi"], PROFILES["poor-wifi"]
        return [("wifi", [wifi] * robots, actions), ("mixed", [poor] + [wifi] * (robots - 1), actions)]
    if scenario == "squeezed":
        return [("squeezed", [SQUEEZED] + [PROFILES["lan"]] * (robots - 1), [ALL_OUTPUTS] + actions[1:])]
    return [(scenario, [PROFILES["lan" if scenario == "blackout" else scenario]] * robots, actions)]


class Hosts:
    """The processes of one phase: the server host's and each robot host's."""

    def __init__(
        self,
        bed: NetBed,
        work: Path,
        bundle: Path,
        security: Path,
        pool: Path,
        duration_s: float,
        outputs: list,
        link: str,
    ):
        self.bed, self.work = bed, work
        links = [
            {"address": r.server_address, "rtt_ms": r.profile.rtt_ms, "jitter_ms": r.profile.jitter_ms}
            for r in bed.robots
        ]
        (work / "links.json").write_text(json.dumps(links))
        self.server = self._start(bed.server, "loadtests.netserver", "server",
                                  "--bundle", str(bundle), "--security", str(security),
                                  "--links", str(work / "links.json"), "--logs", str(work / "server-logs"))  # fmt: skip
        self.robots: dict[str, subprocess.Popen] = {}
        self.security, self.pool, self.duration_s, self.outputs = security, pool, duration_s, outputs
        self.link = link

    def _start(self, netns: str, module: str, log: str, *args: str) -> subprocess.Popen:
        command = [*self.bed.exec_prefix(netns), sys.executable, "-m", module, *args]
        stderr = open(self.work / f"{log}.log", "wb")
        return subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, text=True)

    def wait_line(self, process: subprocess.Popen, word: str, what: str, log: str) -> None:
        """Until ``process`` prints ``word`` (SystemExit, with the last line of its ``log``, if it
        prints something else, exits, or says nothing for ``START_TIMEOUT_S``)."""
        ready, _, _ = select.select([process.stdout], [], [], START_TIMEOUT_S)
        line = process.stdout.readline() if ready else ""
        if line.strip() != word:
            time.sleep(0.5)  # its last words
            last = (self.work / f"{log}.log").read_text(errors="replace").strip().splitlines()[-1:] or ["(no output)"]
            raise SystemExit(f"error: {what} did not start (exit {process.poll()}): {last[0]}")

    def start_robots(self) -> None:
        names = robot_names(len(self.bed.robots))
        for robot, name, outputs in zip(self.bed.robots, names, self.outputs, strict=True):
            self.robots[name] = self._start(
                robot.netns, "loadtests.netrobot", name, "--robot", name,
                "--config", str(self.security / name / "zenoh.json5"), "--pool", str(self.pool),
                "--index", str(robot.index - 1), "--out", str(self.work / f"{name}.json"),
                "--duration", str(self.duration_s), "--outputs", ",".join(outputs), "--link", self.link,
            )  # fmt: skip
        for name, process in self.robots.items():
            self.wait_line(process, "warm", f"robot {name}", name)

    def go(self, start_ns: int) -> None:
        for process in self.robots.values():
            process.stdin.write(f"{start_ns}\n")
            process.stdin.flush()

    def results(self) -> dict[str, dict]:
        out = {}
        for name, process in self.robots.items():
            if process.wait(60) != 0:
                raise SystemExit(f"error: robot {name} failed (exit {process.returncode}); see {self.work}/{name}.log")
            out[name] = json.loads((self.work / f"{name}.json").read_text())
        return out

    def stop(self) -> None:
        for process in [*self.robots.values(), self.server]:
            if process.poll() is None:
                process.send_signal(signal.SIGTERM)
        for process in [*self.robots.values(), self.server]:
            try:
                process.wait(30)
            except subprocess.TimeoutExpired:
                process.kill()


def host_sysctls(args) -> dict[str, int]:
    """The TCP settings of every host (docs/deploy.md#real-networks): the recommended ones, with
    the options' values."""
    return {
        **RECOMMENDED_SYSCTLS,
        "net.ipv4.tcp_rto_min_us": round(args.tcp_rto_min_ms * 1000),
        "net.ipv4.tcp_notsent_lowat": args.tcp_notsent_lowat,
    }


def run_phase(phase: tuple, args, work: Path, bundle: Path, security: Path, pool: Path) -> dict:
    """One test bed, its robots driving for ``args.duration`` s; every robot's figures."""
    name, profiles, outputs = phase
    work.mkdir(parents=True, exist_ok=True)
    blackout = args.profile == "blackout"
    with NetBed(profiles, host_sysctls(args)) as bed:
        hosts = Hosts(bed, work, bundle, security, pool, args.duration, outputs, args.link)
        try:
            hosts.wait_line(hosts.server, "ready", "the server host", "server")
            hosts.start_robots()
            start_ns = time.time_ns() + int(0.5e9)
            hosts.go(start_ns)
            link_down = link_up = None
            with Progress(transient=True) as progress:
                task = progress.add_task(f"{name}: {len(profiles)} robots", total=args.duration)
                while (elapsed := (time.time_ns() - start_ns) / 1e9) < args.duration:
                    progress.update(task, completed=max(0.0, elapsed))
                    if blackout and link_down is None and elapsed >= args.duration / 2 - BLACKOUT_S / 2:
                        bed.blackout(bed.robots[0], True)
                        link_down = time.time_ns()
                    if link_down is not None and link_up is None and time.time_ns() - link_down >= BLACKOUT_S * 1e9:
                        bed.blackout(bed.robots[0], False)
                        link_up = time.time_ns()
                    time.sleep(0.02)
            robots = hosts.results()
        finally:
            hosts.stop()
    figures = {r: robot_figures(data) for r, data in robots.items()}
    for f, host in zip(figures.values(), bed.robots, strict=True):
        f["profile"] = host.profile.name
    phase = {"robots": figures, "fleet": fleet_figures(robots), "start_ns": start_ns}
    if blackout:
        phase["blackout"] = blackout_figures(robots, "r1", link_down, link_up)
        phase["outage_s"] = ((link_down - start_ns) / 1e9, (link_up - start_ns) / 1e9)
    phase["series"] = {r: latency_series(data, start_ns) for r, data in robots.items()}
    phase["lost_at_s"] = {r: lost_at(data, start_ns) for r, data in robots.items()}
    return phase


def latencies(data: dict) -> dict[int, float]:
    """Scan seq -> e2e (ms) of its action."""
    sent = {int(s): t for s, t in data["sent_ns"].items()}
    return {int(s): (a["received_ns"] - sent[int(s)]) / 1e6 for s, a in data["actions"].items()}


def wrong_actions(data: dict) -> int:
    """Actions for another robot, or for another scan than the seq they came under."""
    sent = {int(s): t for s, t in data["sent_ns"].items()}
    return sum(a["robot"] != data["robot"] or a["stamp_ns"] != sent[int(s)] for s, a in data["actions"].items())


def robot_figures(data: dict) -> dict:
    e2e = latencies(data)
    rtt = data["link"]["rtt_ms_p50"]
    sent = len(data["sent_ns"])
    in_budget = sum(ms - rtt <= BUDGET_MS for ms in e2e.values())
    values = np.array(list(e2e.values())) if e2e else np.zeros(1)
    return {
        "link": data["link"],
        "sent": sent,
        "answered": len(e2e),
        "within_budget": in_budget,
        "late": len(e2e) - in_budget,
        "lost": sent - len(e2e),
        "e2e_ms": {"p50": float(np.percentile(values, 50)), "p99": float(np.percentile(values, 99))},
        "wrong": wrong_actions(data),
        "stops": len(data["stops"]),
    }


def fleet_figures(robots: dict[str, dict]) -> dict:
    figures = [robot_figures(d) for d in robots.values()]
    sent = sum(f["sent"] for f in figures)
    return {
        "sent": sent,
        "within_budget_share": sum(f["within_budget"] for f in figures) / max(1, sent),
        "wrong": sum(f["wrong"] for f in figures),
    }


def blackout_figures(robots: dict[str, dict], cut: str, down_ns: int, up_ns: int) -> dict:
    """The cut robot's stop (after its last action) and resume (after the link came back), and
    the other robots' late or lost actions for scans sent during the outage."""
    stops = [s for s in robots[cut]["stops"] if down_ns - 0.5e9 <= s["stopped_ns"] <= up_ns]
    first = stops[0] if stops else None
    others = 0
    for name, data in robots.items():
        if name == cut:
            continue
        e2e, rtt = latencies(data), data["link"]["rtt_ms_p50"]
        for s, sent in data["sent_ns"].items():
            if down_ns <= sent <= up_ns + 1e9 and (int(s) not in e2e or e2e[int(s)] - rtt > BUDGET_MS):
                others += 1
    return {
        "outage_s": (up_ns - down_ns) / 1e9,
        "stopped_after_last_action_ms": None
        if first is None
        else (first["stopped_ns"] - first["last_action_ns"]) / 1e6,
        "resumed_after_link_back_s": None
        if first is None or "resumed_ns" not in first
        else (first["resumed_ns"] - up_ns) / 1e9,
        "deadline_ms": robots[cut]["deadline_s"] * 1000,
        "others_missed": others,
    }


def latency_series(data: dict, start_ns: int) -> list[tuple[float, float]]:
    sent = {int(s): t for s, t in data["sent_ns"].items()}
    return [((sent[s] - start_ns) / 1e9, ms) for s, ms in sorted(latencies(data).items())]


def lost_at(data: dict, start_ns: int) -> list[float]:
    """When (s into the run) each scan never answered was sent."""
    return [(t - start_ns) / 1e9 for s, t in data["sent_ns"].items() if s not in data["actions"]]


def plot(phases: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(phases), 1, figsize=(10, 3.5 * len(phases)), squeeze=False)
    for ax, (name, phase) in zip(axes[:, 0], phases.items(), strict=True):
        for robot, series in phase["series"].items():
            if series:
                t, ms = zip(*series, strict=True)
                profile = phase["robots"][robot]["profile"]
                ax.plot(t, ms, ".", markersize=2, label=f"{robot} ({profile})" if len(phase["series"]) <= 8 else None)
        ax.axhline(BUDGET_MS, color="red", linewidth=0.8, label=f"budget {BUDGET_MS:.0f} ms")
        lost = [t for times in phase["lost_at_s"].values() for t in times]
        if lost:
            top = 2 * max([BUDGET_MS] + [ms for series in phase["series"].values() for _, ms in series])
            ax.plot(lost, [top] * len(lost), "x", color="black", markersize=4, label=f"never answered ({len(lost)})")
        if "outage_s" in phase:
            ax.axvspan(*phase["outage_s"], color="grey", alpha=0.25, label="robot 1's link cut")
        ax.set_yscale("log")
        ax.set_xlabel("time in the run (s)")
        ax.set_ylabel("scan -> action (ms)")
        ax.set_title(f"{name}: {len(phase['series'])} robots")
        ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def others_share(phase: dict, but: str = "r1") -> float:
    """The share of the other robots' scans answered within the budget."""
    others = [f for r, f in phase["robots"].items() if r != but]
    return sum(f["within_budget"] for f in others) / max(1, sum(f["sent"] for f in others))


def checks(scenario: str, phases: dict) -> list[dict]:
    out = []
    for name, phase in phases.items():
        wrong = phase["fleet"]["wrong"]
        out.append(check(f"{name}: no wrong outputs", wrong == 0, f"{wrong} wrong actions"))
        target = ANSWERED_TARGET.get(name)
        share = phase["fleet"]["within_budget_share"]
        if target is not None:
            detail = f"{100 * share:.2f} % of scans answered within {BUDGET_MS:.0f} ms after the link's round trip"
            out.append(check(f"{name}: answered in time", share >= target, f"{detail} (target {100 * target:g} %)"))
    if scenario == "blackout":
        b = phases["blackout"]["blackout"]
        stop, resume, deadline = b["stopped_after_last_action_ms"], b["resumed_after_link_back_s"], b["deadline_ms"]
        stopped = f"stopped {stop} ms after the last action (deadline {deadline:.0f} ms)"
        out.append(check("blackout: stopped within the deadline", stop is not None and stop <= deadline, stopped))
        resumed = f"drove again {resume} s after the link came back (target {RESUME_WITHIN_S} s)"
        out.append(check("blackout: drove again soon", resume is not None and resume <= RESUME_WITHIN_S, resumed))
        missed = f"{b['others_missed']} late or lost actions of the other robots during the outage"
        out.append(check("blackout: no other robot missed", b["others_missed"] == 0, missed))
    if scenario == "squeezed":
        share = others_share(phases["squeezed"])
        detail = f"{100 * share:.2f} % of their scans within {BUDGET_MS:.0f} ms beside robot 1's full link"
        out.append(check("squeezed: the other robots answered in time", share >= ANSWERED_TARGET["lan"], detail))
    if scenario == "mixed":
        p99 = {n: np.mean([f["e2e_ms"]["p99"] for r, f in phases[n]["robots"].items() if r != "r1"]) for n in phases}
        detail = f"their mean p99 {p99['mixed']:.1f} ms beside a poor link, {p99['wifi']:.1f} ms without"
        out.append(
            check("mixed: Wi-Fi robots unaffected", p99["mixed"] <= (1 + MIXED_P99_WITHIN) * p99["wifi"], detail)
        )
    return out


def print_summary(result: dict) -> None:
    print(f"{result['robots']} robots over {result['link']}, {result['scenario']}: {SCENARIOS[result['scenario']]}")
    for name, phase in result["phases"].items():
        print(f"\n{name}:")
        print(" robot  profile     link rtt p50/p99 (ms)  loss    answered  in budget  late  lost  e2e p50/p99 (ms)  "
              "wrong  stops")  # fmt: skip
        for robot, f in phase["robots"].items():
            link, e2e = f["link"], f["e2e_ms"]
            print(f" {robot:<6} {f['profile']:<11} {link['rtt_ms_p50']:6.2f} / {link['rtt_ms_p99']:6.2f}       "
                  f"{100 * link['loss']:5.2f}%  {f['answered']:4d}/{f['sent']:<4d} {f['within_budget']:5d}     "
                  f"{f['late']:4d}  {f['lost']:4d}  {e2e['p50']:7.1f} / {e2e['p99']:7.1f}      {f['wrong']:3d}  "
                  f"{f['stops']:4d}")  # fmt: skip
        if "blackout" in phase:
            print(f" blackout of r1: {json.dumps(phase['blackout'])}")


def run(args, work: Path) -> dict:
    bundle, _ = prepare_model(0, 0, None, Path("model/default"))
    names = robot_names(args.robots)
    print(f"simulating the robots' scans and issuing {args.robots} certificates ...", flush=True)
    pool = scan_pool(trajectories=min(args.robots, 4), steps=400)
    np.savez(work / "pool.npz", ranges=pool.ranges, actions=pool.actions)
    security = work / "security"
    init_deployment(security, ["probe", *names], router_endpoint=f"tls/{ROUTER_NAME}:7447", hosts=[ROUTER_NAME])
    phases = {}
    for phase in phase_profiles(args.profile, args.robots):
        phases[phase[0]] = run_phase(phase, args, work / phase[0], bundle, security, work / "pool.npz")
    result = {"robots": args.robots, "scenario": args.profile, "link": args.link, "duration_s": args.duration}
    result["phases"] = phases
    result["checks"] = checks(args.profile, phases)
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog="scenarios:\n" + "\n".join(f"  {k:<10} {v}" for k, v in SCENARIOS.items()),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    parser.add_argument("--robots", type=int, default=25, help="robot hosts, each on its own link (default 25)")
    parser.add_argument("--profile", choices=list(SCENARIOS), default="wifi", help="the links (default wifi)")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds every robot drives (default 30)")
    rto_ms, lowat = (
        RECOMMENDED_SYSCTLS["net.ipv4.tcp_rto_min_us"] / 1000,
        RECOMMENDED_SYSCTLS["net.ipv4.tcp_notsent_lowat"],
    )
    parser.add_argument(
        "--tcp-rto-min-ms",
        type=float,
        default=rto_ms,
        help="every host's TCP minimum retransmission "
        f"timeout (net.ipv4.tcp_rto_min_us; default {rto_ms:g}, as recommended; Linux's own: 200)",
    )
    parser.add_argument(
        "--tcp-notsent-lowat",
        type=int,
        default=lowat,
        help="every host's limit of unsent bytes in "
        f"a TCP socket (net.ipv4.tcp_notsent_lowat; default {lowat}, as recommended; Linux's own: "
        "4294967295)",
    )
    parser.add_argument("--link", choices=LINKS, default="tls", help="the robots' Zenoh link (default tls)")
    parser.add_argument("--png", type=Path, help="plot each robot's latency over the run here")
    add_report_options(parser)
    args = parser.parse_args(argv)
    if args.profile in ("mixed", "squeezed") and args.robots < 2:
        parser.error(f"--profile {args.profile} needs at least 2 robots (one on the bad link)")
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))  # unwind: the test bed is removed
    if args.logs:
        args.logs.mkdir(parents=True, exist_ok=True)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            result = run(args, args.logs or Path(tmp))
    except NetBedError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.png:
        plot(result["phases"], args.png)
    for phase in result["phases"].values():
        phase.pop("series")
        phase.pop("lost_at_s")
    return conclude(result, args, print_summary)


if __name__ == "__main__":
    sys.exit(main())
