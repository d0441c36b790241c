"""Same rgb policy, same PointNav episodes, two ways: in-process (PyTorch, what
``model.evaluation_rgb`` measures) and closed loop through the served stack (the checkpoint
exported to a bundle, backbone + heads + monitor as processes, ``clients.habitat.HabitatAgent``
over Zenoh on loopback). The issue's "reaches goals closed loop through the server".

    python experiments/habitat_closed_loop.py --checkpoint runs/rgb_default \
        --data data/rgb_office_dart_400 --episodes 20 --out reports/habitat

Episode i is ``HabitatSim(dataset map, seed=SEED + i)`` reset within the dataset's recorded
goal distances, as ``evaluation_rgb.closed_loop_pointnav`` deploys it, so both runs start from
the same pose towards the same goal. With the argmax policy both are deterministic, so any
difference comes from the serving path (ONNX Runtime vs PyTorch numerics, the server's window).
Writes ``compare.json`` (summary and per-episode rows) and the agent's report folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

SEED = 10_000  # evaluation_rgb's first deployment seed
KEYS = ("success", "steps", "spl", "path_length", "distance_to_goal")


def in_process(model, occ, fov: float, distances: tuple[float, float], episodes: int, seed: int) -> list[dict]:
    """evaluation_rgb's rolling argmax policy on episodes seed..seed+episodes-1."""
    from tqdm import tqdm

    from model.evaluation_rgb import RGB_MAX_STEPS, RollingDiscretePolicy, navigate
    from sim.habitat.simulator import HabitatSim

    policy = RollingDiscretePolicy(model)
    runs = []
    for i in tqdm(range(episodes), desc="in-process", unit="episode"):
        sim = HabitatSim(occ, image_size=model.cfg.image_size, fov_deg=fov, seed=seed + i)
        sim.reset(min_distance=distances[0], max_distance=distances[1])
        runs.append(navigate(sim, policy, RGB_MAX_STEPS))
    return runs


def served(bundle: Path, size: int, data: Path, fov: float, distances, episodes: int, seed: int, out: Path):
    """The same episodes through the serving stack; returns the agent's HabitatReport."""
    from tqdm import tqdm

    from clients.habitat import HabitatAgent
    from clients.stack import peer_options, serving
    from model.evaluation_rgb import RGB_MAX_STEPS

    with serving(bundle, out / "logs", image_size=size) as (_, port):
        agent = HabitatAgent(
            str(data / "map.yaml"),
            options=peer_options(port),
            seed=seed,
            fov_deg=fov,
            min_distance=distances[0],
            max_distance=distances[1],
            max_steps=RGB_MAX_STEPS,
        )
        with agent, tqdm(desc="served frames", unit="frame") as bar:
            return agent.run(episodes, on_step=lambda *_: bar.update()), agent.sim.map


def compare(inproc: list[dict], report) -> dict:
    rows = [
        {
            "seed": r["seed"],
            "in_process": {k: round(float(a[k]), 3) for k in KEYS},
            "served": {k: round(float(r[k]), 3) for k in KEYS},
            "served_end": r["end"],
        }
        for a, r in zip(inproc, report.results, strict=True)
    ]
    n = max(len(rows), 1)
    metrics = report.metrics()
    return {
        "episodes": len(rows),
        "in_process": {
            "success_rate": round(sum(r["success"] for r in inproc) / n, 4),
            "spl": round(sum(r["spl"] for r in inproc) / n, 4),
            "mean_steps": round(sum(r["steps"] for r in inproc) / n, 2),
        },
        "served": {k: metrics[k] for k in ("success_rate", "spl", "mean_steps", "no_reply", "e2e_ms")},
        "same_outcome": sum(r["in_process"]["success"] == r["served"]["success"] for r in rows),
        "same_path": sum(r["in_process"] == r["served"] for r in rows),
        "rows": rows,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python experiments/habitat_closed_loop.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="rgb/discrete run directory (pact train)")
    p.add_argument("--data", type=Path, required=True, help="the rgb dataset it was trained on (map, distances)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=SEED, help=f"first episode's seed (default {SEED}, as evaluation_rgb)")
    p.add_argument("--out", type=Path, required=True, help="folder for compare.json, the bundle and the report")
    args = p.parse_args(argv)

    import torch

    from clients.habitat_report import write_habitat_report
    from clients.report import write_json
    from export.exporter import export_bundle
    from model.checkpoint import load_checkpoint
    from model.data import open_sim_dataset
    from server.supervisor import handle_termination
    from sim.simulator import load_map

    handle_termination()
    torch.set_num_threads(1)  # the serving processes get the other core
    meta = open_sim_dataset(args.data).meta
    fov = float(meta["sensor"].get("fov_deg", 90.0))
    distances = (meta["record"]["min_goal_distance"], meta["record"]["max_goal_distance"])
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    t0 = time.perf_counter()
    inproc = in_process(model, load_map(str(args.data / "map.yaml"), 0), fov, distances, args.episodes, args.seed)
    t_in = time.perf_counter() - t0
    bundle = export_bundle(model, args.out / "bundle")  # verified against PyTorch before it is written
    t0 = time.perf_counter()
    report, occ = served(bundle, model.cfg.image_size, args.data, fov, distances, args.episodes, args.seed, args.out)
    t_served = time.perf_counter() - t0
    result = compare(inproc, report)
    result.update(checkpoint=str(args.checkpoint), data=str(args.data), seconds={"in_process": round(t_in, 1),
                  "served": round(t_served, 1)})  # fmt: skip
    write_habitat_report(args.out / "served", report, occ, {"checkpoint": str(args.checkpoint)})
    write_json(args.out / "compare.json", result)
    print(json.dumps({k: v for k, v in result.items() if k != "rows"}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
