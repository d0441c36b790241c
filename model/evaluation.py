"""Evaluation: odometry ATE, mapping MSE, action MAE on held-out episodes, and closed-loop
driving in the simulator, each next to a trivial baseline.

Definitions (docs/model.md repeats them):

- The backbone runs as a rolling window: every scan is tokenized once; the embeddings of step t
  come from the window of the last K steps ending at t (for t < K, from the first K steps, which
  causality makes the same as a window of t + 1 steps).
- Odometry: the head's deltas are chained from the episode's true first pose. ATE of one
  trajectory = sqrt(mean_t ||p_t - p^_t||^2) over the xy positions of its first ``ate_steps``
  steps, in metres, no alignment; the reported ATE is the mean over trajectories. Baseline:
  integrating zero motion (the estimate stays at the first pose).
- Mapping: MSE between sigmoid(logits) (plus, with ``mapping_memory_scans``, the evidence of the
  earlier scans placed by the odometry head's chained poses: ``model.scan_memory``, as served)
  and the 64x64 ground truth (occupied 1, free 0), over
  the known cells (``sim.localmap``: a cell no scan in the building can see is not scored) of
  every full-window step; baseline: the per-cell mean map of the same episodes' known labels (an
  oracle constant predictor). LiDAR models also get the error on the known cells the newest scan observes
  (a return in the cell, or a beam through it; most of the map lies behind walls), on each of
  those two kinds apart (``hit``, ``free``), and a second
  baseline, the scan lookup: every cell predicted by the occupancy rate, over the same steps, of
  the cells in its class (hit / passed through / unobserved), which is what one raycast scan
  gives without learning anything.
- Odometry's second baseline, dead reckoning: the recorded steering integrated at the car's
  nominal speed, no scan read (``dead_reckoning``): 0 at one constant speed, the share of the
  motion only perception can give where the speed varies.
- Odometry's third baseline (``pact eval``), scan matching: point-to-point ICP of each scan onto
  the previous one, on the dataset's native scans, chained from the same true first pose
  (``model.scan_matching``), ``ate_icp_m``: what a classical pipeline gets from the same scans.
- Relative pose error beside every ATE (``rpe_trans*_pct``, ``rpe_rot*_deg_per_m``): the KITTI
  odometry metric, drift per metre over 2..10 m of true path (``model.rpe`` defines it).
- Action MAE: |policy(X(s_t)) - expert a_t| in radians; baseline: always steering 0.
- Closed loop: metres driven until a crash (capped at ``max_steps``), averaged over deployments
  with different start poses; baseline: a policy that drives straight. An injected delay of d
  seconds = k whole scans + f seconds applies the action computed from scan t during step t + k,
  f seconds into it (the car holds the previous action until then), inside the dynamics: a
  delay of 20 ms and one of 70 ms differ, where rounding up to whole scans made them the same.
"""

from __future__ import annotations

import math
import re
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from model import rpe
from model.configuration_pact import PactConfig
from model.data import EpisodeArrays, commands_not_the_models, integrate_deltas
from model.inference import PactPolicy
from model.modeling_pact import PactModel, StreamingTrunk
from model.observations import tokenizer_inputs
from model.scan_memory import CellGeometry, trajectory_evidence
from sim.labels import LABEL_OCCUPIED, known
from sim.localmap import scan_cells
from sim.sensor import BeamLayout, resample_ranges


@torch.no_grad()
def tokenize_all(model: PactModel, ranges: np.ndarray, chunk: int = 512) -> torch.Tensor:
    """One trajectory's [T, beams] scans -> [T, D] tokens, each step's tokenizer input (its scan,
    or its scan pair) tokenized once on its own."""
    r = torch.from_numpy(np.ascontiguousarray(tokenizer_inputs(ranges, model.cfg.pairs_scans), dtype=np.float32))
    return torch.cat([model.state_tokenizer(r[i : i + chunk]) for i in range(0, len(r), chunk)])


