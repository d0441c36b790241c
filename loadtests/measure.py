"""One measurement against running services: drive a fleet of robots for warm-up + duration
seconds and summarise what came back (latency, misses, stages, CPU per process), the capacity
search over robot counts, and the three stacks a run measures: the plain serving stack, the
secure one (mTLS, access control) and the paper-style baseline."""

from __future__ import annotations

import contextlib
import gc
import os
import shlex
import time
from contextlib import contextmanager
from pathlib import Path

from loadtests.bundles import bundle_config


def measure(session, services, pool, args, robots: int, tag: str, options_for=None) -> dict:
    """Drive ``robots`` robots for warmup + duration seconds and summarise what came back
    (``options_for``: each robot on its own session, as its own identity)."""
    import psutil
    from tqdm import tqdm

    from loadtests.analysis import analyze
    from loadtests.traffic import Fleet
    from server import protocol

    statuses: list[dict] = []

    def on_status(sample) -> None:
        try:
            statuses.append(protocol.decode_status(sample.payload.to_bytes()))
        except protocol.ProtocolError:
            pass

    status_sub = session.declare_subscriber(protocol.MONITOR_STATUS_KEY, on_status)
    names = robot_names(tag, robots)
    fleet = Fleet(
        session,
        names,
        pool,
        args.rate,
        seed=args.seed,
        aligned=args.aligned,
        options_for=options_for,
        outputs=args.outputs,
    )
    total = args.warmup + args.duration
    watched = {s.name: psutil.Process(s.process.pid) for s in services.services}
    watched["loadgen"] = psutil.Process()  # this process: robots, encoding, receiving
    cpu0 = {name: _cpu_s(p) for name, p in watched.items()}
    load0 = os.getloadavg()[0]
    wall0 = time.monotonic()
    try:
        with tqdm(total=round(total, 1), desc=f"{tag}: {robots} robot(s)", unit="s", leave=False, disable=None) as bar:
            with no_collector_pauses():
                start_ns = fleet.run(total, on_tick=lambda t: bar.update(round(t, 1) - bar.n))
        wall = time.monotonic() - wall0
        cpu = {name: (_cpu_s(p) - cpu0[name]) / wall for name, p in watched.items()}
        logs = fleet.collect(linger_s=args.budget_ms / 1000 + 0.25)
    finally:
        fleet.close()
        status_sub.undeclare()
    services.check_alive()
    result = {"robots": robots, **analyze(logs, start_ns, args.warmup, total, args.budget_ms)}
    result["cpu_cores"] = {name: round(c, 3) for name, c in cpu.items()}
    # How busy the machine was besides us: the 1-minute load average before and after the run.
    result["load_average_1m"] = [round(load0, 2), round(os.getloadavg()[0], 2)]
    if statuses:
        result["monitor"] = {k: statuses[-1].get(k) for k in ("batch", "alerts") if k in statuses[-1]}
    return result


@contextmanager
def no_collector_pauses():
    """No full garbage collection in this process while the robots run: it keeps every reply,
    and at 100 robots a generation-2 collection over them paused the whole fleet for 115-160 ms
    (publishing and receiving), which read as the server's deadline misses. Nothing of the run
    is cyclic garbage; collection resumes after it."""
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
        gc.unfreeze()


def robot_names(tag: str, robots: int) -> list[str]:
    return [f"{tag}-{i}" for i in range(robots)]


def _cpu_s(process) -> float:
    try:
        t = process.cpu_times()
        return t.user + t.system
    except Exception:  # the process is gone; check_alive reports it
        return 0.0


def meets_budget(result: dict, budget_ms: float) -> bool:
    p99 = result["e2e_ms"]["p99"]
    return p99 is not None and p99 <= budget_ms and result["deadline_misses"] == 0


