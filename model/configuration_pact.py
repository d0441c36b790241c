"""PACT configuration: validated dataclasses and the named presets.

This module is torch-free on purpose: the server and the export loader read a bundle's config
through it without importing the training stack. It is the one owner of the presets.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

Observation = Literal["lidar", "rgb"]
OBSERVATIONS: tuple[str, ...] = get_args(Observation)
ActionKind = Literal["continuous", "discrete"]
MappingDecoder = Literal["deconv", "polar"]
MAPPING_DECODERS: tuple[str, ...] = get_args(MappingDecoder)
TrunkKind = Literal["window", "streaming"]
TRUNK_KINDS: tuple[str, ...] = get_args(TrunkKind)
StateTarget = Literal["token", "scan"]
STATE_TARGETS: tuple[str, ...] = get_args(StateTarget)
LidarTokenizer = Literal["pointnet", "scan_pair", "bev", "bev_pair"]
LIDAR_TOKENIZERS: tuple[str, ...] = get_args(LidarTokenizer)
# What each LiDAR tokenizer reads, in a few words: the CLI's help texts are built from it.
LIDAR_TOKENIZER_HELP: dict[str, str] = {
    "pointnet": "the paper's PointNet, one scan per token",
    "scan_pair": "a 1-D convolution over s_{t-1} and s_t together, so the token can carry the motion",
    "bev": "the scan drawn as a bird's-eye-view image inside the graph, read by a ResNet-18 (the paper's BEV)",
    "bev_pair": "s_{t-1} and s_t drawn as the two channels of one bird's-eye-view image, read by a ResNet-18",
}
PAIRED_TOKENIZERS = ("scan_pair", "bev_pair")  # tokenizers that read (s_{t-1}, s_t); the server keeps s_{t-1}
TokenizerInit = Literal["pytorch", "he"]
TOKENIZER_INITS: tuple[str, ...] = get_args(TokenizerInit)


# The odometry head's name until December 2026. Checkpoints, bundles and reproduction results
# written before then still say "localization" (config keys, weight names, graph names, unit
# ids); their readers pass each name through ``current_name``, and nothing writes the old one.
LEGACY_ODOMETRY_NAME = "localization"


def current_name(name: str) -> str:
    """``name`` as it is spelled now: the odometry head's old name replaced by "odometry"."""
    return name.replace(LEGACY_ODOMETRY_NAME, "odometry")


class ConfigError(ValueError):
    """A config that cannot describe a working model; the message says which field and why."""


@dataclass(frozen=True)
class ScanConfig:
    """Geometry of the 2D LiDAR the lidar tokenizer expects (ROS LaserScan fields).

    The model converts ranges to XY points itself, so a served scan is raw ranges; a scan of
    another layout is resampled onto this one (``layout()``, ``sim.sensor.resample_ranges``).
    """

    num_beams: int = 720
    angle_min: float = -math.pi
    angle_increment: float = 2 * math.pi / 720
    range_min: float = 0.0
    range_max: float = 10.0

    def validate(self) -> None:
        if self.num_beams < 1:
            raise ConfigError(f"scan.num_beams must be >= 1, got {self.num_beams}")
        if not self.angle_increment > 0:
            raise ConfigError(f"scan.angle_increment must be > 0, got {self.angle_increment}")
        if not 0 <= self.range_min < self.range_max:
            raise ConfigError(f"need 0 <= scan.range_min < scan.range_max, got {self.range_min}, {self.range_max}")

    def layout(self):  # -> sim.sensor.BeamLayout (imported lazily: numpy stays out of a bare config)
        """This geometry as the beam layout training data, evaluation and the server resample onto."""
        from sim.sensor import BeamLayout

        return BeamLayout.from_config(dataclasses.asdict(self))


# Fields that were measured and not adopted: kept so the studies that tried them reproduce, tagged
# in `pact train --help` and warned about when set (model/cli/). Field -> where it was measured.
EXPERIMENTAL: dict[str, str] = {
    "policy_bins": "docs/journal/model.md, 'A binned policy head'",
    "state_target": "docs/results/transfer.md, 'The fix tried: predicting the next scan'",
    "tokenizer_init": "docs/results/transfer.md, a control for the well-scaled random trunk",
    "action_none_token": "docs/journal/model.md, 'Both robots in every stage, with a no-command token'",
}