@dataclass
class RollingOutputs:
    """Per step t: X(s_t), and X(s_{t-1}), X(a_{t-1}) from the same window (row 0 of those is zero)."""

    state: torch.Tensor  # [T, D]
    prev_state: torch.Tensor  # [T, D]
    prev_action: torch.Tensor  # [T, D]


@torch.no_grad()
def rolling_outputs(model: PactModel, tokens: torch.Tensor, actions: torch.Tensor, chunk: int = 256) -> RollingOutputs:
    """Run the trunk as a rolling window of K over a whole trajectory (tokens [T, D], actions [T, A]),
    or a streaming trunk over all of it (what a served robot's cache computes, exactly)."""
    k, (t_len, d) = model.cfg.context_steps, tokens.shape
    state, prev_s, prev_a = (torch.zeros(t_len, d) for _ in range(3))
    if isinstance(model.trunk, StreamingTrunk):
        xs, xa = model.split(streamed(model.trunk, tokens, actions, chunk))
        state[:], prev_s[1:], prev_a[1:] = xs[0], xs[0, :-1], xa[0, :-1]
        return RollingOutputs(state, prev_s, prev_a)
    first = min(k, t_len)
    xs, xa = model.split(model.trunk(tokens[None, :first], actions[None, :first]))
    state[:first] = xs[0]
    prev_s[1:first], prev_a[1:first] = xs[0, :-1], xa[0, :-1]
    if t_len > k:
        win_tok = tokens.unfold(0, k, 1).permute(0, 2, 1)[1:]  # windows starting 1.. end at k..T-1
        win_act = actions.unfold(0, k, 1).permute(0, 2, 1)[1:]
        for i in range(0, len(win_tok), chunk):
            xs, xa = model.split(model.trunk(win_tok[i : i + chunk], win_act[i : i + chunk]))
            rows = slice(k + i, k + i + len(xs))
            state[rows], prev_s[rows], prev_a[rows] = xs[:, -1], xs[:, -2], xa[:, -2]
    return RollingOutputs(state, prev_s, prev_a)


def streamed(trunk: StreamingTrunk, tokens: torch.Tensor, actions: torch.Tensor, chunk: int) -> torch.Tensor:
    """A whole trajectory through a streaming trunk, ``chunk`` steps a call with the cache
    carried between calls (bounded memory, the same embeddings as one call) -> [1, 2T, D]."""
    cache, parts = None, []
    for i in range(0, len(tokens), chunk):
        out, cache = trunk.encode(tokens[None, i : i + chunk], actions[None, i : i + chunk], cache)
        parts.append(out)
    return torch.cat(parts, dim=1)


def ate(pred_xy: np.ndarray, true_xy: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((pred_xy - true_xy) ** 2, axis=-1))))


@dataclass
class EpisodeResult:
    name: str
    ate_m: float
    ate_zero_motion_m: float
    action_abs_err: np.ndarray  # [T]
    action_abs_zero: np.ndarray  # [T]
    map_probs: np.ndarray  # float32 [N, 64, 64] for full-window steps
    map_true: np.ndarray  # uint8 [N, 64, 64]; N = 0 for data without map labels
    map_cells: np.ndarray | None  # uint8 [N, 64, 64] what the newest scan says (sim.localmap); None for rgb
    poses_pred: np.ndarray  # [ate_steps, 3]
    poses_true: np.ndarray  # [ate_steps, 3]
    baselines: dict[str, np.ndarray] = field(default_factory=dict)  # "icp", "dead_reckoning" -> [ate_steps, 3]

    def estimates(self) -> dict[str, np.ndarray]:
        """Every odometry estimate by its metric infix: the model's (""), zero motion's, the baselines'."""
        zero = np.broadcast_to(self.poses_true[0], self.poses_true.shape)
        return {"": self.poses_pred, "_zero_motion": zero, **{f"_{k}": v for k, v in self.baselines.items()}}


