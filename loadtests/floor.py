"""The compute floor: what N robots cost in the served graphs alone, on this machine.

Before any service starts, the load test times the graphs the server runs for N robots, in this
process, one intra-op thread each (the serving layout), with nothing else of the test running
and perfect batching granted:

- ``tokenize``: N scans through the tokenizer, the better of N calls of one scan and one call of N;
- ``trunk``: one trunk call over N windows (a streaming trunk: one new step each after a full
  cache, what a served step runs);
- ``heads``: each head the served stack runs once over N embeddings (policy and odometry, and
  mapping when the robots take maps: a head computes a map only for a subscriber).

Their sum is the core-milliseconds one rate period of N robots needs; over the period it is the
cores the model alone keeps busy (``cores_busy``), before Zenoh, the heads' and the monitor's
processes, or the robots themselves take any CPU. ``one_robot_ms`` is one scan's compute path:
tokenizer, trunk and the slowest head at batch 1. When ``cores_busy`` nears the machine's cores,
or ``one_robot_ms`` passes a latency target, no serving design meets that target here: the
numbers are the hardware's, and the load test prints them beside what it measured.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np


def cpu_ms_after(call: Callable[[], object], wait: Callable[[], None], repeats: int) -> float:
    """Median thread CPU milliseconds of ``call`` when each call follows ``wait``."""
    samples = []
    for _ in range(repeats):
        wait()
        start = time.thread_time()
        call()
        samples.append(time.thread_time() - start)
    return float(np.median(samples) * 1e3)


def computed_heads(outputs: tuple[str, ...]) -> tuple[str, ...]:
    """The head graphs the served stack runs for robots that take ``outputs`` (action, pose,
    map): a head computes a map only for a subscriber, but always an action and the odometry
    (``server.heads.ALWAYS_COMPUTED``)."""
    from server import protocol as p
    from server.heads import ALWAYS_COMPUTED

    return tuple(h for h in p.HEAD_KINDS if h in ALWAYS_COMPUTED or p.HEAD_OUTPUT_TOPICS[h] in outputs)


def compute_floor(
    bundle_path: Path, variant: str, robots: int, rate_hz: float, heads: tuple[str, ...], repeats: int = 15
) -> dict:
    """Median milliseconds of each graph for ``robots`` robots (see the module docstring), with
    the head graphs ``heads`` (what the served stack computes, :func:`computed_heads`)."""
    from export.bench import interleaved_ms
    from export.bundle import load_bundle
    from export.verify import random_inputs

    bundle = load_bundle(bundle_path, intra_op_threads=1, cache=False, variant=variant)
    rng = np.random.default_rng(0)
    one, many = random_inputs(bundle.config, 1, rng), random_inputs(bundle.config, robots, rng)
    one["trunk"], many["trunk"] = served_trunk_inputs(one["trunk"]), served_trunk_inputs(many["trunk"])
    graphs = bundle.graphs

    def tokenize_singly() -> None:
        for _ in range(robots):
            graphs["tokenizer"](*one["tokenizer"])

    calls = {
        "tokenize_singly": tokenize_singly,
        "tokenize_batched": partial(graphs["tokenizer"], *many["tokenizer"]),
        "tokenize_1": partial(graphs["tokenizer"], *one["tokenizer"]),
        "trunk": partial(graphs["trunk"], *many["trunk"]),
        "trunk_1": partial(graphs["trunk"], *one["trunk"]),
    }
    for head in heads:
        calls[head] = partial(graphs[head], *many[head])
        calls[f"{head}_1"] = partial(graphs[head], *one[head])
    ms = interleaved_ms(calls, repeats)

    tokenize = min(ms["tokenize_singly"], ms["tokenize_batched"])
    heads_ms = {head: round(ms[head], 3) for head in heads}
    core_ms = tokenize + ms["trunk"] + sum(heads_ms.values())
    period_ms = 1000.0 / rate_hz
    return {
        "robots": robots,
        "threads": 1,
        "tokenize_ms": round(tokenize, 3),
        "tokenize_batched": ms["tokenize_batched"] < ms["tokenize_singly"],
        "trunk_ms": round(ms["trunk"], 3),
        "heads_ms": heads_ms,
        "core_ms_per_period": round(core_ms, 3),
        "period_ms": round(period_ms, 3),
        "cores_busy": round(core_ms / period_ms, 3),
        "one_robot_ms": round(ms["tokenize_1"] + ms["trunk_1"] + max(ms[f"{h}_1"] for h in heads), 3),
    }


def served_trunk_inputs(inputs: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """The trunk's inputs as a served step has them: a window trunk's unchanged, a streaming
    trunk's (5 inputs: tokens, actions, cache) cut to one new step per robot."""
    if len(inputs) == 2:
        return inputs
    tokens, actions, *cache = inputs
    return (tokens[:, :1], actions[:, :1], *cache)


