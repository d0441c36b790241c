"""Latency and capacity load test of the PACT server against the robots' scan period.

    python loadtests/latency.py --layers 24                  # 1 robot, 24-layer paper preset
    python loadtests/latency.py --bundle B --sensor hokuyo-utm30lx --robots 10   # 270 deg, 40 Hz
    python loadtests/latency.py --layers 24 --robots 12 --baseline --json out.json --check
    python loadtests/latency.py --sweep --png docs/images/loadtest_sweep.png
    python loadtests/latency.py --modality rgb --layers 3 --robots 4   # camera frames, rgb_small preset

What one run does: build the ``--preset`` (``paper`` for LiDAR, ``rgb_small`` for rgb) with
``--layers`` layers (random weights, cached under build/loadtests/, unless ``--bundle`` or
``--checkpoint`` is given) and export it; measure the GEMM peak of this machine; start the
backbone, the three head workers and the monitor as separate processes on a free loopback port;
drive ``--robots`` simulated robots with real simulated scans of the ``--sensor`` preset (its beams,
range and rate; ``--rate`` overrides the rate, the deadline is the scan period) (``--modality
rgb``: rendered camera frames, compressed once, with discrete expert actions) for ``--warmup`` +
``--duration`` seconds; stop every process it started (also on Ctrl-C or a failed start);
print and optionally write the results.
Only 127.0.0.1 is ever used. See docs/loadtest.md for what each number means.

This module is the command line and the wiring: the model comes from ``loadtests.bundles``, the
traffic from ``loadtests.traffic``, each measurement from ``loadtests.measure`` (numbers by
``loadtests.analysis``, ``loadtests.floor``, ``loadtests.flops``), the sweep plot from
``loadtests.plots``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

from clients.report import write_json
from export.spec import BUNDLE_VARIANTS
from loadtests.bundles import (
    CACHE,
    DEFAULT_PRESET,
    MODALITIES,
    bundle_config,
    prepare_model,
    with_variant,
)
from loadtests.flops import step_numbers
from loadtests.measure import meets_budget, run_baseline, run_secure, run_serving
from server.launch import SMALL_MACHINE_CPUS, heads_together_by_default
from sim.scanners import SCANNERS

SWEEP_LAYERS = (3, 6, 12, 24)
# The paper's measured inference time on an RTX 3090 (Sec. 5; docs/design.md#the-model-from-the-paper).
PAPER_RTX3090_MS = {3: 16.0, 24: 23.0}
TARGETS = {"p99_ms_1_robot_24_layers": 10.0, "baseline_ratio": 10.0, "capacity": {24: 12, 3: 25}}


def print_summary(results: dict) -> None:
    from loadtests.floor import describe, describe_trunks

    e = results["e2e_ms"]
    print(
        f"\n{results['layers']} layers, {results['robots']} robot(s) at {results['rate_hz']} Hz, "
        f"budget {results['budget_ms']:.1f} ms"
    )
    print(f"  e2e ms   p50 {e['p50']}  p95 {e['p95']}  p99 {e['p99']}  max {e['max']}  (n={e['n']})")
    print(f"  misses   {results['deadline_misses']}  messages {results['messages']}")
    load, cpus = results["load_average_1m"], results["machine"]["cpus"]
    print(f"  machine load average (1 min) before/after: {load} on {cpus} cores")
    print(f"  rate/robot {results['rate_hz_per_robot']}")
    for stage, s in results["stages_ms"].items():
        print(f"  stage {stage:18s} p50 {s['p50']}  p99 {s['p99']}")
    print(f"  {describe(results['compute_floor'], cpus)}")
    if "trunk_comparison" in results:
        print(f"  {describe_trunks(results['trunk_comparison'], results['compute_floor'])}")
    cores = results["cpu_cores"]
    print(f"  CPU cores {sum(cores.values()):.2f} in all: " + ", ".join(f"{n} {c}" for n, c in cores.items()))
    per_step = results["cpu_per_robot_step_ms"]
    print(f"  CPU per robot-step: served {per_step['served_ms']} ms, compute floor {per_step['floor_ms']} ms "
          f"(x{per_step['ratio']})")  # fmt: skip
    print(f"  backbone CPU {results['backbone_cpu_cores']} cores; achieved {results['achieved_gflops']} GFLOP/s "
          f"of a {results['gemm_peak']['gflops']:.0f} GFLOP/s GEMM peak")  # fmt: skip
    if "baseline" in results:
        b = results["baseline"]
        print(f"  baseline e2e p50 {b['e2e_ms']['p50']}  p99 {b['e2e_ms']['p99']}  misses {b['deadline_misses']}")
        print(f"  speed-up (baseline / serving) p50 x{b['ratio_p50']}  p99 x{b['ratio_p99']}")
    if "secure" in results:
        s = results["secure"]
        print(f"  secure (mTLS + access control through the router): e2e p50 {s['e2e_ms']['p50']}  "
              f"p99 {s['e2e_ms']['p99']}  misses {s['deadline_misses']}/{s['messages']['sent']}")  # fmt: skip
    if "secure_flooded" in results:
        s = results["secure_flooded"]
        print(f"  secure, two robots flooding beside them: e2e p50 {s['e2e_ms']['p50']}  "
              f"p99 {s['e2e_ms']['p99']}  misses {s['deadline_misses']}/{s['messages']['sent']}")  # fmt: skip
        for robot, f in s.get("beside", {}).items():
            print(f"    {robot}: {f['sent']} messages of {f['bytes']} B at {f['rate_hz']} Hz")
    if "capacity" in results:
        print(f"  capacity {results['capacity']}  (FLOP-bound limit {results.get('flop_bound_robots')})")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python loadtests/latency.py",
        description="Load-test the PACT server on loopback against the 13 Hz budget (see docs/loadtest.md).",
    )
    p.add_argument("--layers", type=int, default=24, help="layers of the model under test (default 24)")
    p.add_argument(
        "--modality",
        choices=sorted(MODALITIES),
        default="lidar",
        help="lidar: LaserScans; rgb: camera frames and discrete actions (Habitat-style agent)",
    )
    p.add_argument(
        "--trunk",
        choices=("window", "streaming"),
        default="window",
        help="trunk of a random model: window (K-step windows) or streaming (per-robot caches; the "
        "compute floor then also times the window trunk of the same shape, side by side)",
    )
    p.add_argument("--preset", help="model preset (default: paper for lidar, rgb_small for rgb)")
    p.add_argument("--encoding", choices=("png", "jpeg"), default="png", help="rgb frame compression (default png)")
    p.add_argument("--robots", type=int, default=1, help="simulated robots (default 1)")
    p.add_argument(
        "--sensor",
        choices=sorted(SCANNERS),
        default="sim",
        help="the robots' scanner: its beams, range and rate (default sim); "
        + "; ".join(f"{s.name}: {s.description}" for s in SCANNERS.values()),
    )
    p.add_argument("--rate", type=float, default=None, help="scan rate per robot, Hz (default: the sensor's)")
    p.add_argument("--duration", type=float, default=10.0, help="measured seconds per run (default 10)")
    p.add_argument("--warmup", type=float, default=2.0, help="seconds sent before measuring (default 2)")
    p.add_argument("--budget-ms", type=float, default=None, help="deadline, ms (default: the scan period, 1000/rate)")
    p.add_argument("--bundle", type=Path, help="serve this bundle instead of a random model")
    p.add_argument("--checkpoint", type=Path, help="export and serve this run directory (also used by --baseline)")
    p.add_argument("--baseline", action="store_true", help="also run the paper-style PyTorch eager path")
    p.add_argument(
        "--secure",
        action="store_true",
        help="also run the same robots on the secure stack (router with access control, mTLS; docs/security.md)",
    )
    p.add_argument(
        "--flood",
        action="store_true",
        help="with --secure: then the secure stack again with two robots flooding it beside the measured ones, 1 MiB "
        "junk at 100 Hz and valid scans at 2 kHz (loadtests/flood.py; docs/security.md)",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        help="a Zenoh JSON5 config for every process of the run, the servers and the load generator (the same as "
        "setting $ZENOH_CONFIG; the run's own endpoints win over it, as every pact command's flags do)",
    )
    p.add_argument("--sweep", action="store_true", help=f"capacity search over layers {SWEEP_LAYERS}")
    p.add_argument("--sweep-layers", type=lambda s: tuple(int(x) for x in s.split(",")), default=SWEEP_LAYERS)
    p.add_argument("--start-robots", type=int, default=4, help="first robot count of the capacity search")
    p.add_argument("--max-robots", type=int, default=64, help="largest robot count the search tries")
    p.add_argument("--json", type=Path, help="write the results here")
    p.add_argument("--png", type=Path, help="sweep plot (default: beside --json, or build/loadtests/)")
    p.add_argument("--check", action="store_true", help="exit 1 when the main run misses the budget")
    p.add_argument("--backbone-threads", type=int, help="ONNX Runtime threads of the backbone (default: its own)")
    p.add_argument(
        "--variant",
        choices=BUNDLE_VARIANTS,
        default="fp32",
        help="tokenizer/trunk variant the backbone serves; the model is re-exported with it when needed "
        "(bf16: AOTInductor for this CPU's AMX, see docs/export.md)",
    )
    p.add_argument(
        "--backbone-args",
        default="",
        help="more `pact serve backbone` flags, one string: --backbone-args='--max-tokenize 16' (note the =)",
    )
    p.add_argument(
        "--baseline-threads",
        type=int,
        default=1,
        help="torch threads of the baseline (default 1: on 2 busy cores 2 threads were 2.5x slower, see docs)",
    )
    p.add_argument(
        "--nice",
        type=int,
        default=0,
        help="scheduling priority of the services and the robots (e.g. -10, needs root; default 0: unchanged)",
    )
    p.add_argument("--aligned", action="store_true", help="robots publish together (best case for batching)")
    layout = p.add_mutually_exclusive_group()
    layout.add_argument(
        "--heads-together",
        dest="heads_together",
        action="store_const",
        const=True,
        help="the three heads in one process (`pact serve head policy odometry mapping`); default: "
        f"what `pact up` runs here (together on <= {SMALL_MACHINE_CPUS} cores, else apart)",
    )
    layout.add_argument(
        "--heads-apart", dest="heads_together", action="store_const", const=False, help="one process per head"
    )
    p.add_argument(
        "--outputs",
        type=lambda v: tuple(t for t in v.split(",") if t),
        default=("action",),
        help="what each robot subscribes to, of action,pose,map (default action: a pose or map is "
        "sent, and a map computed, only for a subscriber; the compute floor counts what is computed)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pool-steps", type=int, default=300, help="simulated steps per pooled trajectory")
    args = p.parse_args(argv)
    if args.heads_together is None:  # what `pact up` runs on this machine
        args.heads_together = heads_together_by_default()
    if args.rate is None:
        args.rate = SCANNERS[args.sensor].rate_hz
    if args.budget_ms is None:
        args.budget_ms = 1000.0 / args.rate
    if min(args.layers, args.robots) < 1 or args.rate <= 0 or args.duration <= 0 or args.warmup < 0:
        p.error("--layers and --robots must be >= 1, --rate and --duration > 0, --warmup >= 0")
    if args.bundle is not None and args.sweep:
        p.error("--sweep builds its own models; it cannot take --bundle")
    if args.zenoh_config is not None and not args.zenoh_config.is_file():
        p.error(f"--zenoh-config {args.zenoh_config} is not a file")
    if args.flood and not args.secure:
        p.error("--flood floods the secure stack; it needs --secure")
    if args.secure and args.sweep:
        p.error("--secure measures the main run only; it cannot take --sweep")
    if args.baseline and args.modality != "lidar":
        p.error("--baseline (the paper-style PyTorch server) speaks LaserScans only")
    args.preset = args.preset or DEFAULT_PRESET[args.modality]
    return args


def main(argv: list[str] | None = None) -> int:
    from loadtests.floor import (
        compare_trunks,
        compute_floor,
        computed_heads,
        describe,
        describe_trunks,
        served_per_step,
    )
    from loadtests.flops import gemm_peak_gflops
    from loadtests.traffic import traffic_pool
    from server.supervisor import handle_termination

    args = parse_args(argv)
    if args.zenoh_config is not None:  # every session of the run, this one's and its children's, reads it
        os.environ["ZENOH_CONFIG"] = str(args.zenoh_config.resolve())
    handle_termination()  # SIGTERM unwinds the `with` blocks, so every service is stopped
    if args.nice:  # before any thread starts, so Zenoh's and ONNX Runtime's threads inherit it
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    work = Path(tempfile.mkdtemp(prefix="pact-loadtest-"))
    print(f"logs of the services: {work}", flush=True)
    threads = os.cpu_count() or 1
    all_threads, one_thread = gemm_peak_gflops(threads), gemm_peak_gflops(1)
    # On a busy machine all threads can be slower than one: the peak is the better of the two.
    peak = {"gflops": round(max(all_threads, one_thread), 1), "gflops_all_threads": round(all_threads, 1)}
    peak.update(gflops_1_thread=round(one_thread, 1), threads=threads)
    print(f"GEMM peak (ONNX Runtime fp32 MatMul 1024^3): {peak['gflops']} GFLOP/s on {threads} threads", flush=True)
    model = (args.layers, args.seed, args.bundle, args.checkpoint, args.preset, args.modality)
    bundle, checkpoint = prepare_model(*model, args.trunk)
    bundle = with_variant(bundle, checkpoint, args.variant)
    cfg = bundle_config(bundle)
    floor = compute_floor(bundle, args.variant, args.robots, args.rate, computed_heads(args.outputs))
    print(describe(floor, threads), flush=True)
    trunks = None
    if cfg.trunk == "streaming" and args.bundle is None and args.checkpoint is None:
        trunks = compare_trunks(prepare_model(*model, "window")[0], bundle, args.robots)
        print(f"  {describe_trunks(trunks, floor)}", flush=True)
    pool = traffic_pool(cfg, args.pool_steps, args.seed, args.encoding, SCANNERS[args.sensor].layout())

    swept = sweep(args, pool, peak, work) if args.sweep else {}
    reuse = next((r for r in swept.get("sweep", []) if r["layers"] == args.layers and args.robots == 1), None)
    if reuse is not None and args.checkpoint is None:  # the sweep already measured the main run: one robot
        main_run, base = reuse["one_robot"], reuse.get("baseline")
    else:
        main_run = run_serving(bundle, pool, args, [args.robots], work / "main")["runs"][0]
        base = None
        if args.baseline:
            base = run_baseline(checkpoint, args.layers, pool, args, args.robots, work / "baseline")
    # Right after the plain run: the same robots and traffic on the secure stack.
    secure = run_secure(bundle, pool, args, args.robots, work) if args.secure else None
    flooded = run_secure(bundle, pool, args, args.robots, work, flood=True) if args.flood else None
    results = {
        "layers": cfg.n_layer,  # the served model's (--layers only shapes a random model)
        "sensor": args.sensor,
        "rate_hz": args.rate,
        "budget_ms": round(args.budget_ms, 3),
        "duration_s": args.duration,
        "bundle": str(bundle),
        **main_run,
        "backbone_cpu_cores": main_run["cpu_cores"].get("backbone"),
        "gemm_peak": peak,
        **step_numbers(cfg, args.rate, peak, main_run),
        "compute_floor": floor,
        "trunk": cfg.trunk,
        **({"trunk_comparison": trunks} if trunks else {}),
        "cpu_per_robot_step_ms": served_per_step(floor, main_run["cpu_cores"], args.robots, args.rate),
        "modality": cfg.observation,
        "preset": cfg.preset,
        "phases": "aligned" if args.aligned else "random",
        "heads_together": args.heads_together,
        "outputs": list(args.outputs),
        "backbone_args": args.backbone_args,
        "variant": args.variant,
        "machine": {"cpus": threads, "nice": args.nice, "note": "shared with other work; see docs/loadtest.md"},
    }
    if base is not None:
        results["baseline"] = base if "ratio_p50" in base else _with_ratio(base, main_run)
    if secure is not None:
        results["secure"] = secure
    if flooded is not None:
        results["secure_flooded"] = flooded
    results.update(swept)
    print_summary(results)
    if args.json:
        write_json(args.json, results)
        print(f"wrote {args.json}")
    if args.check and not meets_budget(main_run, args.budget_ms):
        print(f"FAIL: the budget of {args.budget_ms:.4g} ms was missed", file=sys.stderr)
        return 1
    return 0


def _with_ratio(base: dict, served: dict) -> dict:
    def ratio(key: str) -> float | None:
        a, b = base["e2e_ms"][key], served["e2e_ms"][key]
        return round(a / b, 2) if a and b else None

    return {**base, "ratio_p50": ratio("p50"), "ratio_p99": ratio("p99")}


def sweep(args, pool, peak: dict, work: Path) -> dict:
    """For each layer count: 1-robot latency (and baseline), then the capacity search; plot."""
    from loadtests.plots import plot_sweep

    rows = []
    for layers in args.sweep_layers:
        bundle, checkpoint = prepare_model(layers, args.seed, None, None, args.preset, args.modality, args.trunk)
        bundle = with_variant(bundle, checkpoint, args.variant)
        served = run_serving(bundle, pool, args, [1], work / f"L{layers}", search=True)
        one = served["runs"][0]
        row = {"layers": layers, "one_robot": one, **step_numbers(bundle_config(bundle), args.rate, peak, one)}
        row.update(capacity=served["capacity"], trials=served["trials"])
        if args.baseline:
            row["baseline"] = _with_ratio(
                run_baseline(checkpoint, layers, pool, args, 1, work / f"L{layers}-base"), one
            )
        row["fraction_of_flop_bound"] = round(row["capacity"] / max(row["flop_bound_robots"], 1), 3)
        rows.append(row)
        print(f"{layers} layers: capacity {row['capacity']} robots (FLOP-bound {row['flop_bound_robots']})", flush=True)
    png = args.png or (args.json.with_suffix(".png") if args.json else CACHE / "sweep.png")
    plot_sweep(rows, args.budget_ms, PAPER_RTX3090_MS, TARGETS["capacity"], png)
    print(f"wrote {png}")
    return {"capacity": {str(r["layers"]): r["capacity"] for r in rows}, "sweep": rows, "sweep_png": str(png)}


def cli(argv: list[str] | None = None) -> int:
    """``main`` with a service failure reported as one clear message (exit 2), not a traceback."""
    from server.supervisor import ServiceError

    try:
        return main(argv)
    except ServiceError as err:
        print(f"load test failed: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(cli())