@torch.no_grad()
def evaluate_episode(model: PactModel, ep: EpisodeArrays, ate_steps: int | None = None, map_every: int = 4):
    """Every open-loop metric of one episode (see the module docstring)."""
    model.eval()
    n = len(ep) if ate_steps is None else min(len(ep), ate_steps)
    tokens = tokenize_all(model, ep.observations[:n])
    out = rolling_outputs(model, tokens, torch.from_numpy(ep.action[:n]))
    actions = model.heads["policy"](out.state).numpy()
    if model.cfg.action == "discrete":  # error rate of the argmax vs the expert's, and of always forward
        from sim.habitat.agent import FORWARD

        expert = (ep.action if ep.target is None else ep.target)[:n].argmax(-1)  # DART data: the expert's label
        action_err, action_base = (actions.argmax(-1) != expert) * 1.0, (expert != FORWARD) * 1.0
    else:
        action_err, action_base = np.abs(actions - ep.action[:n]).mean(-1), np.abs(ep.action[:n]).mean(-1)
    deltas = np.zeros((n, 3), dtype=np.float32)
    registers = model.heads["odometry"].reads_scan
    pairs = (torch.from_numpy(ep.ranges[: n - 1]), torch.from_numpy(ep.ranges[1:n])) if registers else ()
    deltas[1:] = model.heads["odometry"](out.prev_state[1:], out.prev_action[1:], out.state[1:], *pairs).numpy()
    poses = integrate_deltas(deltas, ep.pose[0])
    true = ep.pose[:n].astype(np.float64)
    k = model.cfg.context_steps
    map_rows = np.arange(k - 1, n, map_every) if ep.local_map is not None else np.zeros(0, np.int64)
    head = model.heads["mapping"]
    scans = (torch.from_numpy(ep.ranges[map_rows]),) if head.reads_scan else ()
    logits = head(out.state[map_rows], *scans).numpy() if len(map_rows) else np.zeros((0,))
    if model.cfg.mapping_memory_scans and len(map_rows):  # the earlier scans, placed by the odometry above
        cells = CellGeometry(model.cfg.scan, model.cfg.map_size, model.cfg.map_extent_m)
        logits = logits + trajectory_evidence(cells, ep.ranges[:n], poses, map_rows, model.cfg.mapping_memory_scans)
    probs = torch.sigmoid(torch.as_tensor(logits)).numpy()
    return EpisodeResult(
        name=ep.name,
        ate_m=ate(poses[:, :2], true[:, :2]),
        ate_zero_motion_m=ate(np.broadcast_to(true[0, :2], true[:, :2].shape), true[:, :2]),
        action_abs_err=action_err,
        action_abs_zero=action_base,
        map_probs=probs.astype(np.float32),
        map_true=ep.local_map[map_rows] if ep.local_map is not None else np.zeros((0, *probs.shape[1:]), np.uint8),
        map_cells=None if ep.ranges is None else np.array([scan_cells(ep.ranges[t], model.cfg.scan) for t in map_rows]),
        poses_pred=poses,
        poses_true=true,
    )


def summarize_open_loop(results: list[EpisodeResult]) -> dict[str, float]:
    """Aggregate per-episode results into the reported metrics and their baselines (no map
    metrics for data without map labels)."""
    summary = {
        "trajectories": len(results),
        **odometry_summary(results),
        "action_mae_rad": float(np.concatenate([r.action_abs_err for r in results]).mean()),
        "action_mae_straight_rad": float(np.concatenate([r.action_abs_zero for r in results]).mean()),
    }
    if any(len(r.map_true) for r in results):
        summary |= MapScores(results).summary()
    return summary


def masked_mse(pred: np.ndarray, truth: np.ndarray, where: np.ndarray) -> float:
    """Mean squared error over the cells ``where`` (``pred`` broadcasts against ``truth``); NaN if none."""
    where = np.broadcast_to(where, truth.shape)
    if not where.any():
        return math.nan
    return float(np.mean((np.broadcast_to(pred, truth.shape)[where] - truth[where]) ** 2))


