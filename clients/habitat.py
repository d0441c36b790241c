"""A closed-loop Habitat-style agent driven only by the discrete actions it receives over Zenoh.

Each step the agent renders its first-person RGB view in ``sim.habitat.HabitatSim`` at the
served model's image size, compresses it (JPEG or PNG), publishes it on ``pact/<robot>/image``
with the index of the action it applied after the previous frame, and waits for that frame's
action. It applies the action's ``index`` (the policy head's argmax) and renders the next frame.
Habitat is step-based, not a real-time loop: the agent waits for each reply (up to
``reply_timeout_s``); an action that never comes ends the episode as ``no_reply``, counted.

Episode i runs in a fresh ``HabitatSim(map, seed=seed + i)`` reset to a random start and reachable
goal ``min_distance``..``max_distance`` m apart, the start/goal pairs ``model.evaluation_rgb``
deploys the policy on in-process (same map, seed and distances: same episodes), and ends when
the policy calls stop or after ``max_steps`` (500, Habitat PointNav's limit). Its first frame
carries the reset (a new window on the server; odometry restarts at the true start pose, so
integrated odometry and ground truth share the map frame). Reported: success rate and SPL (the
simulator's PointNav metrics), steps, collisions, end-to-end latency (frame published -> action
received, one clock), odometry ATE and local-map MSE (as the MuSHR robot reports them).
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from clients.client import MODEL_QUERY_TIMEOUT_S, PactClient
from clients.robot import Episode, attach_replies, map_mse, odometry_ate
from clients.stats import summarize_ms
from server import protocol
from server.transport import ZenohOptions

MAX_STEPS = 500  # Habitat PointNav's episode step limit
REPLY_TIMEOUT_S = 2.0


class AgentError(RuntimeError):
    """The served model cannot drive this agent (not rgb/discrete), or the server never answered."""


def served_image_size(client: PactClient, timeout_s: float = MODEL_QUERY_TIMEOUT_S) -> int:
    """The image side of the rgb/discrete model the running backbone serves (its manifest);
    AgentError when no backbone answers or its model does not take RGB frames and discrete actions."""
    config = client.served_config(timeout_s)
    if config is None:
        raise AgentError(f"no backbone answered on {protocol.BACKBONE_MODEL_KEY} within {timeout_s:.0f} s")
    if config.get("observation") != "rgb" or config.get("action") != "discrete":
        raise AgentError(
            f"the backbone serves a {config.get('observation')}/{config.get('action')} model; "
            "this agent needs rgb observations and discrete actions"
        )
    return int(config["image_size"])


@dataclass
class HabitatReport:
    """What the agent did over its episodes (``episodes`` hold ground truth and replies by seq)."""

    results: list[dict[str, Any]]  # per episode: EpisodeMetrics + how it ended
    e2e_ms: dict
    no_reply: int
    steps: int
    seconds: float
    ate_m: float | None
    map_mse: float | None
    episodes: list[Episode] = field(default_factory=list)

    def metrics(self) -> dict[str, Any]:
        """The JSON-ready numbers (no trajectories)."""
        n = max(len(self.results), 1)
        return {
            "episodes": len(self.results),
            "success_rate": round(sum(r["success"] for r in self.results) / n, 4),
            "spl": round(sum(r["spl"] for r in self.results) / n, 4),
            "mean_steps": round(sum(r["steps"] for r in self.results) / n, 2),
            "collisions": sum(r["collisions"] for r in self.results),
            "ends": dict(Counter(r["end"] for r in self.results)),
            "no_reply": self.no_reply,
            "steps": self.steps,
            "seconds": round(self.seconds, 2),
            "e2e_ms": self.e2e_ms,
            "odometry_ate_m": None if self.ate_m is None else round(self.ate_m, 4),
            "map_mse": None if self.map_mse is None else round(self.map_mse, 5),
            "per_episode": self.results,
        }


class HabitatAgent:
    """HabitatSim plus a PactClient; :meth:`run` drives episodes closed loop through the server."""

    def __init__(
        self,
        map_source: str = "procedural",
        *,
        robot_id: str = "habitat-agent",
        options: ZenohOptions | None = None,
        image_size: int | None = None,
        fov_deg: float = 90.0,
        seed: int = 0,
        map_seed: int = 0,
        encoding: str = "png",
        quality: int = 90,
        max_steps: int = MAX_STEPS,
        min_distance: float = 3.0,
        max_distance: float = 10.0,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        keep_maps_every: int = 1,
    ):
        """``image_size`` None: ask the running backbone for its model's size. ``seed``: of the first
        episode (episode i uses seed + i); ``map_seed``: of a procedural map."""
        from sim.habitat.simulator import HabitatSim
        from sim.simulator import load_map

        if encoding not in protocol.IMAGE_ENCODINGS:
            raise ValueError(f"encoding must be one of {', '.join(protocol.IMAGE_ENCODINGS)}, got {encoding!r}")
        if max_steps < 1 or reply_timeout_s <= 0 or keep_maps_every < 1:
            raise ValueError("max_steps and keep_maps_every must be >= 1 and reply_timeout_s > 0")
        self.client = PactClient(robot_id, options, keep=1 << 16)
        try:
            size = image_size or served_image_size(self.client)
            self.sim_args = {"occ": load_map(map_source, map_seed), "image_size": size, "fov_deg": fov_deg}
            self.sim = HabitatSim(**self.sim_args, seed=seed)
        except BaseException:
            self.client.close()
            raise
        self.seed, self.encoding, self.quality = seed, encoding, quality
        self.max_steps, self.reply_timeout_s = max_steps, reply_timeout_s
        self.distances = (min_distance, max_distance)
        self.keep_maps_every = keep_maps_every

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> HabitatAgent:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, episodes: int, on_step: Callable[[int, float, bool], None] | None = None) -> HabitatReport:
        """Drive ``episodes`` episodes; ``on_step(seq, e2e_ms_or_nan, no_reply)`` after each frame."""
        from sim.habitat.simulator import HabitatSim

        latencies: list[float] = []
        results: list[dict[str, Any]] = []
        kept: list[Episode] = []
        seq = no_reply = 0
        t_start = time.perf_counter()
        for i in range(episodes):
            self.sim = HabitatSim(**self.sim_args, seed=self.seed + i)
            start = self.sim.reset(min_distance=self.distances[0], max_distance=self.distances[1])
            self.client.reset(tuple(float(v) for v in start), forget=False)  # carried by the next frame
            episode = Episode(start_seq=seq, goal=(float(self.sim.goal[0]), float(self.sim.goal[1])))
            applied: int | None = None
            end = "max_steps"
            for _ in range(self.max_steps):
                episode.truth[seq] = self.sim.pose.copy()
                if seq % self.keep_maps_every == 0:
                    episode.maps[seq] = self.sim.local_map()
                image = protocol.image_message(seq, self.sim.image(), applied, self.encoding, self.quality)
                sent = self.client.publish_image(image)
                reply = self.client.wait("action", seq, self.reply_timeout_s)
                if on_step is not None:
                    on_step(seq, (reply.received_ns - sent) / 1e6 if reply else float("nan"), reply is None)
                seq += 1
                if reply is None:
                    no_reply += 1
                    end = "no_reply"
                    break
                latencies.append((reply.received_ns - sent) / 1e6)
                applied = reply.message.index
                if applied is None:
                    raise AgentError("the policy head's action has no discrete index: not a discrete-action bundle")
                if self.sim.step(applied).done:
                    end = "stopped"
                    break
            metrics = self.sim.metrics().as_dict()
            episode.end = "goal" if metrics["success"] else end
            where = {"start": [round(float(v), 3) for v in start], "goal": [round(v, 3) for v in episode.goal]}
            results.append({**metrics, "end": episode.end, "seed": self.seed + i, **where})
            kept.append(episode)
        seconds = time.perf_counter() - t_start
        time.sleep(0.2)  # the last pose and map replies are still in flight
        attach_replies(self.client, kept)
        return HabitatReport(
            results=results,
            e2e_ms=summarize_ms(latencies),
            no_reply=no_reply,
            steps=seq,
            seconds=seconds,
            ate_m=odometry_ate(kept),
            map_mse=map_mse(kept),
            episodes=kept,
        )
