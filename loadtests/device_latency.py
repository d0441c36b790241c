"""The served graphs' latency on an accelerator (or this CPU) through PyTorch, for the capacity targets.

    python loadtests/device_latency.py --device cuda --json out.json    # on a GPU machine
    python loadtests/device_latency.py --device cpu --layers 3 --batches 1,4

The load test (loadtests/latency.py) serves ONNX Runtime on the CPU, and its compute floor says
the targets are out of this 2-core machine's reach (docs/loadtest.md). This script answers the
next question, what a GPU would do, with the model's own modules (``export.modules``, the ones
the bundle exports; the ``paper`` preset, random weights) and PyTorch alone, which the GPU
machines have installed. Each call is timed as a server makes it: host arrays in, host arrays
out (the copies both ways and the synchronisation included), median of ``--repeats`` runs with
the modes interleaved. Modes: ``eager`` (fp32) and ``eager-bf16`` everywhere; on CUDA also
``graph`` and ``graph-bf16``, a CUDA graph captured once per shape and replayed (no per-op
launch cost, which dominates a 24-layer trunk at batch 1).

The summary applies the compute floor's arithmetic (``loadtests/floor.py``) to each mode: one
scan's compute path (tokenizer + trunk + slowest head at batch 1, against the 10 ms target)
and one 13 Hz period of the target robot counts (12 at 24 layers, 25 at 3) done as one call of
each graph, against the 76.9 ms budget. It is compute only: Zenoh, the processes and the
robots come on top, as the load test measures.
"""

from __future__ import annotations

import argparse
import copy
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

TARGET_ROBOTS = {24: 12, 3: 25}  # the capacity targets, by layer count
ONE_SCAN_TARGET_MS = 10.0


def modes_for(device: str) -> list[str]:
    return ["eager", "eager-bf16"] + (["graph", "graph-bf16"] if device == "cuda" else [])


def device_call(module: torch.nn.Module, host_args: tuple[np.ndarray, ...], device: str, mode: str) -> Callable:
    """A callable that runs ``module`` on ``device`` in ``mode`` as a server would: numpy in, numpy out."""
    dtype = torch.bfloat16 if mode.endswith("bf16") else torch.float32
    module = copy.deepcopy(module).to(device=device, dtype=dtype).eval()  # each mode its own copy
    pinned = [torch.from_numpy(a).pin_memory() if device == "cuda" else torch.from_numpy(a) for a in host_args]
    inputs = [torch.empty(a.shape, dtype=dtype, device=device) for a in pinned]

    def sync() -> None:
        if device == "cuda":
            torch.cuda.synchronize()

    def load() -> None:
        for dst, src in zip(inputs, pinned, strict=True):
            dst.copy_(src, non_blocking=True)

    if not mode.startswith("graph"):

        def run() -> np.ndarray:
            with torch.inference_mode():
                load()
                out = module(*inputs).float().cpu()
            sync()
            return out.numpy()

        return run

    with torch.inference_mode():
        stream = torch.cuda.Stream()
        stream.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(stream):  # warm-up on a side stream before capture, as CUDA graphs need
            for _ in range(3):
                module(*inputs)
        torch.cuda.current_stream().wait_stream(stream)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            output = module(*inputs)

    def replay() -> np.ndarray:
        load()
        graph.replay()
        out = output.float().cpu()
        sync()
        return out.numpy()

    return replay


def measure(device: str, layers: list[int], batches: list[int], repeats: int) -> list[dict]:
    """Median ms of every (graph, layers, batch, mode) cell; heads and tokenizer once (depth-free)."""
    from tqdm import tqdm

    from export.bench import interleaved_ms
    from export.modules import graph_modules
    from export.verify import random_inputs
    from model.configuration_pact import preset
    from model.modeling_pact import PactModel

    rng = np.random.default_rng(0)
    rows: list[dict] = []
    modes = modes_for(device)
    progress = tqdm(desc="cells", unit="cell")
    for n_layer in layers:
        torch.manual_seed(0)
        model = PactModel(preset("paper", n_layer=n_layer, dropout=0.0)).eval()
        modules = graph_modules(model)
        names = ["trunk"] if n_layer != layers[0] else list(modules)
        for name in names:
            for batch in batches:
                args = random_inputs(model.cfg, batch, rng)[name]
                fns = {mode: device_call(modules[name], args, device, mode) for mode in modes}
                row = {"graph": name, "layers": n_layer if name == "trunk" else None, "batch": batch}
                rows.append(row | {k: round(v, 4) for k, v in interleaved_ms(fns, repeats).items()})
                progress.update()
    progress.close()
    return rows


