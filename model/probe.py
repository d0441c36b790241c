"""Linear probes of frozen features: how much of what a head needs is in them, and where it is lost.

A frozen representation helps a light head only if the head's target can be read out of it.
Frozen pretrained PACT features localized several times worse than a frozen *random* trunk's
in docs/results/REPORT.md (H1). A probe measures that directly. It fits a ridge regression from
frozen per-step features to a target on training episodes and scores it on held-out ones.
The same probe runs at the tokenizer's output ("tokens") and at the trunk's ("trunk"), for the
run and for a randomly initialized model of the same config. So it says which of the
tokenizer, the trunk or the pretraining loses what a head needs.

Probes (rows are steps t >= 1 of each episode):

- ``odometry``: (X(s_{t-1}), X(a_{t-1}), X(s_t)) -> the pose delta of step t (what the
  odometry head reads and predicts);
- ``odometry_from_states``: (X(s_{t-1}), X(s_t)) -> the same delta (perception alone);
- ``action_kept``: X(a_{t-1}) -> a_{t-1} (how much of the action token survives).

Each probe is scored per target dimension: the read-out's RMSE in the target's units with a
95 % bootstrap interval over held-out episodes, beside the target's standard deviation and R².
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from model.data import EpisodeArrays, pose_deltas
from model.evaluation import rolling_outputs, tokenize_all
from model.modeling_pact import PactModel

LEVELS = ("tokens", "trunk")
PROBES: dict[str, tuple[tuple[str, ...], str]] = {  # name -> (feature parts, target)
    "odometry": (("prev_state", "prev_action", "state"), "pose_delta"),
    "odometry_from_states": (("prev_state", "state"), "pose_delta"),
    "action_kept": (("prev_action",), "prev_action"),
}
RIDGE = 1e-3  # on standardized features, times the number of rows: enough to keep 384 features well posed
BOOTSTRAP = 1000


@dataclass
class StepFeatures:
    """One episode's per-step features at one level and its targets, rows t = 1..T-1."""

    parts: dict[str, np.ndarray]  # prev_state, prev_action, state: [T-1, D]
    targets: dict[str, np.ndarray]  # pose_delta [T-1, 3], prev_action [T-1, A]


@torch.no_grad()
def episode_features(model: PactModel, ep: EpisodeArrays) -> dict[str, StepFeatures]:
    """The features of one episode at each level (``LEVELS``), rows aligned with the targets."""
    model.eval()
    tokens = tokenize_all(model, ep.observations)
    actions = torch.from_numpy(np.ascontiguousarray(ep.action, dtype=np.float32))
    action_tokens = model.trunk.action_tokenizer(actions)
    rolled = rolling_outputs(model, tokens, actions)
    targets = {"pose_delta": pose_deltas(ep.pose)[1:], "prev_action": ep.action[:-1].astype(np.float32)}
    levels = {
        "tokens": {"prev_state": tokens[:-1], "prev_action": action_tokens[:-1], "state": tokens[1:]},
        "trunk": {
            "prev_state": rolled.prev_state[1:],
            "prev_action": rolled.prev_action[1:],
            "state": rolled.state[1:],
        },
    }
    return {level: StepFeatures({k: v.numpy() for k, v in parts.items()}, targets) for level, parts in levels.items()}


def fit_ridge(x: np.ndarray, y: np.ndarray, ridge: float = RIDGE) -> tuple[np.ndarray, ...]:
    """Ridge regression on standardized features: (mean, std, weights, y mean), for :func:`predict`."""
    mean, std = x.mean(0), x.std(0) + 1e-6
    z = (x - mean) / std
    y_mean = y.mean(0)
    gram = z.T @ z + ridge * len(z) * np.eye(z.shape[1])
    weights = np.linalg.solve(gram, z.T @ (y - y_mean))
    return mean, std, weights, y_mean


def predict(fit: tuple[np.ndarray, ...], x: np.ndarray) -> np.ndarray:
    mean, std, weights, y_mean = fit
    return ((x - mean) / std) @ weights + y_mean


