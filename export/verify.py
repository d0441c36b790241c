"""Parity of an exported bundle against the PyTorch model it came from.

Every graph runs on these inputs at batch 1 and 32:

- ``random``: wide random values (LiDAR ranges spread beyond [range_min, range_max] with +inf,
  -inf and NaN beams mixed in, unit-normal tokens and embeddings);
- ``realistic``: what the server feeds in: scans ray-cast in a box room along a driven
  trajectory (out-of-range returns as +inf, a few NaN and -inf beams), sliding K-step windows of
  their tokens with the steering actions, and the trunk's own output embeddings for the heads;
- ``recorded`` (when a dataset is given): the same chain over the scans and actions of an
  episode recorded by ``pact sim record``.

The reference is PyTorch eager in eval mode; the check is the max absolute difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from export.bundle import Bundle
from export.modules import graph_modules
from export.spec import empty_cache, observation_shape, tokenizer_input_shape, trunk_spec
from model.configuration_pact import PactConfig
from model.modeling_pact import ROTARY_PERIOD, PactModel, StreamingTrunk
from model.observations import tokenizer_inputs

TOLERANCE = 1e-4  # max abs difference, fp32
BATCHES = (1, 32)


@dataclass(frozen=True)
class ParityResult:
    graph: str
    case: str  # "random" | "realistic" | "recorded"
    batch: int
    max_abs_diff: float
    scale: float  # max |PyTorch output|, so a tiny diff on tiny outputs reads as what it is

    @property
    def ok(self) -> bool:
        return self.max_abs_diff <= TOLERANCE


@dataclass(frozen=True)
class Recording:
    """Scans and applied actions of one recorded episode (``pact sim record``), for parity on real data."""

    name: str
    ranges: np.ndarray  # float32 [T, num_beams]
    actions: np.ndarray  # float32 [T, A]
    poses: np.ndarray  # float32 [T, 3] (x, y, theta) in the map frame, when scan t was taken


def load_recording(dataset: str | Path, cfg: PactConfig) -> Recording:
    """The first of the first few validation (else any) episodes of ``dataset`` long enough for
    the largest parity batch; ValueError when there is none or its scans or actions do not fit."""
    from model.data import load_episodes

    need = max(BATCHES) + cfg.context_steps - 1
    try:
        episodes = load_episodes(dataset, split="val", limit=5)
    except ValueError:  # a small dataset may have no validation episode; any recorded one will do
        episodes = load_episodes(dataset, split=None, limit=5)
    for episode in episodes:
        if len(episode) < need:
            continue
        obs = episode.observations  # scans, or rgb frames (HWC 0..255, as the tokenizer graph takes them)
        if obs.shape[1:] != observation_shape(cfg) or episode.action.shape[1] != cfg.action_input_dim:
            raise ValueError(
                f"dataset {dataset}: observations [T, {', '.join(map(str, obs.shape[1:]))}] and actions "
                f"[T, {episode.action.shape[1]}] do not fit the model (observation {list(observation_shape(cfg))}, "
                f"action width {cfg.action_input_dim})"
            )
        return Recording(
            episode.name,
            np.ascontiguousarray(obs, dtype=np.float32),
            np.ascontiguousarray(episode.action),
            np.ascontiguousarray(episode.pose),
        )
    raise ValueError(f"dataset {dataset} has no episode with {need} steps for a parity check")


class ParityError(RuntimeError):
    """ONNX Runtime and PyTorch disagree beyond TOLERANCE; carries every result."""

    def __init__(self, results: list[ParityResult]):
        self.results = results
        bad = [r for r in results if not r.ok]
        lines = [f"{r.graph} {r.case} batch {r.batch}: max abs diff {r.max_abs_diff:.3g}" for r in bad]
        super().__init__(f"parity above {TOLERANCE:g} for {len(bad)} case(s): " + "; ".join(lines))


# ----------------------------------------------------------------------------------------------
# Inputs.


def _sprinkle_invalid(ranges: np.ndarray, rng: np.random.Generator, fraction: float) -> np.ndarray:
    """Mark a fraction of beams +inf, -inf or NaN (REP 117: no return, too close, invalid)."""
    ranges = ranges.copy()
    for value in (np.inf, -np.inf, np.nan):
        ranges[rng.random(ranges.shape) < fraction / 3] = value
    return ranges


def box_room_scans(cfg: PactConfig, poses: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Ranges of a LiDAR at ``poses`` [N, 3] (x, y, theta) in a 12 x 6 m room with a pillar."""
    scan = cfg.scan
    width, height, pillar, pillar_radius = 12.0, 6.0, np.array([7.0, 3.0]), 0.6
    angles = scan.angle_min + scan.angle_increment * np.arange(scan.num_beams)
    phi = poses[:, 2:3] + angles[None, :]
    dx, dy = np.cos(phi), np.sin(phi)
    x, y = poses[:, 0:1], poses[:, 1:2]
    with np.errstate(divide="ignore", invalid="ignore"):
        tx = np.where(dx > 0, (width - x) / dx, np.where(dx < 0, -x / dx, np.inf))
        ty = np.where(dy > 0, (height - y) / dy, np.where(dy < 0, -y / dy, np.inf))
    distance = np.minimum(tx, ty)
    # Ray-circle intersection for the pillar.
    ox, oy = x - pillar[0], y - pillar[1]
    b = ox * dx + oy * dy
    disc = b**2 - (ox**2 + oy**2 - pillar_radius**2)
    t_hit = -b - np.sqrt(np.maximum(disc, 0.0))
    distance = np.where((disc > 0) & (t_hit > 0), np.minimum(distance, t_hit), distance)
    distance = distance + rng.normal(0.0, 0.01, distance.shape)
    distance = np.where(distance > scan.range_max, np.inf, distance)
    return _sprinkle_invalid(distance, rng, 0.02).astype(np.float32)


