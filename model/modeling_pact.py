"""PACT, the whole model top to bottom: tokenizers, causal transformer trunk, heads.

The split matters for serving: the state tokenizer sees one observation at a time and shares
nothing across time, so a server tokenizes each scan once and keeps the tokens; the trunk takes
a window of K state tokens and K actions and returns the 2K output embeddings.

Token order in a window: s_0, a_0, s_1, a_1, ... (state token at 2t, action token at 2t+1).
Causal attention means the output at s_t has seen s_0..s_t and a_0..a_{t-1}, never a_t, so the
action slot of the newest step may hold anything (the server puts zeros there).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from model.configuration_pact import PactConfig
from model.registration import ScanRegistration

# ----------------------------------------------------------------------------------------------
# State tokenizers: one observation -> one n_embd token.


def mlp(widths: list[int], *, final_activation: bool = False) -> nn.Sequential:
    """Linear layers of the given widths with ReLU between them."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2 or final_activation:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class LidarTokenizer(nn.Module):
    """What every LiDAR tokenizer shares: which beams it keeps and which of them are returns."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.beam_stride = cfg.beam_stride
        self.range_min = cfg.scan.range_min
        self.range_max = cfg.scan.range_max
        scan = cfg.scan  # the kept beams' directions in the robot frame (x forward, y left)
        angles = scan.angle_min + scan.angle_increment * torch.arange(scan.num_beams, dtype=torch.float64)
        angles = angles[:: cfg.beam_stride]
        self.register_buffer("cos", torch.cos(angles).float(), persistent=False)
        self.register_buffer("sin", torch.sin(angles).float(), persistent=False)

    def returns(self, ranges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ranges [..., num_beams] metres -> (the kept beams over range_max, 0 where not a
        return; which of them are returns). The tokenizers' input, and the scan state target."""
        r = ranges[..., :: self.beam_stride]
        valid = torch.isfinite(r) & (r >= self.range_min) & (r <= self.range_max)
        return torch.where(valid, r, torch.zeros_like(r)) / self.range_max, valid


class PointNetTokenizer(LidarTokenizer):
    """Raw LiDAR ranges -> XY points in the robot frame -> PointNet -> token.

    PointNet without its input/feature transform blocks, so the token keeps the scan's
    orientation. Beams that are not a valid return (REP 117: +inf no return, -inf too close,
    NaN invalid, or outside [range_min, range_max]) do not take part in the max-pool; a scan
    (or, with ``pointnet_sectors`` > 1, an angular sector of it) with no valid return pools to
    zeros. With S sectors the max-pool runs over each sector's contiguous beams on its own and the
    S pooled vectors are concatenated, so the token keeps which direction a feature came from.

    The last point layer's bias and ReLU are applied after the max-pool, which is the same
    function (max_i ReLU(w.h_i + b) = ReLU(max_i w.h_i + b): both are monotonic) and saves
    passes over the [B, N, C] activations, the tokenizer's largest tensor (measured in
    docs/server.md: 0.54-0.69x the time at 4-32 scans per call, bit-identical tokens).
    """

    def __init__(self, cfg: PactConfig):
        super().__init__(cfg)
        self.sectors = cfg.pointnet_sectors
        self.point_mlp = mlp([2, *cfg.pointnet_point_mlp], final_activation=True)
        self.head_mlp = mlp([cfg.pointnet_sectors * cfg.pointnet_point_mlp[-1], *cfg.pointnet_head_mlp, cfg.n_embd])

    def forward(self, ranges: torch.Tensor) -> torch.Tensor:
        """ranges: [B, num_beams] float32 metres -> [B, n_embd]."""
        r, valid = self.returns(ranges)
        b, n = r.shape
        points = torch.stack([r * self.cos, r * self.sin], dim=-1)  # [B, N, 2], x forward, y left
        # Sectors fold into the batch: [B * S, N / S, 2], each row one sector's contiguous beams.
        points, valid = points.view(b * self.sectors, -1, 2), valid.view(b * self.sectors, -1)
        # An invalid beam becomes a copy of its sector's first valid point: a duplicate cannot change a max.
        first = valid.to(torch.int64).argmax(dim=1)
        first_point = torch.gather(points, 1, first.view(-1, 1, 1).expand(-1, 1, 2))
        points = torch.where(valid.unsqueeze(-1), points, first_point)
        last = self.point_mlp[-2]  # the final Linear (its ReLU follows)
        features = self.point_mlp[:-2](points) @ last.weight.T  # [B * S, N / S, C] before bias and ReLU
        pooled = F.relu(features.amax(dim=1) + last.bias)
        pooled = pooled * valid.any(dim=1, keepdim=True).to(pooled.dtype)
        return self.head_mlp(pooled.view(b, -1))  # [B, S * C], sector by sector


class ScanPairTokenizer(LidarTokenizer):
    """(s_{t-1}, s_t) -> token: the two scans' kept beams and return masks as 4 channels of a 1-D
    convolution along the beams, flattened and mapped to n_embd by an MLP.

    Early fusion is the point: a convolution that sees both scans at each beam reads how far the
    walls moved there, which a head comparing two separately pooled tokens cannot (a probe of
    speed from token pairs: R^2 below 0 for PointNet and for this convolution on one scan,
    0.4-0.65 for the pair; docs/results/transfer.md). Flattening, instead of pooling, keeps where
    each feature is. A scan covering the full circle is padded circularly, so the beams at
    -pi and +pi are neighbours.
    """

    def __init__(self, cfg: PactConfig):
        super().__init__(cfg)
        scan = cfg.scan
        full_circle = abs(scan.num_beams * scan.angle_increment - 2 * math.pi) < scan.angle_increment / 2
        layers: list[nn.Module] = []
        channels, beams = 4, cfg.num_points
        for i, width in enumerate(cfg.scan_pair_widths):
            stride = 1 if i == 0 else 2
            padding_mode = "circular" if full_circle else "zeros"
            layers += [nn.Conv1d(channels, width, 5, stride, 2, padding_mode=padding_mode), nn.ReLU()]
            channels, beams = width, (beams - 1) // stride + 1
        self.conv = nn.Sequential(*layers)
        self.head_mlp = mlp([channels * beams, cfg.scan_pair_hidden, cfg.n_embd])

    def forward(self, pairs: torch.Tensor) -> torch.Tensor:
        """pairs: [B, 2, num_beams] float32 metres, (s_{t-1}, s_t) -> [B, n_embd]."""
        r, valid = self.returns(pairs)
        return self.head_mlp(self.conv(torch.cat([r, valid.to(r.dtype)], dim=1)).flatten(1))