class MapScores:
    """The mapping metrics of some trajectories, pooled or one trajectory at a time (module
    docstring): the model's, the mean map's and the scan lookup's error on the known cells, and
    on those the newest scan observes (all, free, hit; LiDAR only). The two baselines are fitted
    once on all the trajectories' labels, so per-trajectory values of the same metric pair up."""

    def __init__(self, results: list[EpisodeResult]):
        from sim.localmap import FREE, HIT, UNOBSERVED

        labels = np.concatenate([r.map_true for r in results])
        self.rows = np.cumsum([0] + [len(r.map_true) for r in results])
        self.truth, self.seen = (labels == LABEL_OCCUPIED).astype(np.float64), known(labels)
        counts = self.seen.sum(axis=0, keepdims=True)
        mean_map = (self.truth * self.seen).sum(axis=0, keepdims=True) / np.maximum(counts, 1)
        self.estimates = {"": np.concatenate([r.map_probs for r in results]).astype(np.float64), "_mean_map": mean_map}
        self.kinds = {"": self.seen}
        if all(r.map_cells is not None for r in results):
            cells = np.concatenate([r.map_cells for r in results])
            rates = np.zeros(int(cells.max()) + 1)
            for c in np.unique(cells):
                where = (cells == c) & self.seen
                rates[c] = self.truth[where].mean() if where.any() else 0.0
            self.estimates["_scan_lookup"] = rates[cells]
            kinds = {"_observed": cells != UNOBSERVED, "_free": cells == FREE, "_hit": cells == HIT}
            self.kinds |= {k: where & self.seen for k, where in kinds.items()}

    def metrics(self, rows: slice = slice(None)) -> dict[str, float]:
        """``map_mse{kind}{estimate}`` over ``rows`` for every cell kind and estimate."""
        truth = self.truth[rows]
        return {
            f"map_mse{kind}{name}": masked_mse(np.broadcast_to(pred, self.truth.shape)[rows], truth, where[rows])
            for kind, where in self.kinds.items()
            for name, pred in self.estimates.items()
        }

    def summary(self) -> dict[str, float]:
        """The pooled metrics, NaN ones left out, and each cell kind's share (of the known cells)."""
        seen = max(int(self.seen.sum()), 1)
        shares = {f"map{kind}_fraction": float(where.sum() / seen) for kind, where in self.kinds.items() if kind}
        pooled = {k: v for k, v in self.metrics().items() if not math.isnan(v)}
        return {"map_known_fraction": float(self.seen.mean()), **shares, **pooled}

    def per_trajectory(self) -> dict[str, list[float]]:
        each = [self.metrics(slice(a, b)) for a, b in zip(self.rows[:-1], self.rows[1:], strict=True)]
        return {k: [e[k] for e in each] for k in each[0]}


def shared_estimates(results: list[EpisodeResult]) -> list[str]:
    """The estimates' infixes every trajectory has (a baseline may exist for some data only)."""
    return [k for k in results[0].estimates() if all(k in r.estimates() for r in results)]


def odometry_summary(results: list[EpisodeResult], names: tuple[str, ...] = ("", "_zero_motion")) -> dict[str, float]:
    """ATE (mean over trajectories) and RPE (pooled over pairs, ``model.rpe``) of the estimates ``names``."""
    out = {}
    for name in names:
        poses = [(r.estimates()[name], r.poses_true) for r in results]
        out[f"ate{name}_m"] = float(np.mean([ate(est[:, :2], true[:, :2]) for est, true in poses]))
        out |= rpe.summary([rpe.relative_errors(est, true) for est, true in poses], name)
    return out