def driven_poses(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A car-like path of ``n`` poses in the room and the steering angle applied at each."""
    steering = np.clip(np.cumsum(rng.normal(0.0, 0.05, n)), -0.38, 0.38)
    theta = rng.uniform(-math.pi, math.pi) + np.cumsum(steering * 0.1)
    step = 0.1
    x = 4.0 + np.cumsum(step * np.cos(theta)) * 0.3
    y = 3.0 + np.cumsum(step * np.sin(theta)) * 0.3
    return np.stack([np.clip(x, 0.5, 11.5), np.clip(y, 0.5, 5.5), theta], axis=1), steering


def random_observations(cfg: PactConfig, batch: int, rng: np.random.Generator) -> np.ndarray:
    if cfg.observation == "lidar":
        r = rng.uniform(-0.5, 1.5 * cfg.scan.range_max, (batch, cfg.scan.num_beams))
        return _sprinkle_invalid(r, rng, 0.1).astype(np.float32)
    # rgb: decoded frames, HWC, 0..255 (see model.modeling_pact.RgbTokenizer)
    return rng.integers(0, 256, (batch, cfg.image_size, cfg.image_size, 3)).astype(np.float32)


def random_scans(cfg: PactConfig, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """The mapping graph's second input where it reads the scan: ``batch`` random raw scans."""
    return (random_observations(cfg, batch, rng),) if cfg.mapping_reads_scan else ()


def random_scan_pairs(cfg: PactConfig, batch: int, rng: np.random.Generator) -> tuple[np.ndarray, ...]:
    """A registering odometry graph's scans t-1 and t: ``batch`` random raw scans, each paired
    with itself plus 1 cm of noise (two unrelated random scans have no registration to agree on:
    a beam rounded the other way by float error would pick another match)."""
    if not cfg.odometry_registers_scans:
        return ()
    scans = random_observations(cfg, batch, rng)
    return scans, (scans + rng.normal(0.0, 0.01, scans.shape)).astype(np.float32)


def random_tokenizer_inputs(cfg: PactConfig, batch: int, rng: np.random.Generator) -> np.ndarray:
    """``batch`` rows of what the tokenizer graph takes: random observations, or pairs of two
    unrelated random scans (motion no robot makes, which the graph must still get right)."""
    if cfg.pairs_scans:
        return random_observations(cfg, 2 * batch, rng).reshape(batch, *tokenizer_input_shape(cfg))
    return random_observations(cfg, batch, rng)


def _actions(cfg: PactConfig, steering: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """[..., A] actions: steering for continuous (every fifth step none sent, NaN, where the model
    has a token for that), one-hot of a random choice for discrete."""
    if cfg.action == "continuous":
        actions = np.repeat(steering[..., None], cfg.action_dim, axis=-1).astype(np.float32)
        if cfg.action_none_token:
            actions[..., ::5, :] = np.nan
        return actions
    choice = rng.integers(0, cfg.num_discrete_actions, steering.shape)
    return np.eye(cfg.num_discrete_actions, dtype=np.float32)[choice]


@torch.no_grad()
def chained_inputs(model: PactModel, observations: np.ndarray, actions: np.ndarray) -> dict[str, tuple]:
    """Inputs for every graph from one trajectory of ``batch + K - 1`` observations and actions,
    chained through the PyTorch model the way the server chains the graphs (a scan-pair
    tokenizer's rows: each scan with the one before, the first with itself): sliding K-step
    windows of the trajectory's tokens (newest action slot zero), then the trunk's embeddings
    X(s_t), X(s_{t-1}), X(a_{t-1}) of each window's newest step for the heads. A streaming
    trunk's row i is the cache after the window's first K - 1 steps, then its newest step."""
    k = model.cfg.context_steps
    batch = len(observations) - k + 1
    newest_scans = (observations[k - 1 :],) if model.cfg.mapping_reads_scan else ()  # each window's newest scan
    scan_pairs = (observations[k - 2 : -1], observations[k - 1 :]) if model.cfg.odometry_registers_scans else ()
    observations = tokenizer_inputs(observations, model.cfg.pairs_scans)
    tokens = model.state_tokenizer(torch.from_numpy(observations)).numpy()
    windows = np.stack([tokens[i : i + k] for i in range(batch)])
    window_actions = np.stack([actions[i : i + k] for i in range(batch)]).astype(np.float32)
    window_actions[:, -1] = 0.0  # the newest action slot is a placeholder
    if isinstance(model.trunk, StreamingTrunk):
        trunk_args, embeddings = _streamed_windows(model.trunk, windows, window_actions)
    else:
        trunk_args = (windows, window_actions)
        embeddings = model.trunk(torch.from_numpy(windows), torch.from_numpy(window_actions)).numpy()
    s_t, s_prev, a_prev = embeddings[:, 2 * (k - 1)], embeddings[:, 2 * (k - 2)], embeddings[:, 2 * (k - 2) + 1]
    return {
        "tokenizer": (observations[k - 1 :],),
        "trunk": trunk_args,
        "policy": (s_t,),
        "odometry": (s_prev, a_prev, s_t, *scan_pairs),
        "mapping": (s_t, *newest_scans),
    }


def _streamed_windows(trunk: StreamingTrunk, windows: np.ndarray, actions: np.ndarray) -> tuple[tuple, np.ndarray]:
    """The step graph's inputs for each window's newest step (the cache after its first K - 1
    steps, the action before it, its token) and the window's embeddings laid out as the window
    trunk's, s_0, a_0, ... (the newest action's slot, which no step has computed yet, zero)."""
    tokens, acts = torch.from_numpy(windows), torch.from_numpy(actions)
    prev = torch.cat([torch.zeros_like(acts[:, :1]), acts[:, :-1]], dim=1)  # a_{t-1} of each step
    s_old, a_old, *cache = trunk.step(tokens[:, :-1], prev[:, :-1], *trunk.empty_cache(len(tokens)))
    s_new, a_new, *_ = trunk.step(tokens[:, -1:], prev[:, -1:], *cache)
    embeddings = torch.zeros(len(tokens), 2 * tokens.shape[1], tokens.shape[2])
    embeddings[:, 0::2] = torch.cat([s_old, s_new], dim=1)
    embeddings[:, 1:-1:2] = torch.cat([a_old[:, 1:], a_new], dim=1)
    return (windows[:, -1:], prev[:, -1:].numpy(), *(c.numpy() for c in cache)), embeddings.numpy()


@torch.no_grad()
def streamed_episode(trunk: StreamingTrunk, graph, tokens: np.ndarray, actions: np.ndarray) -> tuple[float, float]:
    """A streaming trunk's step graph run over a whole episode (tokens [T, D], actions [T, A]:
    a_t after s_t) one step per call, with one call of three steps in the middle, against
    PyTorch's recomputation of the whole episode at once with the same mask. Returns (max abs
    difference over every step's X(s) and X(a), max |PyTorch embedding|)."""
    reference = trunk(torch.from_numpy(tokens)[None], torch.from_numpy(actions)[None])[0].numpy()
    prev = np.concatenate([np.zeros_like(actions[:1]), actions[:-1]])
    spec = graph.spec
    cache = empty_cache(spec, 1)
    states, acts, t, middle = [], [], 0, len(tokens) // 2
    while t < len(tokens):
        n = 3 if t == middle else 1
        s, a, *cache = graph.run(tokens[None, t : t + n], prev[None, t : t + n], *cache)
        states.append(s[0])
        acts.append(a[0])
        t += n
    streamed = np.empty_like(reference)
    streamed[0::2] = np.concatenate(states)
    streamed[1:-1:2] = np.concatenate(acts)[1:]  # X(a_{t-1}) comes with step t; the last a_t never does
    streamed[-1] = reference[-1]
    return max_abs_diff(reference, streamed), float(np.max(np.abs(reference), initial=0.0))


def realistic_inputs(model: PactModel, batch: int, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, ...]]:
    """``chained_inputs`` of a drive through the box room (random images for image tokenizers)."""
    cfg = model.cfg
    poses, steering = driven_poses(batch + cfg.context_steps - 1, rng)
    if cfg.observation == "lidar":
        observations = box_room_scans(cfg, poses, rng)
    else:
        observations = random_observations(cfg, len(poses), rng)
    return chained_inputs(model, observations, _actions(cfg, steering, rng))


def recorded_inputs(model: PactModel, recording: Recording, batch: int) -> dict[str, tuple[np.ndarray, ...]]:
    """``chained_inputs`` of the first ``batch + K - 1`` steps of a recorded episode."""
    n = batch + model.cfg.context_steps - 1
    return chained_inputs(model, recording.ranges[:n], recording.actions[:n])


def random_inputs(cfg: PactConfig, batch: int, rng: np.random.Generator) -> dict[str, tuple[np.ndarray, ...]]:
    k, d = cfg.context_steps, cfg.n_embd
    normal = lambda *shape: rng.standard_normal(shape, dtype=np.float32)  # noqa: E731
    steering = rng.normal(0.0, cfg.action_scale, (batch, k))
    trunk = (normal(batch, k, d), _actions(cfg, steering, rng))
    if cfg.trunk == "streaming":  # three new steps after a cache with some empty slots, anywhere in the period
        spec = trunk_spec(cfg)
        mask = (rng.random(spec.inputs[3].concrete_shape(batch)) < 0.7).astype(np.float32)
        position = rng.integers(0, ROTARY_PERIOD, batch).astype(np.float32)
        trunk = (trunk[0][:, :3], trunk[1][:, :3], normal(*spec.inputs[2].concrete_shape(batch)), mask, position)
    return {
        "tokenizer": (random_tokenizer_inputs(cfg, batch, rng),),
        "trunk": trunk,
        "policy": (normal(batch, d),),
        "odometry": (normal(batch, d), normal(batch, d), normal(batch, d), *random_scan_pairs(cfg, batch, rng)),
        "mapping": (normal(batch, d), *random_scans(cfg, batch, rng)),
    }


# ----------------------------------------------------------------------------------------------
# Comparison.


def max_abs_diff(expected: np.ndarray, actual: np.ndarray) -> float:
    """Max |expected - actual|; inf when shapes differ or either side has a non-finite value
    the other does not (a NaN leaking out of the tokenizer is a failure, not a tie)."""
    if expected.shape != actual.shape:
        return math.inf
    if not np.array_equal(np.isfinite(expected), np.isfinite(actual)) or not np.isfinite(expected).all():
        return math.inf
    return float(np.max(np.abs(expected.astype(np.float64) - actual), initial=0.0))


@torch.no_grad()
def check_parity(
    model: PactModel, bundle: Bundle, *, seed: int = 0, recording: Recording | None = None
) -> list[ParityResult]:
    """Run every loaded graph of ``bundle`` against ``model`` in eval mode; never raises on a
    mismatch (the caller decides), returns one result per graph, case and batch. With a
    ``recording``, recorded scans and actions are a third case ("recorded")."""
    was_training = model.training
    model.eval()
    modules = graph_modules(model)
    rng = np.random.default_rng(seed)
    results = []
    try:
        for batch in BATCHES:
            cases = {"random": random_inputs(model.cfg, batch, rng), "realistic": realistic_inputs(model, batch, rng)}
            if recording is not None:
                cases["recorded"] = recorded_inputs(model, recording, batch)
            for case, inputs in cases.items():
                for name, graph in bundle.graphs.items():
                    args = inputs[name]
                    expected = modules[name](*(torch.from_numpy(a) for a in args))
                    expected = [e.numpy() for e in (expected if isinstance(expected, tuple) else (expected,))]
                    diff = max(max_abs_diff(e, a) for e, a in zip(expected, graph.run(*args), strict=True))
                    scale = max(float(np.max(np.abs(e), initial=0.0)) for e in expected)
                    results.append(ParityResult(name, case, batch, diff, scale))
        if isinstance(model.trunk, StreamingTrunk) and "trunk" in bundle.graphs:
            results.append(_episode_parity(model, bundle.graphs["trunk"], rng, recording))
    finally:
        model.train(was_training)
    return results


def _episode_parity(model: PactModel, graph, rng: np.random.Generator, recording: Recording | None) -> ParityResult:
    """``streamed_episode`` over four windows' worth of steps: of the recording when given, else
    of a drive through the box room."""
    cfg, n = model.cfg, 4 * model.cfg.context_steps
    if recording is not None and len(recording.ranges) >= n:
        observations, actions = recording.ranges[:n], recording.actions[:n]
    else:
        poses, steering = driven_poses(n, rng)
        observations = box_room_scans(cfg, poses, rng) if cfg.observation == "lidar" else None
        observations = random_observations(cfg, n, rng) if observations is None else observations
        actions = _actions(cfg, steering, rng)
    tokens = model.state_tokenizer(torch.from_numpy(tokenizer_inputs(observations, cfg.pairs_scans))).numpy()
    diff, scale = streamed_episode(model.trunk, graph, tokens, np.ascontiguousarray(actions, np.float32))
    return ParityResult("trunk", "episode", 1, diff, scale)
