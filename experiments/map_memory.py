"""The local map with and without its memory of the robot's earlier scans, side by side.

    python experiments/map_memory.py --data DS [--checkpoint model/default] [--steps 30]
                                     [--splits train,val,test] [--png docs/images/map_memory.png]

The mapping head reads one embedding and the newest scan; with ``mapping_memory_scans`` the map
also adds the log-odds of the last scans, placed by the model's own odometry
(model/scan_memory.py). This scores both on a dataset's held-out trajectories (``pact eval``'s
``heldout_open_loop``: the same steps, the same labels), prints the map MSE on the known and the
observed cells of each with its paired 95 % interval, and draws a few steps: the labels (unknown
grey), the newest scan's cells, the map from one scan and the map with the memory.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from model.checkpoint import load_checkpoint
from model.evaluation import heldout_open_loop, per_trajectory
from model.stats import paired_bootstrap
from sim.labels import shown
from sim.localmap import FREE, HIT, UNOBSERVED

STEPS_SHOWN = 4
SHADE = {UNOBSERVED: 0.5, FREE: 0.0, HIT: 1.0}  # the newest scan's cells as the labels are drawn: unseen grey


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a dataset with local-map labels (pact sim record, pact data import)")
    p.add_argument("--checkpoint", default="model/default", help="a run whose config has mapping_memory_scans")
    p.add_argument("--steps", type=int, default=30, help="steps per trajectory (30: the sparse real logs' ~30 m)")
    p.add_argument("--splits", default="train,val,test", help="comma-separated splits to score")
    p.add_argument("--png", type=Path, default=Path("docs/images/map_memory.png"), help="the figure")
    args = p.parse_args(argv)
    model = load_checkpoint(args.checkpoint)[0]
    memory = model.cfg.mapping_memory_scans
    if not memory:
        p.error(f"{args.checkpoint} has no memory of earlier scans (mapping_memory_scans is 0)")
    runs = {}
    for label, scans in (("one scan", 0), (f"with {memory} earlier scans", memory)):
        model.cfg = dataclasses.replace(model.cfg, mapping_memory_scans=scans)
        runs[label] = heldout_open_loop(model, args.data, tuple(args.splits.split(",")), args.steps, None)[2]
    (one, one_results), (remembered, results) = runs.items()
    before, after = per_trajectory(one_results), per_trajectory(results)
    for key, cells in (("map_mse", "known cells"), ("map_mse_observed", "observed cells")):
        gain = paired_bootstrap(before[key], after[key])
        lookup = float(np.mean(after[f"{key}_scan_lookup"]))
        print(f"{cells}: {one} {np.mean(before[key]):.4f}, {remembered} {np.mean(after[key]):.4f} "
              f"({gain.diff:+.4f} [{gain.low:+.4f}, {gain.high:+.4f}], {gain.verdict('lower')}); "
              f"scan lookup {lookup:.4f}, mean map {np.mean(after[f'{key}_mean_map']):.4f}")  # fmt: skip
    draw(one_results, results, (one, remembered), args.png)
    print(f"wrote {args.png}")
    return 0


def draw(one: list, remembered: list, labels: tuple[str, str], png: Path) -> None:
    """Columns: STEPS_SHOWN steps of different trajectories; rows: labels, the newest scan's
    cells, the two maps (robot at the centre, forward up)."""
    picks = [(i, len(r.map_true) - 1) for i, r in enumerate(remembered) if len(r.map_true)]
    picks = picks[:: max(1, len(picks) // STEPS_SHOWN)][:STEPS_SHOWN]
    rows = ("labels", "newest scan", *labels)
    fig, axes = plt.subplots(len(rows), len(picks), figsize=(2.3 * len(picks), 2.4 * len(rows)), squeeze=False)
    for col, (i, t) in enumerate(picks):
        cells = np.vectorize(SHADE.get)(remembered[i].map_cells[t])
        images = (shown(remembered[i].map_true[t]), cells,
                  one[i].map_probs[t], remembered[i].map_probs[t])  # fmt: skip
        for row, (image, title) in enumerate(zip(images, rows, strict=True)):
            ax = axes[row][col]
            ax.imshow(np.asarray(image, np.float32)[::-1, ::-1], cmap="gray_r", vmin=0, vmax=1)
            ax.set_title(f"{remembered[i].name}: {title}" if row == 0 else title, fontsize=7)
            ax.axis("off")
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    raise SystemExit(main())