def capacity_search(run, budget_ms: float, start: int, max_robots: int) -> tuple[int, list[dict]]:
    """Most robots that meet the budget: double from ``start`` until a failure, then bisect."""
    trials: list[dict] = []
    good, bad, n = 0, None, start
    while n <= max_robots:
        trials.append(run(n))
        if not meets_budget(trials[-1], budget_ms):
            bad = n
            break
        good, n = n, n * 2
    if bad is None and good < max_robots and n > max_robots:
        trials.append(run(max_robots))
        if meets_budget(trials[-1], budget_ms):
            return max_robots, trials
        bad = max_robots
    while bad is not None and bad - good > max(1, good // 10):
        n = (good + bad) // 2
        trials.append(run(n))
        if meets_budget(trials[-1], budget_ms):
            good = n
        else:
            bad = n
    return good, trials


def run_serving(
    bundle: Path,
    pool,
    args,
    robot_counts,
    log_dir: Path,
    search: bool = False,
    security: Path | None = None,
    beside=None,
) -> dict:
    """Start the services once; measure each robot count, then (``search``) find the capacity.
    ``security``: the secure stack (`pact security init` admitting :func:`secure_robots`), each
    robot joining with its own certificate. ``beside(port)``: a context manager running during
    each measurement (the flooding robots); what it yields goes into the run's result as
    ``beside``."""
    from clients.stack import join_options, open_peer, serving

    backbone_args = ("--threads", str(args.backbone_threads)) if args.backbone_threads else ()
    backbone_args += ("--variant", args.variant, *shlex.split(args.backbone_args))
    cfg = bundle_config(bundle)
    image_size = cfg.image_size if cfg.observation == "rgb" else None
    stack = {"backbone_args": backbone_args, "nice": args.nice, "image_size": image_size}
    stack["heads_together"], stack["security"] = args.heads_together, security
    with serving(bundle, log_dir, args.rate, **stack) as (services, port):
        session = open_peer(port, security)
        options_for = None if security is None else (lambda robot: join_options(port, security, robot))
        trials = 0

        def run(n: int) -> dict:
            nonlocal trials
            trials += 1
            with beside(port) if beside else contextlib.nullcontext() as extra:
                r = measure(session, services, pool, args, n, tag=f"t{trials}", options_for=options_for)
            if extra is not None:
                r["beside"] = extra
            verdict = "within budget" if meets_budget(r, args.budget_ms) else "MISSED"
            print(f"  {n:3d} robot(s): e2e p50 {r['e2e_ms']['p50']} p99 {r['e2e_ms']['p99']} ms, "
                  f"misses {r['deadline_misses']}/{r['messages']['sent']}: {verdict} (load {r['load_average_1m']})",
                  flush=True)  # fmt: skip
            return r

        try:
            result: dict = {"runs": [run(n) for n in robot_counts]}
            if search:
                result["capacity"], result["trials"] = capacity_search(
                    run, args.budget_ms, args.start_robots, args.max_robots
                )
            return result
        finally:
            session.close()


def secure_robots(robot_counts) -> list[str]:
    """Every robot id a run over ``robot_counts`` uses (one trial each), and the probe."""
    return ["probe", *(r for t, n in enumerate(robot_counts, 1) for r in robot_names(f"t{t}", n))]


def run_secure(bundle: Path, pool, args, robots: int, work: Path, flood: bool = False) -> dict:
    """The same run on the secure stack: certificates for this run's robots, made in ``work``;
    with ``flood``, beside the robots flooding it (loadtests/flood.py)."""
    from loadtests.flood import FLOODERS, flooding
    from server.security.deployment import init_deployment

    out = work / ("security-flooded" if flood else "security")
    init_deployment(out, [*secure_robots([robots]), *(FLOODERS if flood else ())])
    beside = (lambda port: flooding(port, out)) if flood else None
    log_dir = work / ("secure-flooded" if flood else "secure")
    return run_serving(bundle, pool, args, [robots], log_dir, security=out, beside=beside)["runs"][0]


def run_baseline(checkpoint: Path | None, layers: int, pool, args, robots: int, log_dir: Path) -> dict:
    from clients.stack import open_peer
    from loadtests.baseline_server import serving_baseline

    with serving_baseline(checkpoint, layers, log_dir, threads=args.baseline_threads, nice=args.nice) as (
        services,
        port,
    ):
        session = open_peer(port)
        try:
            return measure(session, services, pool, args, robots, tag="baseline")
        finally:
            session.close()