class BasicBlock(nn.Module):
    """ResNet basic block: two 3x3 convolutions with a residual connection."""

    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.shortcut = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x))


class ResNet18Tokenizer(nn.Module):
    """ResNet-18 (BasicBlock, [2, 2, 2, 2]) trained from scratch, global pool -> token.

    Used for bird's-eye-view LiDAR images (:class:`BevTokenizer`, 1 or 2 channels) and
    first-person RGB (:class:`RgbTokenizer`, 3 channels); images are float in [0, 1], NCHW.
    """

    def __init__(self, cfg: PactConfig, in_channels: int):
        super().__init__()
        w = cfg.resnet_base_width
        self.stem = nn.Sequential(
            nn.Conv2d(in_channels, w, 7, 2, 3, bias=False), nn.BatchNorm2d(w), nn.ReLU(), nn.MaxPool2d(3, 2, 1)
        )
        stages, c_in = [], w
        for i, c_out in enumerate([w, 2 * w, 4 * w, 8 * w]):
            stride = 1 if i == 0 else 2
            stages += [BasicBlock(c_in, c_out, stride), BasicBlock(c_out, c_out, 1)]
            c_in = c_out
        self.stages = nn.Sequential(*stages)
        self.proj = nn.Linear(c_in, cfg.n_embd)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: [B, C, H, W] in [0, 1] -> [B, n_embd]."""
        x = self.stages(self.stem(images))
        return self.proj(x.mean(dim=(2, 3)))


class RgbTokenizer(nn.Module):
    """First-person camera frames as a server decodes them -> ResNet-18 token.

    Takes [B, H, W, 3] RGB, uint8 or float, 0..255 (HWC, what PNG/JPEG decoding gives) and makes
    the [0, 1] NCHW tensor itself, as the PointNet tokenizer turns raw ranges into points: the
    exported graph then takes the decoded frame (float32 HWC 0..255) and nothing is converted
    twice or differently between training and serving.
    """

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.resnet = ResNet18Tokenizer(cfg, in_channels=3)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """images: [B, H, W, 3] 0..255 -> [B, n_embd]."""
        # contiguous: the permuted frame is channels-last in memory, and oneDNN (torch 2.13 CPU)
        # then runs the whole ResNet channels-last, whose 1x1 stride-2 shortcut convolution's
        # backward corrupts the heap on one thread (measured on an AVX2-only EPYC). A free no-op in ONNX.
        return self.resnet(images.permute(0, 3, 1, 2).contiguous().float() / 255.0)


class BevTokenizer(LidarTokenizer):
    """Raw LiDAR ranges -> bird's-eye-view hit image(s), drawn inside the graph -> ResNet-18 -> token.

    The paper's BEV tokenizer, for a 2D LiDAR: pixel (r, c) of a ``bev_size`` square covering
    ``bev_extent_m`` is 1 where a kept beam's return lands in it (sim/bev.py's convention: rows
    along +x forward, columns along +y left). Drawing it here, not in the data, keeps ranges the
    only thing a dataset stores and a robot sends, as for every other LiDAR tokenizer, and lets a
    scan of any scanner (resampled onto ``cfg.scan``) in. With ``bev_pair`` the input is
    (s_{t-1}, s_t) and the two images are the ResNet's two channels: early fusion, as in
    :class:`ScanPairTokenizer`, so its convolutions see how far each wall moved.
    """

    def __init__(self, cfg: PactConfig):
        super().__init__(cfg)
        self.size = cfg.bev_size
        self.pixel_m = cfg.bev_extent_m / cfg.bev_size
        self.half_extent_m = cfg.bev_extent_m / 2
        self.resnet = ResNet18Tokenizer(cfg, in_channels=2 if cfg.pairs_scans else 1)

    def images(self, ranges: torch.Tensor) -> torch.Tensor:
        """ranges [B, num_beams] or pairs [B, 2, num_beams] metres -> hit images [B, C, size, size]
        (C = 1 or 2), 1.0 where a return lands and 0.0 elsewhere."""
        r, valid = self.returns(ranges if ranges.dim() == 3 else ranges.unsqueeze(1))
        r = r * self.range_max  # returns() scales by range_max; metres again
        row = torch.floor((r * self.cos + self.half_extent_m) / self.pixel_m)
        col = torch.floor((r * self.sin + self.half_extent_m) / self.pixel_m)
        inside = valid & (row >= 0) & (row < self.size) & (col >= 0) & (col < self.size)
        cells = self.size * self.size
        index = torch.where(inside, row * self.size + col, torch.full_like(row, cells)).long()  # cells: a spare one
        b, c, n = index.shape
        hits = torch.zeros(b * c, cells + 1, dtype=r.dtype, device=r.device)
        hits = hits.scatter(1, index.view(b * c, n), torch.ones_like(r).view(b * c, n))
        return hits[:, :cells].view(b, c, self.size, self.size)

    def forward(self, ranges: torch.Tensor) -> torch.Tensor:
        """ranges: [B, num_beams], or [B, 2, num_beams] pairs for bev_pair, metres -> [B, n_embd]."""
        return self.resnet(self.images(ranges))


def build_state_tokenizer(cfg: PactConfig) -> nn.Module:
    if cfg.observation == "rgb":
        return RgbTokenizer(cfg)
    return {
        "pointnet": PointNetTokenizer,
        "scan_pair": ScanPairTokenizer,
        "bev": BevTokenizer,
        "bev_pair": BevTokenizer,
    }[cfg.lidar_tokenizer](cfg)


class ActionTokenizer(nn.Module):
    """Continuous action -> 2-layer MLP; discrete action (one-hot) -> linear embedding.

    A continuous action that is NaN means none was sent (``PactConfig.action_none_token``): with
    the token it embeds as a learned vector of its own, without it as the action 0."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.scale = cfg.action_scale if cfg.action == "continuous" else 1.0
        if cfg.action == "continuous":
            self.net = nn.Sequential(
                nn.Linear(cfg.action_dim, cfg.n_embd), nn.ReLU(), nn.Linear(cfg.n_embd, cfg.n_embd)
            )
        else:
            self.net = nn.Linear(cfg.num_discrete_actions, cfg.n_embd, bias=False)
        self.continuous = cfg.action == "continuous"
        self.none = nn.Parameter(torch.zeros(cfg.n_embd)) if self.continuous and cfg.action_none_token else None

    def forward(self, actions: torch.Tensor) -> torch.Tensor:
        """actions: [..., action_input_dim] (NaN: none sent) -> [..., n_embd]."""
        if not self.continuous:
            return self.net(actions / self.scale)
        missing = torch.isnan(actions)
        embedded = self.net(torch.where(missing, torch.zeros_like(actions), actions) / self.scale)
        if self.none is None:
            return embedded
        return torch.where(missing.any(-1, keepdim=True), self.none.to(embedded.dtype), embedded)