def per_trajectory(results: list[EpisodeResult]) -> dict[str, list[float]]:
    """Each reported metric trajectory by trajectory, in ``results``' order: what a paired
    interval between two models on the same trajectories needs (``model.stats``). RPE is left
    out where some trajectory has no pair (it never travelled the shortest segment length)."""
    out: dict[str, list[float]] = {}
    for name in shared_estimates(results):
        out[f"ate{name}_m"] = [ate(r.estimates()[name][:, :2], r.poses_true[:, :2]) for r in results]
        each = [rpe.summary([rpe.relative_errors(r.estimates()[name], r.poses_true)], name) for r in results]
        if all(each):
            out |= {k: [e[k] for e in each] for k in each[0]}
    out["action_mae_rad"] = [float(r.action_abs_err.mean()) for r in results]
    if results and all(len(r.map_true) for r in results):
        out |= MapScores(results).per_trajectory()
    return out


def evaluate_open_loop(model: PactModel, episodes: list[EpisodeArrays], ate_steps: int | None = None):
    """-> (summary dict, per-episode results) over ``episodes``."""
    results = [evaluate_episode(model, ep, ate_steps) for ep in episodes]
    return summarize_open_loop(results), results


# ----------------------------------------------------------------------------------------------
# Closed loop.


class RollingPolicy:
    """The closed-loop drivers' policy (``act`` on each scan, then ``applied``): a PactPolicy
    reading the policy head only, each scan tokenized once."""

    def __init__(self, model: PactModel, sensor: BeamLayout | None = None):
        """``sensor``: the simulated scanner's layout (default the simulator's own), resampled
        onto the model's beams when they differ, as the backbone resamples a served scan."""
        self.pact = PactPolicy(model, heads=("policy",))
        self._applied: float | int | None = None
        sensor = sensor or BeamLayout.default()
        own = model.cfg.scan.layout() if model.cfg.observation == "lidar" else sensor
        self._onto = None if sensor.same_beams(own) else (sensor, own)

    def reset(self) -> None:
        self.pact.reset()
        self._applied = None

    def act(self, scan: np.ndarray) -> float | np.ndarray:
        """The car's steering as a number; a robot of several command values (v, ω) an array."""
        if self._onto is not None:
            scan = resample_ranges(scan, *self._onto)
        output = self._policy_output(scan)
        return float(output[0]) if output.size == 1 else output

    def _policy_output(self, observation: np.ndarray) -> np.ndarray:
        return self.pact.step(observation, self._applied).action

    def applied(self, action: float | int) -> None:
        """Record the action the robot really applied after the newest scan."""
        self._applied = action


class StraightPolicy:
    """The closed-loop baseline: straight ahead whatever the scan says (the simulator's
    ``straight_command``: the car's steering 0, a diff-drive robot's cruise speed without turning)."""

    def __init__(self, command: float | np.ndarray = 0.0):
        self.command = command

    def reset(self) -> None: ...

    def act(self, scan: np.ndarray) -> float | np.ndarray:
        return self.command

    def applied(self, action: float) -> None: ...


def drive(sim, policy, max_steps: int, delay_steps: int = 0, within_step_s: float = 0.0) -> tuple[float, bool]:
    """One deployment: metres driven until a crash or ``max_steps``; returns (metres, crashed).
    The action from scan t takes over ``within_step_s`` into step t + ``delay_steps``."""
    sim.reset()
    policy.reset()
    pending: deque[np.ndarray] = deque()
    current, metres = np.zeros(sim.action_dim), 0.0
    prev = np.asarray(sim.pose, dtype=np.float64)
    for _ in range(max_steps):
        pending.append(np.atleast_1d(np.asarray(policy.act(sim.scan()), np.float64)))
        if len(pending) > delay_steps:
            current = pending.popleft()
        policy.applied(float(current[0]) if current.size == 1 else current)
        result = sim.drive(current, switch_after=within_step_s)
        pose = np.asarray(result.pose, dtype=np.float64)
        metres += float(np.hypot(*(pose[:2] - prev[:2])))
        prev = pose
        if result.crashed:
            return metres, True
    return metres, False


# Closed-loop deployment i starts from the simulator seeded DEPLOYMENT_SEED + i, whatever the
# run: two runs evaluated separately still drive from the same starts.
DEPLOYMENT_SEED = 10_000


