"""The demo: the whole system with the checked-in default model and one closed-loop robot.

    python -m clients.demo [--duration 60] [--out reports/demo]

1. Exports ``model/default`` to an ONNX bundle (cached under build/demo/, keyed by the
   checkpoint's content, so a second run starts at once), through ``pact export``.
2. Starts the backbone, the three head workers and the monitor as separate processes on a
   free loopback port and waits until the pipeline answers a probe.
3. Drives the simulated MuSHR car in closed loop for ``--duration`` seconds on the actions it
   receives, with a live line showing its latency against the 13 Hz budget and the monitor's
   verdict.
4. Writes the report folder (drive.json, trajectory.png, local_maps.png; see clients/report.py)
   and stops every process it started, also on Ctrl-C or when a service fails to start.
"""

from __future__ import annotations

import argparse
import hashlib
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
DEFAULT_MODEL = REPO / "model" / "default"
BUNDLE_CACHE = REPO / "build" / "demo"


def checkpoint_digest(run_dir: Path) -> str:
    """Short sha256 over the checkpoint's config and weights: the bundle cache key."""
    h = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        h.update((run_dir / name).read_bytes())
    return h.hexdigest()[:16]


def cached_bundle(run_dir: Path, cache: Path = BUNDLE_CACHE) -> Path:
    """The bundle of ``run_dir``, exported (and verified) by ``pact export`` unless cached."""
    missing = [n for n in ("config.json", "model.safetensors") if not (run_dir / n).is_file()]
    if missing:
        raise SystemExit(f"demo: no checkpoint at {run_dir} (missing {', '.join(missing)})")
    bundle = cache / f"bundle-{checkpoint_digest(run_dir)}"
    if not (bundle / "manifest.json").is_file():
        print(f"exporting {run_dir} to {bundle} ...", flush=True)
        cmd = [sys.executable, "-m", "pact", "export", "--checkpoint", str(run_dir), "--out", str(bundle)]
        if subprocess.run(cmd, check=False).returncode != 0:
            raise SystemExit("demo: pact export failed (see above)")
    return bundle


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clients.demo", description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=DEFAULT_MODEL, help="model run directory")
    parser.add_argument("--duration", type=float, default=60.0, help="seconds to drive (default 60)")
    parser.add_argument("--rate", type=float, default=13.0, help="LiDAR rate, Hz")
    parser.add_argument("--map", default="procedural", help="map_server YAML or 'procedural'")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=REPO / "reports" / "demo", help="report folder")
    parser.add_argument("--cache", type=Path, default=BUNDLE_CACHE, help="where exported bundles are kept")
    args = parser.parse_args(argv)

    from clients.live import LiveLine
    from clients.report import write_drive_report
    from clients.robot import SimRobot
    from clients.stack import peer_options, serving
    from server.supervisor import ServiceError, handle_termination

    handle_termination()
    bundle = cached_bundle(args.checkpoint, args.cache)
    logs = Path(tempfile.mkdtemp(prefix="pact-demo-"))
    print(f"starting backbone, heads and monitor (logs in {logs}) ...", flush=True)
    try:
        with serving(bundle, logs, args.rate) as (_services, port):
            robot = SimRobot(args.map, options=peer_options(port), rate_hz=args.rate, seed=args.seed)
            with robot, LiveLine(robot.client, args.rate) as live:
                print(f"driving for {args.duration:.0f} s on received actions ...", flush=True)
                report = robot.drive(args.duration, on_step=live.step)
                monitor = robot.client.robot_status()
    except ServiceError as err:
        print(f"demo: {err}", file=sys.stderr)
        return 1
    extra = {"bundle": str(bundle), "map": args.map, "seed": args.seed, "rate_hz": args.rate, "monitor": monitor}
    write_drive_report(args.out, report, robot.sim.map, extra)
    m = report.metrics()
    print(
        f"drove {m['metres_driven']} m in {m['seconds']} s: {m['crashes']} crash(es), {m['goals_reached']} goal(s), "
        f"{m['late_actions']} late action(s); e2e p99 {m['e2e_ms']['p99']} ms; odometry ATE {m['odometry_ate_m']} m; "
        f"map MSE {m['map_mse']} (this drive's mean map: {m['map_mse_mean_map']})"
    )
    print(f"report: {args.out}/drive.json, trajectory.png, local_maps.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
