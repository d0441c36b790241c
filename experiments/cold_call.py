"""How much more one graph call costs after an idle gap than back to back (the cold-call effect).

The served stack runs each graph once per scan, 77 ms apart for one robot, while the compute
floor times the graphs back to back. This benchmark times the tokenizer and the trunk at batch
1 in this process's thread CPU time (one intra-op thread, the serving layout) after different
gaps. A gap is a sleep, or a busy-wait that keeps the core awake, so it shows whether the cost
comes from the core idling or from time passing.

    python experiments/cold_call.py --checkpoint model/default
"""

from __future__ import annotations

import argparse
import json
import time
from functools import partial
from pathlib import Path

import numpy as np

GAPS_MS = (0.0, 2.0, 10.0, 50.0)


def busy_wait(seconds: float) -> None:
    """Spin for ``seconds``, the core kept awake."""
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        pass


def measure(bundle_path: Path, repeats: int) -> dict:
    """{graph: {gap name: median CPU ms}} for the tokenizer and the trunk at batch 1."""
    from export.bundle import load_bundle
    from export.verify import random_inputs
    from loadtests.floor import cpu_ms_after, served_trunk_inputs

    bundle = load_bundle(bundle_path, graphs=["tokenizer", "trunk"], intra_op_threads=1, cache=False)
    inputs = random_inputs(bundle.config, 1, np.random.default_rng(0))
    inputs["trunk"] = served_trunk_inputs(inputs["trunk"])
    waits = {f"sleep {g:g} ms": partial(time.sleep, g / 1e3) for g in GAPS_MS}
    waits["busy-wait 10 ms"] = partial(busy_wait, 0.010)
    out = {}
    for graph in ("tokenizer", "trunk"):
        call = partial(bundle.graphs[graph], *inputs[graph])
        for _ in range(50):  # warm the session
            call()
        out[graph] = {name: round(cpu_ms_after(call, wait, repeats), 3) for name, wait in waits.items()}
    return out


def main() -> None:
    from loadtests.bundles import prepare_model

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=Path("model/default"), help="run directory to export")
    ap.add_argument("--bundle", type=Path, default=None, help="an exported bundle instead of --checkpoint")
    ap.add_argument("--repeats", type=int, default=200, help="calls per gap (median reported)")
    ap.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = ap.parse_args()
    bundle, _ = prepare_model(0, 0, args.bundle, args.checkpoint)
    result = {"bundle": str(bundle), "repeats": args.repeats, "cpu_ms": measure(bundle, args.repeats)}
    for graph, row in result["cpu_ms"].items():
        print(f"{graph:9s} " + "  ".join(f"{name}: {ms:.3f}" for name, ms in row.items()))
    if args.json:
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