def closed_loop(
    make_sim: Callable[[int], object],
    policy,
    deployments: int,
    max_steps: int,
    delay_s: float = 0.0,
    dt: float = 1 / 13,
    seed: int = 0,
) -> dict:
    """Average metres-until-crash over ``deployments`` simulators built by ``make_sim(seed + i)``.
    Each deployment's metres are kept (``metres``, in seed order), so two policies run from the same
    seeds can be compared deployment by deployment; ``metres_sem`` is the mean's standard error."""
    delay_steps, within_step_s = split_delay(delay_s, dt)
    runs = [drive(make_sim(seed + i), policy, max_steps, delay_steps, within_step_s) for i in range(deployments)]
    metres = [m for m, _ in runs]
    return {
        "deployments": deployments,
        "metres_mean": float(np.mean(metres)),
        "metres_median": float(np.median(metres)),
        "metres_sem": float(np.std(metres, ddof=1) / math.sqrt(deployments)) if deployments > 1 else None,
        "metres": [round(m, 2) for m in metres],
        "crash_rate": float(np.mean([c for _, c in runs])),
        "max_steps": max_steps,
        "delay_s": delay_s,
        "delay_steps": delay_steps,
        "delay_within_step_s": within_step_s,
    }


def split_delay(delay_s: float, dt: float) -> tuple[int, float]:
    """A delay as (whole scans, seconds into the next step): 0.1 s at 13 Hz is (1, 0.023)."""
    if delay_s < 0 or not math.isfinite(delay_s):
        raise ValueError(f"delay must be a finite number of seconds >= 0, got {delay_s}")
    steps = math.floor(delay_s / dt + 1e-9)
    return steps, max(0.0, min(delay_s - steps * dt, math.nextafter(dt, 0)))


# ----------------------------------------------------------------------------------------------
# A whole evaluation of one run directory.


def segments(episodes: list[EpisodeArrays], length: int, min_length: int = 32) -> list[EpisodeArrays]:
    """Cut episodes into non-overlapping trajectories of ``length`` steps (a shorter tail of at
    least ``min_length`` steps is kept); each trajectory starts from its own true pose."""
    out, shortest = [], min(length, min_length)
    for ep in episodes:
        for s in range(0, len(ep), length):
            e = min(len(ep), s + length)
            if e - s >= shortest:
                parts = (("ranges", ep.ranges), ("image", ep.image), ("target", ep.target))
                cut = {k: None if v is None else v[s:e] for k, v in parts}
                out.append(
                    EpisodeArrays(
                        segment_name(ep.name, s, e),
                        action=ep.action[s:e],
                        pose=ep.pose[s:e],
                        local_map=None if ep.local_map is None else ep.local_map[s:e],
                        **cut,
                    )  # fmt: skip
                )
    return out


def segment_name(episode: str, start: int, end: int) -> str:
    """A trajectory's name, which says where it lies in its dataset: ``ep_000018[0:100]``."""
    return f"{episode}[{start}:{end}]"


def segment_origin(name: str) -> tuple[str, int, int]:
    """(episode, start, end) of a :func:`segment_name`."""
    found = re.fullmatch(r"(.+)\[(\d+):(\d+)\]", name)
    if found is None:
        raise ValueError(f"{name!r} is not a trajectory cut by segments()")
    return found[1], int(found[2]), int(found[3])


def simulator_factory(data: str, map_source: str | None, map_seed: int = 0):
    """``make_sim(seed)`` for closed-loop runs: the dataset's own map (its map.yaml) unless
    ``map_source`` names another ("procedural" or a map_server YAML), and the dataset's robot:
    the car, or a diff-drive robot at the recording's cruise speed (meta.json ``robot``)."""
    from model.data import open_sim_dataset
    from sim.diffdrive import DiffDriveParams, DiffDriveSimulator
    from sim.simulator import Simulator, load_map

    source = map_source or str(Path(data) / "map.yaml")
    occ = load_map(source, seed=map_seed)
    robot = open_sim_dataset(data).meta.get("robot", {})
    if robot.get("kind") == "diffdrive":
        params = DiffDriveParams(speed=robot["speed"])
        return lambda seed: DiffDriveSimulator(occ, robot=params, seed=seed)
    return lambda seed: Simulator(occ, seed=seed)