# ----------------------------------------------------------------------------------------------
# Causal transformer trunk.


class CausalSelfAttention(nn.Module):
    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.n_head = cfg.n_head
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.dropout = cfg.dropout
        self.resid_dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, need_weights: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
        b, t, c = x.shape
        q, k, v = self.qkv(x).split(c, dim=2)
        q, k, v = (z.view(b, t, self.n_head, c // self.n_head).transpose(1, 2) for z in (q, k, v))
        weights = None
        if need_weights:  # explicit path for attention maps; same math as SDPA
            scores = (q @ k.transpose(-2, -1)) / math.sqrt(q.size(-1))
            mask = torch.ones(t, t, dtype=torch.bool, device=x.device).tril()
            weights = scores.masked_fill(~mask, float("-inf")).softmax(dim=-1)
            y = weights @ v
        else:
            p = self.dropout if self.training else 0.0
            y = F.scaled_dot_product_attention(q, k, v, dropout_p=p, is_causal=True)
        y = y.transpose(1, 2).contiguous().view(b, t, c)
        return self.resid_dropout(self.proj(y)), weights


class Block(nn.Module):
    """Pre-LN transformer block: x + attn(ln(x)), then x + mlp(ln(x)).

    ``attention`` is the window trunk's CausalSelfAttention unless given (the streaming trunk
    passes its StreamingAttention); extra arguments go to it, and its second output (attention
    weights, or the new keys and values) comes back beside the block's output."""

    def __init__(self, cfg: PactConfig, attention: nn.Module | None = None):
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd)
        self.attn = attention or CausalSelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = nn.Sequential(
            nn.Linear(cfg.n_embd, 4 * cfg.n_embd),
            nn.GELU(),
            nn.Linear(4 * cfg.n_embd, cfg.n_embd),
            nn.Dropout(cfg.dropout),
        )

    def forward(self, x: torch.Tensor, *attention_args: Any) -> tuple[torch.Tensor, Any]:
        a, extra = self.attn(self.ln_1(x), *attention_args)
        x = x + a
        return x + self.mlp(self.ln_2(x)), extra


class PactTrunk(nn.Module):
    """State tokens + actions of a window -> output embeddings of its 2T interleaved tokens.

    Embeddings: token + learned global position (0..2K-1) + learned local timestep (0..K-1).
    Positions are absolute within the window, so a window shorter than K must start at
    position 0 (the server pads at the end, which causality makes harmless).
    """

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.cfg = cfg
        self.action_tokenizer = ActionTokenizer(cfg)
        self.global_pos = nn.Embedding(2 * cfg.context_steps, cfg.n_embd)
        self.local_step = nn.Embedding(cfg.context_steps, cfg.n_embd)
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd)

    def forward(
        self, state_tokens: torch.Tensor, actions: torch.Tensor, need_weights: bool = False
    ) -> torch.Tensor | tuple[torch.Tensor, list[torch.Tensor]]:
        """state_tokens [B, T, D], actions [B, T, A] with T <= K -> embeddings [B, 2T, D].

        With ``need_weights`` also returns each layer's attention weights [B, H, 2T, 2T].
        """
        b, t, d = state_tokens.shape
        action_tokens = self.action_tokenizer(actions)
        x = torch.stack([state_tokens, action_tokens], dim=2).reshape(b, 2 * t, d)
        positions = torch.arange(2 * t, device=x.device)
        x = self.drop(x + self.global_pos(positions) + self.local_step(positions // 2))
        maps = []
        for block in self.blocks:
            x, weights = block(x, need_weights)
            if need_weights:
                maps.append(weights)
        x = self.ln_f(x)
        return (x, maps) if need_weights else x


# ----------------------------------------------------------------------------------------------
# Streaming trunk: the same blocks, with relative positions and a sliding attention window, so
# what a step computed never changes and a server keeps it as a key/value cache.

# Rotary positions repeat every ROTARY_PERIOD tokens exactly: every frequency is a whole number
# of turns per period, and angles are computed from (position x turns) mod period in integers.
# A cache's positions can then wrap (2^16 tokens = 42 minutes at 13 Hz) without the float32
# angle error of a position that grows without bound; only differences below W ever matter.
ROTARY_PERIOD = 2**16


def rotary_turns(head_width: int) -> torch.Tensor:
    """Integer turns per period of each channel pair: the usual 10000^(-i / (hd / 2)) radians
    per token rounded to a whole number of turns in ROTARY_PERIOD tokens (int64 [hd / 2])."""
    half = head_width // 2
    per_token = 10000.0 ** (-torch.arange(half, dtype=torch.float64) / half)
    return (per_token * ROTARY_PERIOD / (2 * math.pi)).round().clamp(min=1).long()


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Turn each (first half, second half) channel pair of ``x`` [B, H, N, hd] by the angles
    whose ``cos``, ``sin`` are [B, 1, N, hd / 2]: then q . k depends on positions only through
    their difference (rotary position embedding)."""
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


class StreamingAttention(nn.Module):
    """Causal self-attention of N new tokens over M cached ones and themselves, each query
    seeing the last W valid tokens (itself included). ``StreamingTrunk.run`` gives every layer
    the same additive mask and rotary angles, computed once per call; the cache holds keys
    already rotated, so a step rotates only its new tokens."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.n_head, self.head_width, self.n_embd = cfg.n_head, cfg.n_embd // cfg.n_head, cfg.n_embd
        self.qkv = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)
        self.proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.attn_dropout = nn.Dropout(cfg.dropout)
        self.resid_dropout = nn.Dropout(cfg.dropout)

    def forward(
        self, x: torch.Tensor, past_k: torch.Tensor, past_v: torch.Tensor, bias: torch.Tensor, cos_sin: tuple
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        """x [B, N, C]; past_k (rotated), past_v [B, H, M, hd]; bias [B, 1, N, M + N] (0 or -inf);
        cos_sin: the new tokens' rotary angles -> (output [B, N, C], (new keys rotated, new
        values) [B, H, N, hd])."""
        h, hd = self.n_head, self.head_width
        # Sizes from the config, not from x.shape, and q and k rotated in one go: a served step
        # is a few thousand small ONNX nodes, whose count sets its time at a handful of robots.
        qkv = self.qkv(x).unflatten(-1, (3 * h, hd)).transpose(1, 2)  # [B, 3H, N, hd]
        qk, v = rotate(qkv[:, : 2 * h], *cos_sin), qkv[:, 2 * h :]
        q, k = qk[:, :h], qk[:, h:]
        keys, values = torch.cat([past_k, k], dim=2), torch.cat([past_v, v], dim=2)
        scores = q @ keys.transpose(-2, -1) * (1.0 / math.sqrt(hd))
        y = self.attn_dropout((scores + bias).softmax(dim=-1)) @ values
        y = y.transpose(1, 2).flatten(2)
        return self.resid_dropout(self.proj(y)), (k, v)


Cache = tuple[torch.Tensor, torch.Tensor, torch.Tensor]  # (kv, mask, position): see StreamingTrunk


class StreamingTrunk(nn.Module):
    """The trunk with an exact key/value cache (``cfg.trunk == "streaming"``).

    One token sequence per robot, s_0, a_0, s_1, a_1, ... with no window boundary: every token
    attends to the last W valid tokens at every layer, and its position enters only through
    rotary, relative offsets (plus a learned state/action type embedding). A token's embedding
    is therefore final once computed, and a step computes only its new tokens against the cache
    of the last M = W - 1 tokens, a ``Cache``: ``kv`` [B, L, 2, H, M, hd] (rotated keys, values),
    ``mask`` [B, M] (1 where a slot holds a token), ``position`` [B] (the next token's position
    mod ROTARY_PERIOD, a whole number in float32). All zeros is the empty cache.

    ``forward`` is the window trunk's call (training, evaluation: a segment of whole steps, after
    an optional cache of what came before it); ``step`` is the served call (each step's action
    before it, then its scan).
    """

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.cfg = cfg
        self.cache_tokens, self.window = cfg.cache_tokens, cfg.window_tokens
        self.action_tokenizer = ActionTokenizer(cfg)
        self.token_type = nn.Embedding(2, cfg.n_embd)  # 0: state token, 1: action token
        self.drop = nn.Dropout(cfg.dropout)
        self.blocks = nn.ModuleList(Block(cfg, StreamingAttention(cfg)) for _ in range(cfg.n_layer))
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.register_buffer("turns", rotary_turns(cfg.n_embd // cfg.n_head), persistent=False)

    def empty_cache(self, batch: int, device: torch.device | None = None) -> Cache:
        cfg = self.cfg
        shape = (batch, cfg.n_layer, 2, cfg.n_head, self.cache_tokens, cfg.n_embd // cfg.n_head)
        zeros = torch.zeros(shape, device=device)
        return zeros, torch.zeros(batch, self.cache_tokens, device=device), torch.zeros(batch, device=device)

    def run(self, x: torch.Tensor, valid: torch.Tensor, cache: Cache) -> tuple[torch.Tensor, Cache]:
        """New tokens x [B, N, D] (``valid`` [B, N] bool) after ``cache`` -> (their embeddings
        [B, N, D], the cache after them)."""
        kv, mask, position = cache
        m, n = self.cache_tokens, x.shape[1]
        key_valid = torch.cat([mask > 0.5, valid], dim=1)
        # What every layer shares: which keys each query sees (the last W valid tokens, and
        # always itself, so an invalid token, the missing action before an episode's first scan,
        # gives a finite output that no valid token reads) and the new tokens' rotary angles.
        slots = torch.arange(m + n, device=x.device)
        query_slot, key_slot = slots[m:, None], slots[None, :]
        band = (key_slot <= query_slot) & (key_slot > query_slot - self.window)
        allowed = (band & key_valid[:, None, None, :]) | (key_slot == query_slot)
        bias = torch.zeros(allowed.shape, dtype=x.dtype, device=x.device).masked_fill(~allowed, float("-inf"))
        positions = position.long()[:, None] + slots[None, m:]  # [B, N]
        turns = (positions[..., None] * self.turns) % ROTARY_PERIOD  # exact in int64
        angles = (turns.to(x.dtype) * (2 * math.pi / ROTARY_PERIOD))[:, None]  # [B, 1, N, hd / 2]
        cos_sin = (angles.cos(), angles.sin())
        h, new = self.drop(x), []
        for i, block in enumerate(self.blocks):
            h, (k, v) = block(h, kv[:, i, 0], kv[:, i, 1], bias, cos_sin)
            new.append(torch.stack([k, v], dim=1))
        kv = torch.cat([kv, torch.stack(new, dim=1)], dim=-2)[..., -m:, :]
        next_position = ((position.long() + n) % ROTARY_PERIOD).to(position.dtype)
        return self.ln_f(h), (kv, key_valid[:, -m:].to(mask.dtype), next_position)

    def _types(self, x: torch.Tensor, kind: int) -> torch.Tensor:
        return x + self.token_type.weight[kind]

    def forward(
        self,
        state_tokens: torch.Tensor,
        actions: torch.Tensor,
        cache: Cache | None = None,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """state_tokens [B, T, D], actions [B, T, A] (a_t after s_t) -> embeddings [B, 2T, D],
        s_0, a_0, ... as the window trunk lays them out. ``cache``: what came before (default
        empty: an episode's start); ``valid`` [B, T] bool marks steps that exist (default all)."""
        return self.encode(state_tokens, actions, cache, valid)[0]

    def encode(
        self,
        state_tokens: torch.Tensor,
        actions: torch.Tensor,
        cache: Cache | None = None,
        valid: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, Cache]:
        """``forward`` that also returns the cache after the segment (to carry into the next)."""
        b, t, d = state_tokens.shape
        x = torch.stack([self._types(state_tokens, 0), self._types(self.action_tokenizer(actions), 1)], dim=2)
        ok = torch.ones(b, t, dtype=torch.bool, device=x.device) if valid is None else valid
        cache = cache if cache is not None else self.empty_cache(b, x.device)
        return self.run(x.reshape(b, 2 * t, d), ok.repeat_interleave(2, dim=1), cache)

    def step(
        self, state_tokens: torch.Tensor, prev_actions: torch.Tensor, *cache: torch.Tensor
    ) -> tuple[torch.Tensor, ...]:
        """T new steps of each robot, each its previous action a_{t-1} then its scan's token s_t:
        state_tokens [B, T, D], prev_actions [B, T, A], then the cache's three tensors ->
        X(s_t) [B, T, D], X(a_{t-1}) [B, T, D] and the new cache's three. The first step's
        a_{t-1} counts only when the cache holds a token (an empty cache: the episode's first
        scan, with no action before it)."""
        b, t, d = state_tokens.shape
        x = torch.stack([self._types(self.action_tokenizer(prev_actions), 1), self._types(state_tokens, 0)], dim=2)
        mask = cache[1]
        valid = torch.cat([mask[:, -1:] > 0.5, torch.ones(b, 2 * t - 1, dtype=torch.bool, device=x.device)], dim=1)
        out, new_cache = self.run(x.reshape(b, 2 * t, d), valid, tuple(cache))
        return out[:, 1::2], out[:, 0::2], *new_cache


def build_trunk(cfg: PactConfig) -> nn.Module:
    return StreamingTrunk(cfg) if cfg.trunk == "streaming" else PactTrunk(cfg)


# ----------------------------------------------------------------------------------------------
# Heads: small networks on the trunk's output embeddings.


class PolicyHead(nn.Module):
    """h_a(X(s_t)) -> a_t. Discrete actions: logits. Continuous: the action vector, either
    regressed or (``cfg.policy_bins`` > 0) the angle of the most likely steering bin, so every
    consumer (evaluation, export, the policy worker) gets an action either way; training reads
    ``logits`` for the bins' cross-entropy."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.scale = cfg.action_scale if cfg.action == "continuous" else 1.0
        self.bins = cfg.policy_bins
        self.net = mlp([cfg.n_embd, cfg.n_embd, self.bins or cfg.action_input_dim])
        if self.bins:
            values = torch.linspace(-cfg.action_scale, cfg.action_scale, self.bins)
            self.register_buffer("bin_values", values, persistent=False)

    def logits(self, state_embedding: torch.Tensor) -> torch.Tensor:
        return self.net(state_embedding)

    def bin_index(self, actions: torch.Tensor) -> torch.Tensor:
        """[..., 1] actions (rad) -> [...] index of the nearest steering bin (the training label)."""
        position = (actions[..., 0] / self.scale + 1) * (self.bins - 1) / 2
        return position.round().clamp(0, self.bins - 1).long()

    def forward(self, state_embedding: torch.Tensor) -> torch.Tensor:
        out = self.net(state_embedding)
        if self.bins:
            return self.bin_values[out.argmax(-1)].unsqueeze(-1)
        return out * self.scale


class StateHead(nn.Module):
    """h_s(X(s_t), X(a_t)) -> a prediction of s_{t+1} (pretraining's dynamics objective): its
    token, or with ``state_target: scan`` its ranges at the tokenizer's beams, over range_max."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        out = cfg.num_points if cfg.state_target == "scan" else cfg.n_embd
        self.net = mlp([2 * cfg.n_embd, cfg.n_embd, out])

    def forward(self, state_embedding: torch.Tensor, action_embedding: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([state_embedding, action_embedding], dim=-1))


class OdometryHead(nn.Module):
    """MLP [64, 32, 3] on (X(s_{t-1}), X(a_{t-1}), X(s_t)) -> (dx, dy, dtheta) of s_t in the
    robot frame of s_{t-1}; integrating the deltas gives odometry.

    With ``odometry_registers_scans`` that estimate is a prior: the head also takes scans t-1 and
    t (model layout) and returns the pose that lays one on the other, pulled towards the prior with
    a learned precision (``model.registration``). An MLP on embeddings learns its training data's
    motion at its rate; a registration measures the motion in front of it."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.net = mlp([3 * cfg.n_embd, *cfg.odometry_hidden, 3])
        self.register_buffer("scale", torch.tensor(cfg.odometry_scale, dtype=torch.float32), persistent=False)
        self.reads_scan = cfg.odometry_registers_scans
        if self.reads_scan:
            scan = cfg.scan
            self.registration = ScanRegistration(scan.num_beams, scan.angle_min, scan.angle_increment, scan.range_min)
            # log of the prior's precision (1/m^2, 1/m^2, 1/rad^2) against one matched point's
            # squared metres: a few hundredths of a point's worth at the start, so the scans decide
            # wherever they constrain the motion at all (4 points' worth biased every rate but the
            # prior's own; docs/journal/model.md).
            self.log_precision = nn.Parameter(torch.full((3,), math.log(0.03)))

    def prior(self, prev_state: torch.Tensor, prev_action: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Three [B, D] embeddings -> [B, 3] the MLP's pose delta in metres and radians."""
        return self.net(torch.cat([prev_state, prev_action, state], dim=-1)) * self.scale

    def forward(
        self,
        prev_state: torch.Tensor,
        prev_action: torch.Tensor,
        state: torch.Tensor,
        prev_scan: torch.Tensor | None = None,
        scan: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Three [B, D] embeddings (and, registering, scans t-1 and t [B, num_beams]) -> [B, 3]
        pose delta in metres and radians."""
        prior = self.prior(prev_state, prev_action, state)
        if not self.reads_scan:
            return prior
        if prev_scan is None or scan is None:
            raise ValueError("this odometry head registers the scans: pass scans t-1 and t")
        return self.registration(prev_scan, scan, prior, self.log_precision.exp())


class MappingHead(nn.Module):
    """X(s_t) -> logits of the 64x64 local occupancy (15x15 m, robot-centred, heading-aligned):
    a linear layer to a 16x16 feature map, then two stride-2 transposed convolutions."""

    reads_scan = False  # its only input is X(s_t)

    def __init__(self, cfg: PactConfig, channels: int = 32):
        super().__init__()
        self.side = cfg.map_size // 4
        self.channels = channels
        self.fc = nn.Linear(cfg.n_embd, channels * self.side * self.side)
        self.deconv1 = nn.ConvTranspose2d(channels, channels // 2, 4, stride=2, padding=1)
        self.deconv2 = nn.ConvTranspose2d(channels // 2, 1, 4, stride=2, padding=1)

    def forward(self, state_embedding: torch.Tensor) -> torch.Tensor:
        """[B, D] -> occupancy logits [B, map_size, map_size] (sigmoid gives probabilities)."""
        x = F.relu(self.fc(state_embedding)).view(-1, self.channels, self.side, self.side)
        x = F.relu(self.deconv1(x))
        return self.deconv2(x).squeeze(1)


def beams_crossing_cells(scan, size: int, extent: float, most: int = 16) -> tuple[torch.Tensor, ...]:
    """For each local-map cell, the beams of ``scan`` that cross its square and where they enter
    and leave it (m), padded to the same count (at most ``most``, spread evenly over the beams of a
    cell near the robot, which every beam crosses): (beam index [S*S, P], with ``num_beams`` for
    padding; enter [S*S, P]; leave [S*S, P]). What ``sim.localmap.scan_cells`` rasterizes, as a
    table a gather reads."""
    res = extent / size
    angles = scan.angle_min + scan.angle_increment * torch.arange(scan.num_beams, dtype=torch.float64)
    c, s = torch.cos(angles), torch.sin(angles)
    edge = torch.arange(size + 1, dtype=torch.float64) * res - extent / 2
    x0, x1 = edge[:-1, None, None], edge[1:, None, None]  # rows along +x
    y0, y1 = edge[None, :-1, None], edge[None, 1:, None]  # columns along +y
    inv_c = torch.where(c.abs() > 1e-12, 1 / c, torch.full_like(c, 1e12))
    inv_s = torch.where(s.abs() > 1e-12, 1 / s, torch.full_like(s, 1e12))
    tx0, tx1, ty0, ty1 = x0 * inv_c, x1 * inv_c, y0 * inv_s, y1 * inv_s  # the slabs' crossings [S, S, beams]
    enter = torch.maximum(torch.minimum(tx0, tx1), torch.minimum(ty0, ty1)).clamp(min=0).view(size * size, -1)
    leave = torch.minimum(torch.maximum(tx0, tx1), torch.maximum(ty0, ty1)).view(size * size, -1)
    crosses = leave > enter
    count = crosses.sum(-1, keepdim=True)
    width = min(most, int(count.max()))
    k = torch.arange(width)
    rank = torch.where(count > width, (k * (count - 1) / max(width - 1, 1)).round().long(), k)  # which crossing beams
    beam = torch.searchsorted(crosses.long().cumsum(-1), (rank + 1).contiguous())  # the rank-th crossing beam
    used = k < count
    beam = torch.where(used, beam, torch.full_like(beam, scan.num_beams))
    safe = beam.clamp(max=scan.num_beams - 1)
    near = torch.where(used, enter.gather(1, safe), 0.0).float()
    far = torch.where(used, leave.gather(1, safe), 0.0).float()
    return beam, near, far


class PolarMappingHead(nn.Module):
    """X(s_t) -> the same 64x64 occupancy logits, drawn from a predicted scan instead of decoded.

    A deconv head must learn, from one global vector, the free-space polygon a scan sweeps out,
    which it barely does (docs/model.md). Here an MLP predicts, along each of N directions (angle
    bins; theta_k = -pi + k 2pi/N, the scan's convention), the distance R_k to the first obstacle
    as a logistic distribution (location r_k, scale s_k), and a deconv head a prior for what the
    scan cannot see. A fixed renderer draws each cell from the distances of its square's near and
    far edges along its direction, d -/+ e (e = res/2 (|cos| + |sin|) of the direction), and its bin
    position (precomputed, so no atan2 at run time) as the expected zone the cell falls in, so that
    the cell a return lies in is occupied, as the labels say (sim/localmap.py):

        r, s    = linear interpolation of r_k, s_k between the cell's two neighbouring bins
        w_free  = P(R > d + e)     = sigmoid((r - d - e) / s)      the beam crosses the whole cell
        w_back  = P(R < d - e - h) = sigmoid((d - e - h - r) / s)  more than h = 1 cell behind it
        logits  = w_free * l_free + (1 - w_free - w_back) * l_hit + w_back * prior

    with learned scalars l_free, l_hit. Training fits (r_k, s_k) to the scan itself (``range_loss``:
    the logistic negative log-likelihood of each bin's nearest return) besides the map BCE: the BCE
    alone hardly moves r, since only cells within a few s of it give a gradient (measured in
    docs/model.md). The scale is what the NLL learns as the range's uncertainty, so a direction the
    embedding cannot place draws a soft edge rather than a confident wrong one. r = cap *
    sigmoid(z), cap = the map's half-diagonal: "no return" (free to the edge) is r near the cap.

    With ``mapping_reads_scan`` the MLP also reads the newest scan's per-bin nearest return (and
    whether the bin has one), and z is added to that return's logit: r starts at what the scan
    measured, so the embedding only learns corrections and the prior behind the returns. One
    vector cannot carry 180 ranges to a tenth of a metre; the scan itself can (docs/model.md).
    Reading the scan, the head also adds a learned logit to each cell a return lies in and another
    to each cell a beam crosses whole (``scan_cells``): 2° bins and a scale of at least half a cell
    cannot place a wall's cell as exactly as the scan does, and the labels call that cell occupied.
    """

    init_range_m = 3.0  # r starts here; s starts at 1 m and stays above half a cell
    init_cell_logit = 2.0  # what the scan's own cells add at first (+ a return's, - a crossed one's)

    def __init__(self, cfg: PactConfig):
        super().__init__()
        n, size, extent = cfg.mapping_polar_bins, cfg.map_size, cfg.map_extent_m
        res = extent / size
        self.bins, self.size, self.back, self.min_scale = n, size, res, res / 2
        self.cap = extent / 2 * math.sqrt(2)
        self.range_offset = math.log(self.init_range_m / (self.cap - self.init_range_m))  # logit(init / cap)
        self.scale_offset = math.log(math.expm1(1.0 - self.min_scale))  # softplus^-1(1 m - min_scale)
        self.reads_scan = cfg.mapping_reads_scan
        self.ranges = mlp([cfg.n_embd + (2 * n if self.reads_scan else 0), 2 * cfg.n_embd, 2 * n])
        self.prior = MappingHead(cfg)
        self.free_logit = nn.Parameter(torch.tensor(-2.0))
        self.hit_logit = nn.Parameter(torch.tensor(2.0))
        # Cell centres in the robot frame (sim/localmap.py): rows along +x, columns along +y.
        centre = (torch.arange(size, dtype=torch.float64) + 0.5) * res - extent / 2
        x, y = centre[:, None].expand(size, size), centre[None, :].expand(size, size)
        position = (torch.atan2(y, x) + math.pi) * n / (2 * math.pi)  # in bins, [0, n]
        lower, upper_weight = position.floor(), (position - position.floor()).flatten()
        distance, half_extent = torch.hypot(x, y), res / 2 * (x.abs() + y.abs()) / torch.hypot(x, y)
        self.register_buffer("near", (distance - half_extent).float(), persistent=False)
        self.register_buffer("far", (distance + half_extent).float(), persistent=False)
        # Linear interpolation between each cell's two neighbouring bins as one [N, S*S] matrix:
        # column c holds 1 - w at bin floor(position) and w at the next bin (mod N). A matrix
        # product draws all cells at once; served, two gathers and a lerp per input took 4x as long.
        cells = torch.arange(size * size)
        interpolation = torch.zeros(n, size * size, dtype=torch.float64)
        interpolation.index_put_((lower.long().flatten() % n, cells), 1 - upper_weight, accumulate=True)
        interpolation.index_put_(((lower.long().flatten() + 1) % n, cells), upper_weight, accumulate=True)
        self.register_buffer("interpolation", interpolation.float(), persistent=False)
        # Each beam's nearest bin, for the scan's own per-bin free distance, as each bin's beams in
        # a padded index list (the padding points at an appended "says nothing" column): the
        # per-bin nearest return is then a gather and a min, which ONNX opset 17 has (no scatter-min).
        scan = cfg.scan
        beams = scan.angle_min + scan.angle_increment * torch.arange(scan.num_beams, dtype=torch.float64)
        beam_bin = ((beams + math.pi) * n / (2 * math.pi)).round().long() % n
        counts = torch.bincount(beam_bin, minlength=n)
        bin_beams = torch.full((n, max(int(counts.max()), 1)), scan.num_beams, dtype=torch.long)
        for k in torch.nonzero(counts).flatten().tolist():
            members = torch.nonzero(beam_bin == k).flatten()
            bin_beams[k, : len(members)] = members
        self.register_buffer("bin_beams", bin_beams, persistent=False)
        self.range_min, self.range_max = scan.range_min, scan.range_max
        if self.reads_scan:  # the scan's own cells, as sim.localmap.scan_cells draws them
            index, near, far = beams_crossing_cells(scan, size, extent)
            self.register_buffer("cell_beams", index, persistent=False)
            self.register_buffer("cell_enter", near, persistent=False)
            self.register_buffer("cell_leave", far, persistent=False)
            self.cell_hit_logit = nn.Parameter(torch.tensor(self.init_cell_logit))
            self.cell_free_logit = nn.Parameter(torch.tensor(-self.init_cell_logit))

    def free_range(
        self, state_embedding: torch.Tensor, ranges: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, D] (and, reading the scan, its raw ranges [B, num_beams]) -> location r and scale s
        (m), each [B, N], of the free distance along each bin."""
        offset, inputs = self.range_offset, state_embedding
        if self.reads_scan:
            if ranges is None:
                raise ValueError("this mapping head reads the newest scan: pass its ranges")
            measured = self.scan_range(ranges)
            seen = torch.isfinite(measured)
            fraction = torch.where(seen, measured, torch.zeros_like(measured)).clamp(
                self.min_scale, self.cap - self.min_scale
            )
            fraction = fraction / self.cap
            logit = torch.log(fraction / (1 - fraction))  # torch.logit has no ONNX op
            offset = torch.where(seen, logit, torch.full_like(fraction, self.range_offset))
            inputs = torch.cat(
                [state_embedding, torch.where(seen, fraction, torch.zeros_like(fraction)), seen.float()], -1
            )
        z_range, z_scale = self.ranges(inputs).chunk(2, dim=-1)
        r = self.cap * torch.sigmoid(z_range + offset)
        return r, self.min_scale + F.softplus(z_scale + self.scale_offset)

    def scan_range(self, ranges: torch.Tensor) -> torch.Tensor:
        """[B, num_beams] raw scan -> [B, N] free distance per bin: the nearest return among its
        beams (REP 117: +inf = free to range_max, -inf = an obstacle closer than range_min), +inf
        where no beam of the bin says anything (NaN, out of range)."""
        hit = torch.isfinite(ranges) & (ranges >= self.range_min) & (ranges <= self.range_max)
        value = torch.where(hit, ranges, torch.full_like(ranges, math.inf))
        value = torch.where(ranges == math.inf, torch.full_like(ranges, self.range_max), value)
        value = torch.where(ranges == -math.inf, torch.full_like(ranges, self.range_min), value)
        nothing = torch.full_like(value[:, :1], math.inf)
        return torch.cat([value, nothing], dim=1)[:, self.bin_beams].amin(dim=-1)

    def range_loss(self, state_embedding: torch.Tensor, ranges: torch.Tensor) -> torch.Tensor:
        """Mean logistic negative log-likelihood (nats, up to a constant) of the scan's per-bin
        free distance under the predicted (r, s), over the bins the scan says something about."""
        target = self.scan_range(ranges)
        known = torch.isfinite(target)
        r, s = self.free_range(state_embedding, ranges)
        z = (torch.where(known, target, r) - r) / s
        nll = torch.log(s) + 2 * F.softplus(z) - z
        return (nll * known).sum() / known.sum().clamp(min=1)

    def render(self, r: torch.Tensor, s: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
        """[B, N] range locations and scales and [B, S, S] prior logits -> [B, S, S] logits."""
        cell = (torch.cat([r, s]) @ self.interpolation).view(2, -1, self.size, self.size)
        r_cell, s_cell = cell[0], cell[1]
        w_free = torch.sigmoid((r_cell - self.far) / s_cell)
        w_back = torch.sigmoid((self.near - self.back - r_cell) / s_cell)
        return w_free * self.free_logit + (1 - w_free - w_back) * self.hit_logit + w_back * prior

    def forward(self, state_embedding: torch.Tensor, ranges: torch.Tensor | None = None) -> torch.Tensor:
        """[B, D] (and, reading the scan, its raw ranges [B, num_beams]) -> occupancy logits
        [B, map_size, map_size] (sigmoid gives probabilities)."""
        logits = self.render(*self.free_range(state_embedding, ranges), self.prior(state_embedding))
        if not self.reads_scan:
            return logits
        hit, crossed = self.scan_cells(ranges)
        return logits + hit * self.cell_hit_logit + crossed * self.cell_free_logit

    def scan_cells(self, ranges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, num_beams] raw scan -> (hit, crossed), each 0/1 float [B, S, S]: a valid return
        lies in the cell's square; a beam crosses the whole square (REP 117: +inf is free to
        range_max). The cells ``sim.localmap.scan_cells`` rasterizes, as gathers and compares."""
        valid = torch.isfinite(ranges) & (ranges >= self.range_min) & (ranges <= self.range_max)
        none = torch.full_like(ranges, -1.0)
        returns = torch.where(valid, ranges, none)
        reach = torch.where(ranges == math.inf, torch.full_like(ranges, self.range_max), returns)
        padding = none[:, :1]  # what a padded beam index reads: no return, free nowhere
        returns = torch.cat([returns, padding], 1)[:, self.cell_beams]  # [B, S*S, P]
        reach = torch.cat([reach, padding], 1)[:, self.cell_beams]
        hit = ((returns >= self.cell_enter) & (returns < self.cell_leave)).float().amax(-1)
        crossed = (reach >= self.cell_leave).float().amax(-1) * (1 - hit)
        shape = (-1, self.size, self.size)
        return hit.view(shape), crossed.view(shape)


def build_mapping_head(cfg: PactConfig) -> nn.Module:
    return PolarMappingHead(cfg) if cfg.mapping_decoder == "polar" else MappingHead(cfg)


HEAD_NAMES = ("policy", "odometry", "mapping")


# ----------------------------------------------------------------------------------------------
# The whole model.


class PactModel(nn.Module):
    """Tokenizer + trunk + every head. Training code composes the losses; serving uses the
    parts separately (see export/)."""

    def __init__(self, cfg: PactConfig):
        super().__init__()
        self.cfg = cfg.validate()
        self.state_tokenizer = build_state_tokenizer(cfg)
        self.trunk = build_trunk(cfg)
        self.state_head = StateHead(cfg)
        self.heads = nn.ModuleDict(
            {"policy": PolicyHead(cfg), "odometry": OdometryHead(cfg), "mapping": build_mapping_head(cfg)}
        )
        # GPT-style N(0, 0.02) init for the transformer, the embeddings and the heads; the
        # tokenizers keep PyTorch's fan-in init (or He's, cfg.tokenizer_init) so their tokens are
        # O(1) next to the position embeddings instead of vanishing through several 0.02-scaled layers.
        tokenizers = {id(m) for part in (self.state_tokenizer, self.trunk.action_tokenizer) for m in part.modules()}
        for module in self.modules():
            if id(module) not in tokenizers:
                self._init_weights(module)
        if cfg.tokenizer_init == "he":
            for module in self.state_tokenizer.modules():
                self._init_he(module)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, std=0.02)

    @staticmethod
    def _init_he(module: nn.Module) -> None:
        if isinstance(module, (nn.Linear, nn.Conv1d, nn.Conv2d)):
            nn.init.kaiming_normal_(module.weight, nonlinearity="relu")
            if module.bias is not None:
                nn.init.zeros_(module.bias)

    def tokenize(self, observations: torch.Tensor) -> torch.Tensor:
        """[B, T, *input_shape] -> [B, T, D]: each step's tokenizer input (its observation, or
        the scan pair of model.observations.tokenizer_inputs) tokenized on its own."""
        b, t = observations.shape[:2]
        tokens = self.state_tokenizer(observations.reshape(b * t, *observations.shape[2:]))
        return tokens.view(b, t, -1)

    def forward(self, observations: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Observations [B, T, ...] and actions [B, T, A] -> embeddings [B, 2T, D]."""
        return self.trunk(self.tokenize(observations), actions)

    @staticmethod
    def split(embeddings: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """[B, 2T, D] -> (X(s) [B, T, D], X(a) [B, T, D])."""
        return embeddings[:, 0::2], embeddings[:, 1::2]

    def num_parameters(self, part: nn.Module | None = None) -> int:
        return sum(p.numel() for p in (part or self).parameters())
