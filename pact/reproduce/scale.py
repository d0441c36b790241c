"""How big `pact reproduce` runs: the one owner of every episode count, step count and
deployment count the experiments use.

``default`` is sized to finish in roughly an hour on a quiet 2-core CPU (the runner prints its
own estimate from timed steps before it starts); ``tiny`` runs the whole pipeline in about a
minute for the test; ``large`` (or any float, a multiplier on ``default``'s steps, episodes and
deployments) is for bigger machines.

Each modality has its own family: ``lidar`` (the MuSHR rows, ``sim.record``) and ``rgb`` (the
Habitat rows, ``sim.habitat.record``, preset ``rgb_small``); ``modality`` on the scale is what
the recorder, the runner's groups and the report dispatch on.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class Scale:
    """Sizes of one reproduction; stored in every result so a number says how it was made."""

    name: str
    episodes: int  # recorded expert episodes (90% train, 5% val, 5% test by index)
    max_episode_steps: int  # recording cap per episode
    min_goal_distance: float  # m between start and goal when recording
    data_sizes: tuple[int, int, int]  # finetuning / joint-training episode counts (the paper: 100 / 1000 / 5500)
    pretrain_steps: int  # every pretraining run (objectives, depths, K)
    finetune_steps: int  # every head finetune (H1, H3)
    joint_steps: int  # H2's joint multi-head training from scratch
    finetune_lr: float  # one peak lr for Scratch/PACT x F/T alike
    curve_points: int  # evaluations during each H1 finetune (convergence curves)
    curve_trajectories: int  # held-out trajectories per convergence point
    eval_trajectories: int | None  # held-out trajectories for the final metrics (None: all)
    deployments: int  # closed-loop runs per model-size condition (the same starts for every depth and delay)
    max_closed_loop_steps: int  # closed-loop cap (2600 steps = 200 s ~ 500 m)
    prompt_runs: int  # closed-loop runs per prompt kind
    prompt_steps: int  # steps driven after the 15-action prompt
    latency_repeats: int  # timed calls per latency cell
    batch_size: int = 32  # windows per training batch (the paper's 32; the K sweep holds scans per batch)
    layers: tuple[int, ...] = (3, 6, 12, 24)
    contexts: tuple[int, ...] = (4, 8, 16, 32)
    preset: str = "small"
    model_overrides: tuple[tuple[str, object], ...] = ()  # preset overrides (tiny: a millisecond model)
    modality: str = "lidar"  # lidar: MuSHR stand-in (sim.record); rgb: Habitat stand-in (sim.habitat.record)
    # trunk input-action noise of pretraining and joint runs (the causal-confusion guard, docs/model.md):
    # lidar: std in rad of the steering; rgb: probability that a one-hot action is replaced by a random one
    action_noise: float = 0.2
    record_options: tuple[tuple[str, object], ...] = ()  # extra recorder config fields (rgb: dart_prob, image_size)

    def model_config(self, **changes: object):
        """The preset every run of this scale starts from, with ``changes`` (n_layer, K) applied."""
        from model.configuration_pact import preset

        return preset(self.preset, **{**dict(self.model_overrides), **changes})

    def validate(self) -> Scale:
        if self.modality not in MODALITIES:
            raise ValueError(f"modality must be one of {', '.join(MODALITIES)}, got {self.modality!r}")
        if not 1 <= self.data_sizes[0] <= self.data_sizes[1] <= self.data_sizes[2]:
            raise ValueError(f"data_sizes must be increasing and >= 1, got {self.data_sizes}")
        train_eps = sum(1 for i in range(self.episodes) if i % 20 < 18)
        if self.data_sizes[2] > train_eps:
            raise ValueError(f"largest data size {self.data_sizes[2]} > {train_eps} training episodes recorded")
        if self.episodes < 20:
            raise ValueError("need >= 20 episodes so the val and test splits are not empty")
        return self


TINY = Scale(
    name="tiny", episodes=20, max_episode_steps=60, min_goal_distance=10.0, data_sizes=(2, 6, 18),
    pretrain_steps=4, finetune_steps=4, joint_steps=4, finetune_lr=6e-4, curve_points=2, curve_trajectories=2,
    eval_trajectories=4, deployments=1, max_closed_loop_steps=20, prompt_runs=2, prompt_steps=10,
    latency_repeats=3, batch_size=4, layers=(1, 2), contexts=(4, 8),
    model_overrides=(("n_layer", 1), ("n_head", 2), ("n_embd", 32), ("context_steps", 4),
                     ("pointnet_point_mlp", (8, 16, 32)), ("pointnet_head_mlp", (32,)), ("beam_stride", 8)),
)  # fmt: skip

DEFAULT = Scale(
    name="default", episodes=200, max_episode_steps=1500, min_goal_distance=30.0, data_sizes=(10, 40, 180),
    pretrain_steps=800, finetune_steps=300, joint_steps=800, finetune_lr=6e-4, curve_points=5,
    curve_trajectories=16, eval_trajectories=None, deployments=50, max_closed_loop_steps=1300, prompt_runs=20,
    prompt_steps=130, latency_repeats=50,
)  # fmt: skip

RGB_TINY = dataclasses.replace(
    TINY, name="tiny", episodes=20, max_episode_steps=40, min_goal_distance=2.0, preset="rgb_small",
    modality="rgb", layers=(1,), contexts=(4,), record_options=(("image_size", 32),),
    model_overrides=(("n_layer", 1), ("n_head", 2), ("n_embd", 32), ("context_steps", 4), ("image_size", 32),
                     ("resnet_base_width", 4)),
)  # fmt: skip

# The Habitat rows at CPU scale: the 400-episode DART recording of data/rgb_office_dart2_400
# (expert labels, 20% random executed moves), data sizes in the paper's 800 : 2400 : 8000 ratio,
# only the default depth and K (no depth / K sweep, prompting or attention for rgb). Steps sized so
# the whole run takes under ~1 h on one thread of a loaded 2-core machine, from timed rgb_small
# training steps, frozen-backbone steps and held-out evaluations.
RGB_DEFAULT = Scale(
    name="default", episodes=400, max_episode_steps=500, min_goal_distance=3.0, data_sizes=(40, 120, 360),
    pretrain_steps=400, finetune_steps=120, joint_steps=400, finetune_lr=6e-4, curve_points=4,
    curve_trajectories=8, eval_trajectories=32, deployments=0, max_closed_loop_steps=0, prompt_runs=0,
    prompt_steps=0, latency_repeats=0, layers=(3,), contexts=(8,), preset="rgb_small", modality="rgb",
    record_options=(("dart_prob", 0.2),),
)  # fmt: skip

MODALITIES = ("lidar", "rgb")
SCALES = {"lidar": {"tiny": TINY, "default": DEFAULT}, "rgb": {"tiny": RGB_TINY, "default": RGB_DEFAULT}}


def multiplied(factor: float, name: str | None = None, modality: str = "lidar") -> Scale:
    """``default`` of ``modality`` with steps, episodes, data sizes and deployments multiplied by ``factor``."""
    if not factor > 0:
        raise ValueError(f"scale multiplier must be > 0, got {factor}")
    d = SCALES[modality]["default"]

    def n(v: int, lo: int = 1) -> int:
        return max(lo, round(v * factor))

    episodes = n(d.episodes, 20)
    train_eps = sum(1 for i in range(episodes) if i % 20 < 18)
    sizes = tuple(min(train_eps, n(s)) for s in d.data_sizes[:2]) + (train_eps,)
    return dataclasses.replace(
        d, name=name or f"x{factor:g}", episodes=episodes, data_sizes=sizes, pretrain_steps=n(d.pretrain_steps),
        finetune_steps=n(d.finetune_steps), joint_steps=n(d.joint_steps), deployments=n(d.deployments),
        prompt_runs=n(d.prompt_runs, 2),
    ).validate()  # fmt: skip


def get_scale(spec: str, modality: str = "lidar") -> Scale:
    """``tiny`` | ``default`` | ``large`` (= 4x default) | a float multiplier on ``default``, of ``modality``."""
    if modality not in SCALES:
        raise ValueError(f"--modality must be one of {', '.join(MODALITIES)}, got {modality!r}")
    if spec in SCALES[modality]:
        return SCALES[modality][spec].validate()
    if spec == "large":
        return multiplied(4.0, "large", modality)
    try:
        factor = float(spec)
    except ValueError:
        raise ValueError(f"--scale must be tiny, default, large or a number, got {spec!r}") from None
    return multiplied(factor, modality=modality)
