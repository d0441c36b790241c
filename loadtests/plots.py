"""The sweep's picture: latency vs layers (one robot) and capacity vs layers."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def plot_sweep(rows: list[dict], budget_ms: float, paper_ms: dict[int, float], targets: dict[int, int], png: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layers = [r["layers"] for r in rows]
    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.2))

    for key, style in (("p50", "o-"), ("p99", "s-")):
        left.plot(layers, [r["one_robot"]["e2e_ms"][key] for r in rows], style, label=f"served (ONNX Runtime), {key}")
    if all("baseline" in r for r in rows):
        for key, style in (("p50", "o--"), ("p99", "s--")):
            values = [r["baseline"]["e2e_ms"][key] for r in rows]
            left.plot(layers, values, style, color="tab:red", alpha=0.6 if key == "p50" else 1.0,
                      label=f"paper-style PyTorch eager, {key}")  # fmt: skip
    left.axhline(budget_ms, color="k", lw=1, ls=":", label=f"13 Hz budget {budget_ms:.1f} ms")
    left.plot(list(paper_ms), list(paper_ms.values()), "*", ms=14, color="tab:green",
              label="paper, RTX 3090 (inference only)")  # fmt: skip
    left.set(xlabel="transformer layers", ylabel="scan published -> action received (ms)", xticks=layers)
    left.set_yscale("log")
    left.set_title("End-to-end latency, one robot")
    left.legend(fontsize=8)

    right.plot(layers, [r["capacity"] for r in rows], "o-", label="measured capacity (p99 <= budget, no misses)")
    right.plot(layers, [r["flop_bound_robots"] for r in rows], "k--", lw=1, label="FLOP-bound limit (GEMM peak)")
    right.plot(list(targets), list(targets.values()), "v", ms=10, color="tab:orange", label="target")
    for r in rows:
        right.annotate(str(r["capacity"]), (r["layers"], r["capacity"]), textcoords="offset points", xytext=(0, 6))
    right.set(xlabel="transformer layers", ylabel="robots at 13 Hz", xticks=layers, ylim=(0, None))
    right.set_title("Capacity of one backbone")
    right.legend(fontsize=8)

    loads = [x for r in rows for t in (r["one_robot"], *r.get("trials", [])) for x in t.get("load_average_1m", [])]
    if loads:  # say how busy the machine was: these numbers are only as quiet as it was
        fig.suptitle(f"1-minute load average during the runs: {min(loads):.1f}-{max(loads):.1f}", fontsize=9)
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=png.parent, prefix=f".{png.stem}.", suffix=".png")
    os.close(fd)
    try:
        fig.savefig(tmp, dpi=120)
        os.replace(tmp, png)
    finally:
        plt.close(fig)
        Path(tmp).unlink(missing_ok=True)