def heldout_open_loop(
    model: PactModel,
    data: str,
    splits: tuple[str, ...],
    trajectory_steps: int,
    max_trajectories: int | None,
    icp: bool = False,
) -> tuple[dict, list[EpisodeArrays], list[EpisodeResult]]:
    """The held-out trajectories of ``data``'s ``splits`` and the open-loop metrics on them:
    (metrics with the data's description, trajectories, per-trajectory results). Splits without
    episodes are left out and named under ``empty_splits``; ValueError when all are empty. The
    baselines' estimates (dead reckoning, and ICP with ``icp``) are kept in each result's
    ``baselines``, their ATE and RPE in the metrics."""
    from model.data import episode_reading, load_episodes, open_sim_dataset

    ds = open_sim_dataset(data)
    present = [split for split in dict.fromkeys(splits) if ds.episode_names(split)]
    if not present:
        raise ValueError(f"{data} has no episodes in split(s) {', '.join(splits)}")
    reading = episode_reading(model.cfg)  # another scanner's scans resampled; another robot's commands as none
    episodes = [ep for split in present for ep in load_episodes(data, split, **reading)]
    trajs = segments(episodes, trajectory_steps)[:max_trajectories]
    if not trajs:
        raise ValueError(f"no held-out trajectory of >= {min(trajectory_steps, 32)} steps in {data} {present}")
    open_loop, results = evaluate_open_loop(model, trajs)
    metrics = {"data": str(data), "splits": present, "trajectory_steps": trajectory_steps}
    if empty := [split for split in dict.fromkeys(splits) if split not in present]:
        metrics["empty_splits"] = empty
    baselines = {"dead_reckoning": dead_reckoning(data, trajs)}
    if icp:
        baselines["icp"], metrics["icp"] = scan_matching_poses(data, trajs)
    for name, poses in baselines.items():
        for r, p in zip(results, poses or (), strict=False):  # None: no such baseline for this data
            r.baselines[name] = p
    odometry = odometry_summary(results, tuple(shared_estimates(results)))  # the model's too, beside its baselines
    return metrics | {"trajectories": len(results)} | odometry | open_loop, trajs, results


def dead_reckoning(data: str, trajs: list[EpisodeArrays]) -> list[np.ndarray] | None:
    """Each trajectory's poses from integrating its recorded steering with the car's kinematic
    bicycle at the recording's nominal speed, reading no scan (``ate_dead_reckoning_m``). Its ATE
    is 0 on constant-speed simulator data (odometry there is dead reckoning of the action) and
    above 0 where the speed varies (``pact sim record --speed-spread``): the part a head must read
    from perception. None for anything but a simulator recording (meta ``record``): an imported
    robot log's ``car.speed`` is a setting, not the speed the robot drove, and the RGB agent has no car."""
    from model.data import open_sim_dataset
    from sim.car import bicycle_step

    meta = open_sim_dataset(data).meta
    car, names = meta.get("car", {}), meta.get("action", {}).get("names")
    if "record" not in meta or names != ["steering"] or not {"speed", "wheelbase"} <= car.keys():
        return None
    out = []
    for t in trajs:
        est = [np.asarray(t.pose[0], np.float64)]
        for steer in np.asarray(t.action[:-1, 0], np.float64):
            est.append(bicycle_step(*est[-1], steer, car["speed"], car["wheelbase"], meta["dt"]))
        out.append(np.asarray(est))
    return out