def compare_trunks(window_bundle: Path, streaming_bundle: Path, robots: int, repeats: int = 15) -> dict:
    """The trunk's compute per robot-step of a window and a streaming trunk of the same model
    shape, timed in alternating rounds (this machine is shared, so only a side-by-side ratio
    means anything), with each trunk's share of its whole floor per step (tokenizer and heads
    taken from the streaming floor: they do not depend on the trunk) and the streaming trunk's
    per-robot cache memory."""
    from export.bench import interleaved_ms
    from export.bundle import load_bundle
    from export.spec import cache_floats
    from export.verify import random_inputs

    rng = np.random.default_rng(0)
    calls, cfg = {}, None
    for kind, path in (("window", window_bundle), ("streaming", streaming_bundle)):
        bundle = load_bundle(path, graphs=["trunk"], intra_op_threads=1, cache=False)
        cfg = bundle.config if kind == "streaming" else cfg
        calls[kind] = partial(bundle.trunk, *served_trunk_inputs(random_inputs(bundle.config, robots, rng)["trunk"]))
    ms = interleaved_ms(calls, repeats)
    per_step = {kind: round(v / robots, 3) for kind, v in ms.items()}
    return {
        "robots": robots,
        "layers": cfg.n_layer,
        "trunk_ms_per_robot_step": per_step,
        "ratio": round(per_step["window"] / per_step["streaming"], 2),
        "cache_bytes_per_robot": 4 * cache_floats(cfg),
    }


def describe_trunks(trunks: dict, floor: dict) -> str:
    """One line: both trunks' compute per robot-step, their shares of the floor, the ratio, the cache."""
    rest = (floor["core_ms_per_period"] - floor["trunk_ms"]) / floor["robots"]
    ms = trunks["trunk_ms_per_robot_step"]
    share = {kind: 100 * v / (v + rest) for kind, v in ms.items()}
    return (
        f"trunk per robot-step at {trunks['layers']} layers, {trunks['robots']} robot(s) per call: window "
        f"{ms['window']} ms ({share['window']:.0f} % of the floor), streaming {ms['streaming']} ms "
        f"({share['streaming']:.0f} %): {trunks['ratio']}x smaller; cache "
        f"{trunks['cache_bytes_per_robot'] / 2**20:.2f} MiB per robot"
    )


def served_per_step(floor: dict, cpu_cores: dict[str, float], robots: int, rate_hz: float) -> dict:
    """CPU per robot-step of the served stack (every server process, not the load generator)
    beside the compute floor's, and their ratio: what moving the bytes costs over the model."""
    served = sum(c for name, c in cpu_cores.items() if name != "loadgen") * 1000.0 / (robots * rate_hz)
    floor_ms = floor["core_ms_per_period"] / floor["robots"]
    return {"served_ms": round(served, 3), "floor_ms": round(floor_ms, 3), "ratio": round(served / floor_ms, 2)}


def describe(floor: dict, cpus: int) -> str:
    """Two lines for the load test's output."""
    heads = sum(floor["heads_ms"].values())
    return (
        f"compute floor, {floor['robots']} robot(s), 1 thread, nothing else running: tokenizer "
        f"{floor['tokenize_ms']} + trunk {floor['trunk_ms']} + heads {heads:.3f} = "
        f"{floor['core_ms_per_period']} core-ms per {floor['period_ms']} ms period "
        f"({floor['cores_busy']} of {cpus} cores)\n"
        f"  one scan's compute (tokenizer + trunk + slowest head, batch 1): {floor['one_robot_ms']} ms"
    )
