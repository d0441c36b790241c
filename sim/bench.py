"""`pact sim bench`: full simulator steps per second on one core, with a per-part breakdown.

A full step is what recording does per scan: raycast 720 beams, ground-truth local map, the
expert's 27-candidate plan, and the car's dynamics with collision checks. Episode set-up
(random start/goal and the goal's cost-to-go) is timed apart, since it happens once per episode.
"Per core" is steps per CPU-second of the one benchmark thread, so other load on the machine
(which stretches wall time) does not count against it; wall-clock figures are printed too.
"""

from __future__ import annotations

import os
import time

import numpy as np


def run_bench(map_source: str = "procedural", steps: int = 3000, seed: int = 0) -> dict:
    from sim.record import RecordConfig
    from sim.simulator import Simulator, load_map

    occ = load_map(map_source, seed)
    sim = Simulator(occ, seed=seed)
    parts = {"raycast": 0.0, "local_map": 0.0, "expert": 0.0, "dynamics": 0.0}
    resets, reset_time = 0, 0.0

    def new_episode() -> None:
        nonlocal resets, reset_time
        t = time.perf_counter()
        sim.reset(min_distance=RecordConfig().min_goal_distance)
        reset_time += time.perf_counter() - t
        resets += 1

    new_episode()
    for _ in range(50):  # warm-up: compile (or load cached) kernels
        sim.scan(), sim.local_map(), sim.step(sim.expert_action())
    new_episode()
    resets, reset_time = 0, 0.0
    clock = time.perf_counter
    cpu = time.thread_time
    done, step_cpu = 0, 0.0
    wall0 = clock()
    while done < steps:
        c0 = cpu()
        t0 = clock()
        sim.scan()
        t1 = clock()
        sim.local_map()
        t2 = clock()
        steering = sim.expert_action()
        t3 = clock()
        result = sim.step(steering)
        t4 = clock()
        step_cpu += cpu() - c0
        parts["raycast"] += t1 - t0
        parts["local_map"] += t2 - t1
        parts["expert"] += t3 - t2
        parts["dynamics"] += t4 - t3
        done += 1
        if result.crashed or result.reached_goal:
            new_episode()
    step_time = sum(parts.values())
    return {
        "steps_per_s_per_core": round(done / step_cpu, 1),
        "steps": done,
        "cpu_us_per_step": round(1e6 * step_cpu / done, 1),
        "wall_us_per_step": round(1e6 * step_time / done, 1),
        **{f"{k}_us": round(1e6 * v / done, 1) for k, v in parts.items()},
        "episodes_started": resets,
        "reset_ms": round(1e3 * reset_time / max(resets, 1), 1),
        "steps_per_s_incl_resets": round(done / (clock() - wall0), 1),
        "map": occ.name,
        "map_cells": int(np.prod(occ.shape)),
        "load_avg_1m": round(os.getloadavg()[0], 2),
    }