@dataclass(frozen=True)
class PactConfig:
    """Everything needed to build a PACT model; the checkpoint and the bundle both store it."""

    # Causal transformer (GPT-style, pre-LN).
    n_layer: int = 12
    n_head: int = 8
    n_embd: int = 128
    context_steps: int = 16  # K: the window holds K (state, action) pairs = 2K tokens
    dropout: float = 0.1
    # "window": the paper's trunk, which re-runs the whole K-step window at every step (positions
    # are absolute within it). "streaming": rotary (relative) positions and causal attention over
    # the last ``attention_window`` tokens at every layer, so a served step computes only its two
    # new tokens per layer against cached keys and values, exactly (model/modeling_pact.py).
    # A config without the key (every checkpoint and bundle written before it existed) means "window".
    trunk: TrunkKind = "window"
    attention_window: int = 0  # streaming: tokens each token attends to, itself included; 0 means 2K

    # State tokenizer.
    observation: Observation = "lidar"
    scan: ScanConfig = field(default_factory=ScanConfig)
    pointnet_point_mlp: tuple[int, ...] = (64, 128, 1024)  # per-point MLP after the 2-D input
    pointnet_head_mlp: tuple[int, ...] = (256,)  # after max-pool, before the final -> n_embd
    beam_stride: int = 1  # keep every beam_stride-th beam inside the tokenizer (1 = all)
    # PointNet's max-pool over the whole scan keeps, per feature, one extreme of the point set: the
    # token says little about where things are (docs/model.md). With S > 1 the kept beams are cut
    # into S equal angular sectors (contiguous beams, from angle_min) and each is pooled on its own;
    # the S pooled vectors, concatenated, go to the head MLP. 1 is the paper's global pool; a config
    # without the key (every checkpoint and bundle written before it existed) means 1.
    pointnet_sectors: int = 1
    # "pointnet": the paper's, one scan per token. "scan_pair": a 1-D convolution over the kept beams
    # of s_{t-1} and s_t stacked as channels (the first scan of a trajectory paired with itself), then
    # flattened, so the token can carry the motion between them: two scans tokenized apart, by
    # PointNet or by the same convolution, do not give a head one step's translation
    # (docs/results/transfer.md). Its exported tokenizer graph takes the pairs [B, 2, beams]; the
    # backbone pairs each robot's scans as they arrive (model/observations.py). A config without
    # the key means "pointnet".
    # "bev" / "bev_pair": the paper's bird's-eye-view tokenizer for a LiDAR. The graph takes raw ranges
    # (pairs for "bev_pair") like the others, draws each scan's returns into a bev_size x bev_size
    # image covering bev_extent_m (sim/bev.py's convention) and runs a ResNet-18 on it, so any
    # scanner resampled onto ``scan`` feeds it and nothing but ranges is ever stored or served.
    lidar_tokenizer: LidarTokenizer = "pointnet"
    scan_pair_widths: tuple[int, ...] = (32, 64, 64, 128)  # conv channels; all but the first halve the beams
    scan_pair_hidden: int = 256  # its MLP's hidden width, between the flattened features and the token
    # How the state tokenizer's convolutions and linear layers start. "pytorch": PyTorch's fan-in
    # uniform default, whose weights (std 1/sqrt(3 fan_in)) are 1/sqrt(6) of a ReLU-preserving
    # init's, so a random scan-pair token barely varies (1e-3 per feature between scans). "he": He
    # (Kaiming) normal for ReLU with zero biases, which keeps the scale through the stack (0.2 per
    # feature); the control for "a pretrained start is only a better-scaled one"
    # (docs/results/transfer.md). Only a model built from scratch reads it; a config without the key
    # means "pytorch".
    tokenizer_init: TokenizerInit = "pytorch"
    image_size: int = 224  # rgb input side
    bev_size: int = 200  # bev tokenizers: the image's side in pixels
    bev_extent_m: float = 15.0  # bev tokenizers: the square it covers, metres, centred on the robot
    resnet_base_width: int = 64  # ResNet-18 stage widths are 1, 2, 4, 8 times this

    # Action tokenizer. Continuous actions are vectors (MuSHR: steering in rad); discrete actions
    # arrive as one-hot vectors of length num_discrete_actions (Habitat: left/right/forward/stop).
    action: ActionKind = "continuous"
    action_dim: int = 1
    num_discrete_actions: int = 4
    action_scale: float = 0.3796  # rad; continuous actions are divided by this before the MLP
    # Continuous actions: a step whose action is NaN ("none sent": a robot commanded otherwise than
    # the model acts, or a log that recorded no commands) gets a learned embedding of its own
    # instead of the MLP's, so "no command" is not read as "steering 0" (driving straight). Off, a
    # NaN action is read as 0, as every model before it was trained. A config without the key: off.
    action_none_token: bool = False
    # Policy output for continuous actions. 0: regress the action with MSE (the paper). N >= 2:
    # classify over N evenly spaced steering angles in [-action_scale, action_scale] and act with
    # the most likely one. The expert picks from 27 such angles and turns left or right at a fork
    # by a goal the policy never sees; regression averages the two into "straight", into the wall.
    policy_bins: int = 0

    # Heads.
    odometry_hidden: tuple[int, ...] = (64, 32)
    # Typical size of one step's pose delta (dx m, dy m, dtheta rad) at 2.5 m/s and 13 Hz: the head
    # predicts in these units and multiplies back, so its output is in metres and radians.
    odometry_scale: tuple[float, float, float] = (0.2, 0.02, 0.1)
    # lidar: the head also registers scan t onto scan t-1 itself (model/registration.py), starting
    # from and anchored to its learned estimate, so its motion is what the scans say wherever they
    # say it, at any rate and on any robot; the served head then takes both scans.
    odometry_registers_scans: bool = False
    map_size: int = 64
    map_extent_m: float = 15.0
    # How the mapping head decodes X(s_t) into the map. "deconv": a linear layer and two transposed
    # convolutions (the paper). "polar": the embedding predicts the free distance along each of
    # mapping_polar_bins directions and a fixed renderer draws it into the grid (free before it,
    # occupied at it, the deconv prior behind it; model/modeling_pact.py, docs/model.md). A config
    # without the key (every checkpoint and bundle written before it existed) means "deconv".
    mapping_decoder: MappingDecoder = "deconv"
    mapping_polar_bins: int = 90
    mapping_range_weight: float = 1.0  # polar: weight of its ranges' NLL against the scan in the training loss
    # polar: the head also reads the newest scan itself (its per-bin nearest return), so each
    # direction's free distance starts from what the scan measured and the embedding corrects it
    # and draws what the scan cannot see; the served head then takes the scan beside X(s_t).
    mapping_reads_scan: bool = False
    # reading the scan: the map also adds the robot's last mapping_memory_scans scans, placed by the
    # odometry head's own deltas, as log-odds (model/scan_memory.py): what the newest scan cannot
    # see, the earlier ones often did. Not learned: a served or evaluated map applies it; 0 is off.
    mapping_memory_scans: int = 0

    # What pretraining's state objective predicts from (X(s_t), X(a_t)). "token": the stop-gradient,
    # layer-normed token of s_{t+1} (the paper). A max-pooled PointNet token barely moves with one
    # step's 0.1-0.3 m of motion, so predicting it never needs the speed (docs/results/transfer.md).
    # "scan": the next scan's ranges at the tokenizer's beams (lidar only), which shift with the
    # motion: predicting them needs the speed and the turn. A config without the key means "token".
    state_target: StateTarget = "token"

    preset: str = "custom"

    @property
    def action_input_dim(self) -> int:
        """Width of the action vector the trunk takes (one-hot width for discrete actions)."""
        return self.action_dim if self.action == "continuous" else self.num_discrete_actions

    @property
    def window_tokens(self) -> int:
        """Tokens a streaming trunk's token attends to (itself included): W."""
        return self.attention_window or 2 * self.context_steps

    @property
    def cache_tokens(self) -> int:
        """Past tokens a streaming trunk keeps per layer for each robot: W - 1."""
        return self.window_tokens - 1

    @property
    def pairs_scans(self) -> bool:
        """Whether the state tokenizer reads (s_{t-1}, s_t) instead of one observation."""
        return self.lidar_tokenizer in PAIRED_TOKENIZERS

    @property
    def num_points(self) -> int:
        """Number of LiDAR points PointNet sees after beam subsampling."""
        return len(range(0, self.scan.num_beams, self.beam_stride))

    def validate(self) -> PactConfig:
        checks = [
            (self.n_layer >= 1, f"n_layer must be >= 1, got {self.n_layer}"),
            (self.n_head >= 1, f"n_head must be >= 1, got {self.n_head}"),
            (
                self.n_embd % max(self.n_head, 1) == 0,
                f"n_embd ({self.n_embd}) must be divisible by n_head ({self.n_head})",
            ),
            (self.context_steps >= 2, f"context_steps (K) must be >= 2, got {self.context_steps}"),
            (0.0 <= self.dropout < 1.0, f"dropout must be in [0, 1), got {self.dropout}"),
            (self.trunk in TRUNK_KINDS, f"trunk must be {'|'.join(TRUNK_KINDS)}, got {self.trunk!r}"),
            (
                self.attention_window == 0 or self.attention_window >= 2,
                f"attention_window must be 0 (2K) or >= 2 tokens, got {self.attention_window}",
            ),
            (
                self.trunk == "window" or (self.n_embd // max(self.n_head, 1)) % 2 == 0,
                f"a streaming trunk's rotary positions need an even head width, got {self.n_embd}/{self.n_head}",
            ),
            (
                self.observation in OBSERVATIONS,
                f"observation must be {'|'.join(OBSERVATIONS)}, got {self.observation!r}",
            ),
            (self.action in ("continuous", "discrete"), f"action must be continuous|discrete, got {self.action!r}"),
            (self.action_dim >= 1, f"action_dim must be >= 1, got {self.action_dim}"),
            (self.num_discrete_actions >= 2, f"num_discrete_actions must be >= 2, got {self.num_discrete_actions}"),
            (self.action_scale > 0, f"action_scale must be > 0, got {self.action_scale}"),
            (
                self.policy_bins == 0
                or (self.policy_bins >= 2 and self.action == "continuous" and self.action_dim == 1),
                f"policy_bins must be 0 or >= 2 with one continuous action, got {self.policy_bins} "
                f"({self.action}, action_dim {self.action_dim})",
            ),
            (len(self.pointnet_point_mlp) >= 1, "pointnet_point_mlp needs at least one layer"),
            (all(w >= 1 for w in self.pointnet_point_mlp + self.pointnet_head_mlp), "PointNet widths must be >= 1"),
            (
                1 <= self.beam_stride <= self.scan.num_beams,
                f"beam_stride must be in [1, num_beams], got {self.beam_stride}",
            ),
            (
                self.pointnet_sectors >= 1 and self.num_points % self.pointnet_sectors == 0,
                f"pointnet_sectors must be >= 1 and divide the {self.num_points} kept beams, "
                f"got {self.pointnet_sectors}",
            ),
            (
                self.map_size % 4 == 0,
                f"map_size must be divisible by 4 (two stride-2 deconvolutions), got {self.map_size}",
            ),
            (
                self.mapping_decoder in MAPPING_DECODERS,
                f"mapping_decoder must be {'|'.join(MAPPING_DECODERS)}, got {self.mapping_decoder!r}",
            ),
            (
                self.lidar_tokenizer in LIDAR_TOKENIZERS,
                f"lidar_tokenizer must be {'|'.join(LIDAR_TOKENIZERS)}, got {self.lidar_tokenizer!r}",
            ),
            (
                self.lidar_tokenizer == "pointnet" or self.observation == "lidar",
                f"lidar_tokenizer {self.lidar_tokenizer} needs lidar observations, got {self.observation!r}",
            ),
            (
                len(self.scan_pair_widths) >= 1 and min(self.scan_pair_widths + (self.scan_pair_hidden,)) >= 1,
                "scan_pair_widths needs at least one layer and every width must be >= 1",
            ),
            (
                self.tokenizer_init in TOKENIZER_INITS,
                f"tokenizer_init must be {'|'.join(TOKENIZER_INITS)}, got {self.tokenizer_init!r}",
            ),
            (
                self.state_target in STATE_TARGETS,
                f"state_target must be {'|'.join(STATE_TARGETS)}, got {self.state_target!r}",
            ),
            (
                self.state_target == "token" or self.observation == "lidar",
                f"state_target scan needs lidar observations, got {self.observation!r}",
            ),
            (self.mapping_polar_bins >= 8, f"mapping_polar_bins must be >= 8, got {self.mapping_polar_bins}"),
            (
                not self.mapping_reads_scan or (self.mapping_decoder == "polar" and self.observation == "lidar"),
                "mapping_reads_scan needs the polar mapping decoder and lidar observations",
            ),
            (
                not self.odometry_registers_scans or self.observation == "lidar",
                "odometry_registers_scans needs lidar observations",
            ),
            (
                self.mapping_memory_scans == 0 or self.mapping_reads_scan,
                "mapping_memory_scans needs mapping_reads_scan (the served map then keeps the scans)",
            ),
            (self.mapping_memory_scans >= 0, f"mapping_memory_scans must be >= 0, got {self.mapping_memory_scans}"),
            (self.mapping_range_weight >= 0, f"mapping_range_weight must be >= 0, got {self.mapping_range_weight}"),
            (
                len(self.odometry_scale) == 3 and all(v > 0 for v in self.odometry_scale),
                f"odometry_scale needs 3 positive values, got {self.odometry_scale}",
            ),
            (self.image_size >= 32 and self.bev_size >= 32, "image_size and bev_size must be >= 32"),
            (self.bev_extent_m > 0, f"bev_extent_m must be > 0, got {self.bev_extent_m}"),
            (self.resnet_base_width >= 1, f"resnet_base_width must be >= 1, got {self.resnet_base_width}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        self.scan.validate()
        return self

    def replace(self, **changes: Any) -> PactConfig:
        """A copy with ``changes`` applied and validated (dataclasses are frozen)."""
        return dataclasses.replace(self, **changes).validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> PactConfig:
        """Build from a dict (a checkpoint's or bundle's config.json); unknown keys are an error."""
        data = {current_name(k): v for k, v in data.items()}
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown config keys: {', '.join(unknown)}")
        if isinstance(data.get("scan"), dict):
            scan_known = {f.name for f in dataclasses.fields(ScanConfig)}
            scan_unknown = sorted(set(data["scan"]) - scan_known)
            if scan_unknown:
                raise ConfigError(f"unknown scan config keys: {', '.join(scan_unknown)}")
            data["scan"] = ScanConfig(**data["scan"])
        tuples = ("pointnet_point_mlp", "pointnet_head_mlp", "scan_pair_widths", "odometry_hidden", "odometry_scale")
        for name in tuples:
            if name in data:
                data[name] = tuple(data[name])
        return cls(**data).validate()

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> PactConfig:
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ConfigError(f"config file not found: {path}") from None
        except json.JSONDecodeError as err:
            raise ConfigError(f"config file {path} is not valid JSON: {err}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"config file {path} must hold a JSON object")
        return cls.from_dict(data)


# The paper's MuSHR model (docs/design.md#the-model-from-the-paper).
PAPER = PactConfig(preset="paper").validate()

# CPU-friendly preset for the default checked-in model, chosen by timing a full training step
# (batch 32, every loss) on a 2-core machine (`pact train bench`; the table is in
# docs/journal/model.md). The tokenizer is
# almost all of the cost (it runs on B*K scans), so: every 4th beam (180 points, 2 deg apart),
# a narrow PointNet (32-64-128, then 128), and K = 8 (0.6 s of history at 13 Hz). The trunk
# keeps the paper's width (128) with 3 layers, the paper's smallest deployed depth.
SMALL = PactConfig(
    n_layer=3,
    n_head=4,
    n_embd=128,
    context_steps=8,
    pointnet_point_mlp=(32, 64, 128),
    pointnet_head_mlp=(128,),
    beam_stride=4,
    preset="small",
).validate()

# CPU preset for the Habitat stand-in (sim/habitat/): first-person RGB and the four discrete
# actions. Habitat's 224x224 frames are scaled down to 64x64 and the ResNet-18 to stage widths
# 16-32-64-128 (base 16): the ResNet is nearly all of a joint training step's cost, and a wider
# base multiplies it (docs/journal/model.md); 64x64 still shows the goal pillar and wall edges a
# few metres out. The trunk is `small`'s
# (3 layers, 128 wide, K = 8). One forward step is 0.25 m and a turn 10 deg, so the odometry
# head's units are those (dy is always 0 for this agent).
RGB_SMALL = PactConfig(
    n_layer=3,
    n_head=4,
    n_embd=128,
    context_steps=8,
    observation="rgb",
    image_size=64,
    resnet_base_width=16,
    action="discrete",
    num_discrete_actions=4,
    odometry_scale=(0.25, 0.05, 0.175),
    preset="rgb_small",
).validate()

PRESETS: dict[str, PactConfig] = {"paper": PAPER, "small": SMALL, "rgb_small": RGB_SMALL}


def preset(name: str, **overrides: Any) -> PactConfig:
    """A named preset with overrides (e.g. ``preset("paper", n_layer=24)``), validated."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; choose one of {', '.join(PRESETS)}")
    return PRESETS[name].replace(**overrides) if overrides else PRESETS[name]
