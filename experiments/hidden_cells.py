"""Should the served local map say "unknown" (an OccupancyGrid's -1) where the scan cannot see?

    python experiments/hidden_cells.py [--checkpoint model/default] [--data data/office_200]
                                       [--episodes 10] [--split test]

The polar mapping head (model/modeling_pact.py, PolarMappingHead) draws each cell from three
zones along its direction: free in front of the first return, the return itself, and more than
two cells behind it, where only its learned prior speaks (weight ``w_back``). Serving the cells
with ``w_back`` > 0.5 as -1 would mark what the newest scan hides. This measures, on a dataset's
test episodes (or a held-out real log's, ``--split all``; every 4th full-window step, as ``pact
eval`` scores maps), how many of the cells the labels call knowable (``sim.labels.known``) would
hide, and the map's MSE on the knowable cells when they are served as the model predicts, as 0.5
(what a robot's mapper takes -1 to mean), and as the mean map; beside the labels' own unknown
cells (inside walls, off the map) and the geometric view (``sim.localmap.scan_cells``: cells the
scan does not observe).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import load_checkpoint
from model.data import load_episodes
from model.evaluation import rolling_outputs, tokenize_all
from sim.labels import LABEL_OCCUPIED, known
from sim.localmap import UNOBSERVED, scan_cells

ROOT = Path(__file__).resolve().parent.parent
MAP_EVERY = 4  # as model.evaluation.evaluate_episode
MAX_STEPS = 200


@torch.no_grad()
def head_views(checkpoint: Path, data: Path, episodes: int, split: str | None) -> dict[str, np.ndarray]:
    """Per scored step: the map's probabilities, ``w_back``, the labels and the scan's cell kinds."""
    model, _ = load_checkpoint(checkpoint)
    model.eval()
    head = model.heads["mapping"]
    if not hasattr(head, "free_range") or not head.reads_scan:
        raise SystemExit(f"{checkpoint}: a polar mapping head that reads the scan is needed")
    views: dict[str, list] = {"probs": [], "w_back": [], "labels": [], "cells": []}
    for ep in load_episodes(data, split, limit=episodes, scan=model.cfg.scan):
        n = min(len(ep), MAX_STEPS)
        out = rolling_outputs(model, tokenize_all(model, ep.ranges[:n]), torch.from_numpy(ep.action[:n]))
        rows = np.arange(model.cfg.context_steps - 1, n, MAP_EVERY)
        state, scans = out.state[rows], torch.from_numpy(ep.ranges[rows])
        r, s = head.free_range(state, scans)
        r_cell, s_cell = (torch.cat([r, s]) @ head.interpolation).view(2, -1, head.size, head.size)
        views["w_back"].append(torch.sigmoid((head.near - head.back - r_cell) / s_cell).numpy())
        views["probs"].append(torch.sigmoid(head(state, scans)).numpy())
        views["labels"].append(ep.local_map[rows])
        views["cells"].append(np.stack([scan_cells(ep.ranges[t], model.cfg.scan) for t in rows]))
    return {k: np.concatenate(v) for k, v in views.items()}


def report(v: dict[str, np.ndarray]) -> None:
    knowable = known(v["labels"])
    truth = (v["labels"] == LABEL_OCCUPIED).astype(np.float64)
    mean_map = np.broadcast_to((truth * knowable).sum(0) / np.maximum(knowable.sum(0), 1), truth.shape)
    hidden = v["w_back"] > 0.5

    def mse(pred: np.ndarray, where: np.ndarray) -> float:
        return float(((pred - truth) ** 2)[where].mean())

    behind = knowable & hidden
    print(f"{len(truth)} maps; knowable cells {knowable.mean():.1%} of all")
    print(f"hidden (w_back > 0.5): {hidden[knowable].mean():.1%} of the knowable cells, "
          f"{hidden[~knowable].mean():.1%} of the labels' unknown ones")  # fmt: skip
    print(f"agreement of hidden with the scan's unobserved cells: {(hidden == (v['cells'] == UNOBSERVED)).mean():.1%}")
    print("MSE on the knowable cells:")
    print(f"  served as predicted          {mse(v['probs'], knowable):.4f}")
    print(f"  hidden ones as 0.5 (-1)      {mse(np.where(hidden, 0.5, v['probs']), knowable):.4f}")
    print(f"  the mean map                 {mse(mean_map, knowable):.4f}")
    print(f"on the knowable hidden cells ({truth[behind].mean():.1%} occupied): "
          f"model {mse(v['probs'], behind):.4f}, 0.5 {mse(np.full_like(truth, 0.5), behind):.4f}, "
          f"mean map {mse(mean_map, behind):.4f}")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, default=ROOT / "model" / "default")
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "office_200")
    parser.add_argument("--episodes", type=int, default=10, help="episodes to score, the split's first")
    parser.add_argument("--split", default="test", help="test, val, train, or all (a held-out building's log)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    report(head_views(args.checkpoint, args.data, args.episodes, None if args.split == "all" else args.split))


if __name__ == "__main__":
    main()