def scan_matching_poses(data: str, trajs: list[EpisodeArrays]) -> tuple[list[np.ndarray], dict]:
    """Each trajectory's poses from scan-to-scan ICP (``model.scan_matching``) on the dataset's
    scans in the sensor's own layout (not the model's, which may be resampled), chained from the
    true first pose; and the matcher's counts: matches, failed ones (the previous motion was
    kept), matches per second."""
    from model.data import open_sim_dataset
    from model.scan_matching import scan_to_scan
    from sim.sensor import BeamLayout

    ds = open_sim_dataset(data)
    layout = BeamLayout.from_config(ds.sensor)
    out, failed, seconds = [], 0, 0.0
    for t in trajs:
        episode, start, end = segment_origin(t.name)
        ranges = np.asarray(ds.load(episode).ranges[start:end])
        began = time.perf_counter()
        deltas, missed = scan_to_scan(ranges, layout)
        seconds += time.perf_counter() - began
        failed += missed
        out.append(integrate_deltas(deltas, t.pose[0]))
    matches = sum(len(t) - 1 for t in trajs)
    return out, {"matches": matches, "failed_matches": failed, "matches_per_s": round(matches / max(seconds, 1e-9), 1)}


def actions_missing(data: str, trajs: list[EpisodeArrays], cfg: PactConfig) -> str | None:
    """Why the action metrics would be meaningless here (None: they are not): the dataset recorded
    no actions or its robot is commanded otherwise than the model acts (``sim.dataset.foreign_commands``:
    none sent stands in for them), or every action of the held-out trajectories is exactly 0."""
    if why := commands_not_the_models(data, cfg):
        return why
    if all(not np.any(t.action) for t in trajs):
        return "every held-out action is exactly 0: none were recorded"
    return None


def evaluate_run(
    model: PactModel,
    data: str,
    splits: tuple[str, ...] = ("val", "test"),
    trajectory_steps: int = 100,
    max_trajectories: int | None = None,
    deployments: int = 10,
    max_steps: int = 2600,
    delay_s: float = 0.0,
    map_source: str | None = None,
    seed: int = DEPLOYMENT_SEED,
    figures_dir: str | None = None,
) -> dict:
    """Open-loop metrics over held-out trajectories and closed-loop metres, with baselines
    (rgb/discrete models: ``model.evaluation_rgb.evaluate_rgb_run``, PointNav success and SPL)."""
    if model.cfg.observation == "rgb":
        from model.evaluation_rgb import evaluate_rgb_run

        return evaluate_rgb_run(model, data, splits, trajectory_steps, max_trajectories, deployments, max_steps,
                                delay_s, map_source, seed, figures_dir)  # fmt: skip

    metrics, trajs, results = heldout_open_loop(model, data, splits, trajectory_steps, max_trajectories, icp=True)
    items = per_trajectory(results)
    if reason := actions_missing(data, trajs, model.cfg):
        for key in ("action_mae_rad", "action_mae_straight_rad"):
            metrics.pop(key)
        items.pop("action_mae_rad")
        metrics["action_metrics_left_out"] = reason
    if deployments and reason:
        metrics["closed_loop_skipped"] = f"the held-out actions cannot score the policy ({reason})"
    elif deployments and map_source is None and not (Path(data) / "map.yaml").is_file():
        metrics["closed_loop_skipped"] = (
            "the dataset has no map (a robot log imported without one): --map procedural or a map_server YAML "
            "drives the simulated car on another"
        )
    elif deployments:
        make_sim = simulator_factory(data, map_source)
        metrics["closed_loop"] = closed_loop(make_sim, RollingPolicy(model), deployments, max_steps, delay_s, seed=seed)
        straight = StraightPolicy(make_sim(seed).straight_command())
        metrics["closed_loop_straight"] = closed_loop(make_sim, straight, deployments, max_steps, 0.0, seed=seed)
    if figures_dir:
        from model import figures

        out = Path(figures_dir)
        figures.open_loop(results, out)
        if not isinstance(model.trunk, StreamingTrunk):  # its attention has no window to draw
            figures.attention(model, trajs[0].ranges, trajs[0].action, out / "model_attention.png")
        if "map_mse_observed" in metrics:
            figures.map_errors(metrics, out / "model_map_errors.png")
    return metrics | {"per_trajectory": items}