def summarize(rows: list[dict], modes: list[str], rate_hz: float) -> dict:
    """Per mode: one scan's compute at each depth, and one period of the target robots (see the docstring)."""
    from export.spec import HEAD_GRAPHS

    def ms(graph: str, batch: int, mode: str, layers: int | None = None) -> float | None:
        found = [r[mode] for r in rows if r["graph"] == graph and r["batch"] == batch and r["layers"] == layers]
        return found[0] if found else None

    period_ms = 1000.0 / rate_hz
    summary: dict = {"period_ms": round(period_ms, 3), "one_scan_target_ms": ONE_SCAN_TARGET_MS, "modes": {}}
    depths = sorted({r["layers"] for r in rows if r["graph"] == "trunk"})
    for mode in modes:
        entry: dict = {}
        for n_layer in depths:
            parts = [ms("tokenizer", 1, mode), ms("trunk", 1, mode, n_layer)]
            heads = [ms(h, 1, mode) for h in HEAD_GRAPHS]
            if None not in parts and None not in heads:
                entry[f"one_scan_ms_L{n_layer}"] = round(sum(parts) + max(heads), 3)
            robots = TARGET_ROBOTS.get(n_layer)
            batch_parts = [ms("tokenizer", robots, mode), ms("trunk", robots, mode, n_layer)]
            batch_parts += [ms(h, robots, mode) for h in HEAD_GRAPHS]
            if robots and None not in batch_parts:
                entry[f"period_ms_L{n_layer}_{robots}_robots"] = round(sum(batch_parts), 3)
        summary["modes"][mode] = entry
    return summary


def print_results(rows: list[dict], summary: dict, modes: list[str], device_name: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"served graphs on {device_name}: ms per call, host in -> host out (median)")
    for column in ("graph", "layers", "batch", *modes):
        table.add_column(column, justify="right")
    for r in rows:
        table.add_row(r["graph"], str(r["layers"] or "-"), str(r["batch"]), *(f"{r[m]:.3f}" for m in modes))
    console = Console(width=140)
    console.print(table)
    for mode, entry in summary["modes"].items():
        parts = ", ".join(f"{k} {v}" for k, v in entry.items())
        console.print(f"{mode}: {parts or '(run batch 1 and the target robot counts for a summary)'}")
    console.print(
        f"targets: one scan's compute under {summary['one_scan_target_ms']} ms leaves room for transport; "
        f"a period's compute must fit well inside {summary['period_ms']} ms"
    )


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu", help="cuda or cpu")
    p.add_argument("--layers", default="3,24", help="trunk depths of the paper preset (default 3,24)")
    p.add_argument("--batches", default="1,12,25", help="batch sizes (default 1,12,25: one robot and the targets)")
    p.add_argument("--repeats", type=int, default=50, help="timed calls per cell, after a warm-up (default 50)")
    p.add_argument("--rate", type=float, default=13.0, help="scan rate, Hz (default 13)")
    p.add_argument("--json", type=Path, help="write the rows and the summary here")
    args = p.parse_args(argv)
    if args.device not in ("cpu", "cuda"):
        p.error("--device must be cpu or cuda")
    if args.device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda: PyTorch sees no CUDA device here")
    args.layers = [int(x) for x in args.layers.split(",")]
    args.batches = [int(x) for x in args.batches.split(",")]
    if min(args.layers + args.batches) < 1 or args.repeats < 1 or args.rate <= 0:
        p.error("--layers, --batches and --repeats must be >= 1, --rate > 0")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    device_name = torch.cuda.get_device_name() if args.device == "cuda" else "cpu"
    if args.device == "cpu":
        torch.set_num_threads(1)  # the serving layout: one intra-op thread per graph
    modes = modes_for(args.device)
    rows = measure(args.device, args.layers, args.batches, args.repeats)
    summary = summarize(rows, modes, args.rate)
    print_results(rows, summary, modes, device_name)
    if args.json:
        from clients.report import write_json

        meta = {"device": device_name, "torch": torch.__version__, "repeats": args.repeats}
        write_json(args.json, {**meta, "rows": rows, "summary": summary})
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
