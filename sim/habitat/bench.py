"""`pact sim habitat bench`: frames per second of the renderer and full agent steps per second.

Frames are timed in CPU seconds of the one benchmark thread (so other load on the machine does
not count against them), at each requested size, while the agent walks expert episodes; a full
step is what recording does: render + local map + expert + the action.
"""

from __future__ import annotations

import os
import time


def run_bench(
    map_source: str = "procedural", sizes: tuple[int, ...] = (224, 64), frames: int = 500, seed: int = 0
) -> dict:
    from sim.habitat.simulator import HabitatSim
    from sim.simulator import load_map

    occ = load_map(map_source, seed)
    result: dict = {"map": occ.name, "frames": frames}
    cpu = time.thread_time
    for size in sizes:
        sim = HabitatSim(occ, image_size=size, seed=seed)
        sim.reset()
        sim.image()  # compile (or load the cached kernel)
        render = step = 0.0
        for _ in range(frames):
            c0 = cpu()
            sim.image()
            c1 = cpu()
            sim.local_map()
            if sim.step(sim.expert_action()).done:
                sim.reset()
            c2 = cpu()
            render, step = render + c1 - c0, step + c2 - c0
        result[f"fps_{size}x{size}_per_core"] = round(frames / render, 1)
        result[f"steps_per_s_{size}x{size}_per_core"] = round(frames / step, 1)
    result["load_avg_1m"] = round(os.getloadavg()[0], 2)
    return result