def score_with_interval(
    y_by_episode: list[np.ndarray], pred_by_episode: list[np.ndarray], seed: int = 0
) -> dict[str, list]:
    """Per target dimension over all held-out steps: the read-out's RMSE (the target's units)
    with a 95 % bootstrap interval from resampling whole episodes, the target's own standard
    deviation, and R². R² alone misleads here: a constant-speed car's forward step barely
    varies, so its R² swings with tiny errors (sums in float64 for the same reason)."""
    pairs = zip(y_by_episode, pred_by_episode, strict=True)
    sums = np.array([[len(y), *y.sum(0), *(y**2).sum(0), *((y - p) ** 2).sum(0)] for y, p in pairs], dtype=np.float64)
    d = y_by_episode[0].shape[1]

    def stats(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, s, s2, sse = rows[..., :1], rows[..., 1 : 1 + d], rows[..., 1 + d : 1 + 2 * d], rows[..., 1 + 2 * d :]
        return np.sqrt(sse / n), np.sqrt(np.maximum(s2 / n - (s / n) ** 2, 0.0))

    rmse, std = stats(sums.sum(0))
    rng = np.random.default_rng(seed)
    draws, _ = stats(sums[rng.integers(0, len(sums), (BOOTSTRAP, len(sums)))].sum(1))  # [BOOTSTRAP, d]
    low, high = np.percentile(draws, [2.5, 97.5], axis=0)
    r2 = 1.0 - rmse**2 / np.maximum(std**2, 1e-30)
    return {
        "rmse": [float(f"{v:.4g}") for v in rmse],
        "rmse_ci95": [[float(f"{a:.4g}"), float(f"{b:.4g}")] for a, b in zip(low, high, strict=True)],
        "target_std": [float(f"{v:.4g}") for v in std],
        "r2": [round(float(v), 4) for v in r2],
    }


def probe_features(train: list[StepFeatures], heldout: list[StepFeatures]) -> dict[str, dict]:
    """Every probe of ``PROBES`` fitted on ``train`` and scored on ``heldout``."""
    out = {}
    for name, (parts, target) in PROBES.items():

        def rows(f: StepFeatures, parts: tuple[str, ...] = parts) -> np.ndarray:
            return np.concatenate([f.parts[p] for p in parts], axis=1)

        fit = fit_ridge(np.concatenate([rows(f) for f in train]), np.concatenate([f.targets[target] for f in train]))
        out[name] = score_with_interval([f.targets[target] for f in heldout], [predict(fit, rows(f)) for f in heldout])
    return out


def probe_models(
    models: dict[str, PactModel], train: list[EpisodeArrays], heldout: list[EpisodeArrays]
) -> dict[str, dict[str, dict]]:
    """{model name: {level: {probe: its scores}}} for every model and level."""
    from tqdm import tqdm

    result: dict[str, dict[str, dict]] = {}
    for name, model in models.items():
        feats = {}
        for split, episodes in (("train", train), ("heldout", heldout)):
            per_ep = [episode_features(model, ep) for ep in tqdm(episodes, desc=f"{name} {split}", leave=False)]
            feats[split] = per_ep
        result[name] = {
            level: probe_features([f[level] for f in feats["train"]], [f[level] for f in feats["heldout"]])
            for level in LEVELS
        }
    return result


def random_like(model: PactModel, seed: int) -> PactModel:
    """A freshly initialized model of ``model``'s config (the frozen-Scratch reference)."""
    torch.manual_seed(seed)
    return PactModel(model.cfg).eval()


def format_table(result: dict[str, dict[str, dict]]) -> str:
    """One line per (model, level, probe): each dimension's RMSE [95 % interval] and R²."""
    lines = [f"{'model':<8} {'level':<7} {'probe':<21} per target dimension: RMSE [95 % interval] (R²)"]
    for model, levels in result.items():
        for level, probes in levels.items():
            for probe, r in probes.items():
                dims = "  ".join(
                    f"{v:.3g} [{lo:.3g}, {hi:.3g}] ({r2:.3f})"
                    for v, (lo, hi), r2 in zip(r["rmse"], r["rmse_ci95"], r["r2"], strict=True)
                )
                lines.append(f"{model:<8} {level:<7} {probe:<21} {dims}")
    return "\n".join(lines)
