"""Shapes of every tokenizer and head, invalid LiDAR returns, causality, and config validation."""

import dataclasses
import math

import numpy as np
import pytest
import torch
from model_fixtures import tiny_config

from model.configuration_pact import ConfigError, PactConfig, preset
from model.modeling_pact import (
    ActionTokenizer,
    BevTokenizer,
    MappingHead,
    PactModel,
    PolarMappingHead,
    ResNet18Tokenizer,
)
from sim.bev import ranges_to_bev

B, T = 3, 4


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return PactModel(tiny_config()).eval()


def test_lidar_tokenizer_trunk_and_heads_shapes(model):
    cfg = model.cfg
    d = cfg.n_embd
    tokens = model.state_tokenizer(torch.rand(B, cfg.scan.num_beams) * 10)
    assert tokens.shape == (B, d)
    out = model.trunk(tokens[:, None].expand(B, T, d), torch.zeros(B, T, 1))
    assert out.shape == (B, 2 * T, d)
    xs, xa = model.split(out)
    assert model.heads["policy"](xs[:, -1]).shape == (B, 1)
    assert model.heads["odometry"](xs[:, 0], xa[:, 0], xs[:, 1]).shape == (B, 3)
    assert model.heads["mapping"](xs[:, -1]).shape == (B, 64, 64)
    assert model.state_head(xs[:, 0], xa[:, 0]).shape == (B, d)
    assert model(torch.rand(B, T, cfg.scan.num_beams), torch.zeros(B, T, 1)).shape == (B, 2 * T, d)


def test_bev_tokenizer_draws_the_scan_as_sim_bev_does_and_reads_it_with_a_resnet18():
    cfg = tiny_config(lidar_tokenizer="bev", beam_stride=1, bev_size=64, bev_extent_m=12.0, resnet_base_width=8)
    tok = PactModel(cfg).state_tokenizer.eval()
    assert isinstance(tok, BevTokenizer)
    assert (
        sum(isinstance(m, torch.nn.Conv2d) for m in tok.resnet.modules()) == 1 + 16 + 3
    )  # stem, 8 blocks, 3 shortcuts
    rng = np.random.default_rng(0)
    scans = rng.uniform(0.2, 9.0, (3, cfg.scan.num_beams)).astype(np.float32)
    scans[:, ::7] = np.inf  # no return
    scans[:, 3::11] = np.nan  # invalid
    images = tok.images(torch.from_numpy(scans)).numpy()
    assert images.shape == (3, 1, 64, 64)
    sensor = dataclasses.asdict(cfg.scan)
    for image, scan in zip(images, scans, strict=True):  # the one pixel convention (sim/bev.py)
        assert (image[0] != ranges_to_bev(scan, sensor, size=64, extent_m=12.0)).sum() <= 1  # float32 vs 64 at edges
    assert tok(torch.from_numpy(scans)).shape == (3, cfg.n_embd)


def test_bev_pair_tokenizer_draws_each_scan_of_the_pair_as_a_channel():
    cfg = tiny_config(lidar_tokenizer="bev_pair", bev_size=32, resnet_base_width=8)
    assert cfg.pairs_scans
    tok = PactModel(cfg).state_tokenizer.eval()
    ranges = torch.full((1, 2, cfg.scan.num_beams), math.inf)
    ranges[0, 0, 360] = 3.0  # s_{t-1}: a wall 3 m ahead; s_t: the same wall 2 m ahead
    ranges[0, 1, 360] = 2.0
    images = tok.images(ranges)
    assert images.shape == (1, 2, 32, 32) and images.sum() == 2
    px, half = cfg.bev_extent_m / 32, cfg.bev_extent_m / 2
    assert (
        images[0, 0, int((3.0 + half) / px), int(half / px)] == 1
        and images[0, 1, int((2.0 + half) / px), int(half / px)] == 1
    )
    assert tok(ranges).shape == (1, cfg.n_embd)


def test_bev_tokenizers_need_lidar():
    with pytest.raises(ConfigError, match="bev_pair needs lidar"):
        tiny_config(observation="rgb", lidar_tokenizer="bev_pair")


def test_rgb_tokenizer_takes_decoded_frames_and_scales_them_inside():
    cfg = tiny_config(observation="rgb", image_size=64, resnet_base_width=8)
    tok = PactModel(cfg).state_tokenizer.eval()
    assert isinstance(tok.resnet, ResNet18Tokenizer)
    assert sum(isinstance(m, torch.nn.Conv2d) for m in tok.modules()) == 1 + 16 + 3  # stem, 8 blocks, 3 shortcuts
    frames = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)  # [B, H, W, 3] as PNG decoding gives
    with torch.no_grad():
        token = tok(frames)
        assert token.shape == (2, cfg.n_embd)
        torch.testing.assert_close(token, tok.resnet(frames.permute(0, 3, 1, 2).float() / 255))


def test_discrete_action_embedding_and_policy_logits():
    cfg = tiny_config(action="discrete", num_discrete_actions=4)
    m = PactModel(cfg)
    assert isinstance(m.trunk.action_tokenizer.net, torch.nn.Linear)
    one_hot = torch.nn.functional.one_hot(torch.tensor([0, 3]), 4).float()
    assert m.trunk.action_tokenizer(one_hot).shape == (2, cfg.n_embd)
    assert m.heads["policy"](torch.zeros(2, cfg.n_embd)).shape == (2, 4)
    assert isinstance(ActionTokenizer(tiny_config()).net, torch.nn.Sequential)


def test_binned_policy_acts_with_the_angle_of_its_most_likely_bin():
    cfg = tiny_config(policy_bins=27)
    head = PactModel(cfg).heads["policy"]
    angles = torch.linspace(-cfg.action_scale, cfg.action_scale, 27)[:, None]
    assert torch.equal(head.bin_index(angles), torch.arange(27))
    assert head.bin_index(torch.tensor([[1.0], [-1.0]])).tolist() == [26, 0]  # out of range: the end bins
    x = torch.randn(B, cfg.n_embd)
    assert head.logits(x).shape == (B, 27)
    torch.testing.assert_close(head(x), angles[head.logits(x).argmax(-1)])
    with pytest.raises(ConfigError, match="policy_bins"):
        tiny_config(action="discrete", policy_bins=27)
    with pytest.raises(ConfigError, match="policy_bins"):
        tiny_config(policy_bins=1)


def test_polar_mapping_head_draws_free_space_up_to_its_ranges():
    cfg = tiny_config(mapping_decoder="polar", mapping_polar_bins=64)
    head = PactModel(cfg).heads["mapping"].eval()
    assert isinstance(head, PolarMappingHead)
    x = torch.randn(B, cfg.n_embd)
    r, s = head.free_range(x)
    assert head(x).shape == (B, 64, 64) and r.shape == s.shape == (B, 64)
    assert ((r > 0) & (r < head.cap) & (s >= head.min_scale)).all()
    with torch.no_grad():
        head.free_logit.fill_(-5.0)
        head.hit_logit.fill_(5.0)
        r = torch.full((1, 64), 1.0)
        r[0, 32] = head.cap  # bin 32 is angle 0: straight ahead (+x, the rows) free to the edge
        sharp = torch.full((1, 64), head.min_scale)
        logits = head.render(r, sharp, torch.full((1, 64, 64), 1.5))[0]
        blurred = head.render(r, sharp * 8, torch.full((1, 64, 64), 1.5))[0]
    ahead, left = logits[32 + 21, 31:33], logits[31:33, 32 + 21]  # ~5 m forward, ~5 m to the left
    torch.testing.assert_close(ahead, torch.full((2,), -5.0), atol=0.05, rtol=0)
    torch.testing.assert_close(left, torch.full((2,), 1.5), atol=0.05, rtol=0)  # behind its 1 m return: the prior
    assert logits[32, 32:].argmax() in (5, 6) and logits[32, 32:].max() > 3  # the return: ~1.3 m to the left
    assert (logits[31:33, 31:33] < -4.9).all()  # the robot's own cells are free
    assert blurred[32, 32:].max() < logits[32, 32:].max() - 1  # an uncertain range draws a soft edge


def test_polar_scan_range_is_the_nearest_return_of_each_bin():
    cfg = tiny_config(mapping_decoder="polar", mapping_polar_bins=90)  # 8 beams of 720 per bin
    head = PactModel(cfg).heads["mapping"]
    scans = torch.full((1, 720), 6.0)  # bin k holds beams 8k-4 .. 8k+3 (the edge beams are ties: left at 6 m)
    scans[0, 0:3] = torch.tensor([2.0, 7.0, float("nan")])  # bin 0 (-pi)
    scans[0, 5:12] = float("nan")  # bin 1 says nothing...
    scans[0, 13:20] = float("inf")  # bin 2: no return, free to range_max
    scans[0, 21:28] = torch.tensor([float("-inf")] + [5.0] * 6)  # bin 3: something closer than range_min
    scans[0, 29:36] = 50.0  # bin 4: beyond range_max says nothing either
    scans[0, [4, 12, 20, 28, 36]] = float("nan")  # ...and neither do the ties between bins
    target = head.scan_range(scans)[0]
    assert target[:5].tolist() == [2.0, math.inf, cfg.scan.range_max, cfg.scan.range_min, math.inf]
    assert (target[5:] == 6.0).all()
    x = torch.randn(1, cfg.n_embd, requires_grad=True)
    head.range_loss(x, scans).backward()  # the unknown bins' +inf must not reach the gradient
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0


def test_a_scan_reading_polar_head_marks_the_scans_own_cells_as_the_scan_lookup_does():
    """The head's gather of each cell's crossing beams gives the cells ``sim.localmap.scan_cells``
    rasterizes (a return in the cell; a beam through it), and adds a logit to each."""
    import numpy as np
    from sim_fixtures import box_room

    from sim.fields import clearance_field
    from sim.lidar import scan_at
    from sim.localmap import FREE, HIT, scan_cells
    from sim.sensor import beam_angles

    occ = box_room(6.0, 4.0)
    clearance = clearance_field(occ.blocked, occ.resolution)
    scans = [scan_at(occ.blocked, clearance, occ.origin[:2], occ.resolution, pose, beam_angles())
             for pose in ((3.0, 2.0, 0.0), (1.5, 1.2, 0.7), (4.4, 2.9, -2.0))]  # fmt: skip
    scans[1][100:140] = np.inf  # no return: free to range_max
    scans[2][300:320] = np.nan  # says nothing
    cfg = tiny_config(mapping_decoder="polar", mapping_polar_bins=90, mapping_reads_scan=True)
    head = PactModel(cfg).heads["mapping"].eval()
    hit, crossed = head.scan_cells(torch.from_numpy(np.stack(scans)))
    want = np.stack([scan_cells(r, cfg.scan) for r in scans])
    assert ((hit.numpy() > 0) == (want == HIT)).mean() > 0.999 and (want == HIT).sum() > 100
    assert ((crossed.numpy() > 0) == (want == FREE)).mean() > 0.995 and (want == FREE).sum() > 1000
    assert not (hit * crossed).any()
    x = torch.randn(3, cfg.n_embd)
    with torch.no_grad():
        before = head(x, torch.from_numpy(np.stack(scans)))
        head.cell_hit_logit += 1.0
        after = head(x, torch.from_numpy(np.stack(scans)))
    torch.testing.assert_close(after - before, hit)


def test_mapping_decoder_config_defaults_to_deconv_for_old_checkpoints():
    old = {k: v for k, v in tiny_config().to_dict().items() if not k.startswith("mapping_")}
    cfg = PactConfig.from_dict(old)
    assert cfg.mapping_decoder == "deconv" and type(PactModel(cfg).heads["mapping"]) is MappingHead
    assert PactConfig.from_dict(tiny_config(mapping_decoder="polar").to_dict()).mapping_decoder == "polar"
    with pytest.raises(ConfigError, match="mapping_decoder"):
        tiny_config(mapping_decoder="bev")
    with pytest.raises(ConfigError, match="mapping_polar_bins"):
        tiny_config(mapping_decoder="polar", mapping_polar_bins=4)
    with pytest.raises(ConfigError, match="mapping_range_weight"):
        tiny_config(mapping_decoder="polar", mapping_range_weight=-1.0)


def test_invalid_returns_are_masked_not_propagated(model):
    cfg = model.cfg
    torch.manual_seed(0)
    scan = torch.rand(1, cfg.scan.num_beams) * 4 + 0.5
    kept = [0, 8, 16, 24]  # beam_stride=8 keeps these
    far = scan.clone()
    far[0, kept] = 9.5  # valid far returns: extreme points of the cloud
    bad = scan.clone()
    bad[0, kept] = torch.tensor([float("nan"), float("inf"), -float("inf"), 50.0])  # REP 117 + beyond range_max
    nan = scan.clone()
    nan[0, kept] = float("nan")
    with torch.no_grad():
        t_far, t_bad, t_nan = (model.state_tokenizer(x) for x in (far, bad, nan))
        empty = model.state_tokenizer(torch.full((1, cfg.scan.num_beams), float("inf")))
    assert torch.isfinite(t_bad).all() and torch.isfinite(empty).all()
    assert torch.allclose(t_bad, t_nan)  # every kind of invalid return is simply left out
    assert not torch.allclose(t_bad, t_far)  # and leaving them out is not a no-op


def test_sector_pooling_keeps_each_sector_to_itself():
    """With S sectors, beams of one sector change only that sector's pooled vector; a sector
    with no valid return pools to zeros; S = 1 is the global pool (old configs lack the key)."""
    cfg = tiny_config(pointnet_sectors=3)  # 720 beams / stride 8 = 90 kept, 30 per sector
    tok = PactModel(cfg).state_tokenizer.eval()
    pooled: list[torch.Tensor] = []
    tok.head_mlp.register_forward_hook(lambda _m, args, _out: pooled.append(args[0].view(len(args[0]), 3, -1)))
    torch.manual_seed(0)
    scan = torch.rand(1, cfg.scan.num_beams) * 4 + 0.5
    moved, blind = scan.clone(), scan.clone()
    second = slice(240, 480)  # the raw beams of sector 1
    moved[0, second] = 9.0
    blind[0, second] = float("nan")
    with torch.no_grad():
        tok(scan), tok(moved), tok(blind)
    base, after, none = pooled
    assert torch.equal(after[:, [0, 2]], base[:, [0, 2]]) and not torch.equal(after[:, 1], base[:, 1])
    assert torch.equal(none[:, [0, 2]], base[:, [0, 2]]) and torch.all(none[:, 1] == 0)
    old = {k: v for k, v in tiny_config().to_dict().items() if k != "pointnet_sectors"}
    assert PactConfig.from_dict(old).pointnet_sectors == 1
    with pytest.raises(ConfigError, match="pointnet_sectors"):
        tiny_config(pointnet_sectors=7)  # does not divide the 90 kept beams


def test_causality_future_tokens_do_not_change_the_past(model):
    torch.manual_seed(1)
    k, d = model.cfg.context_steps, model.cfg.n_embd
    tokens, actions = torch.randn(2, k, d), torch.randn(2, k, 1)
    with torch.no_grad():
        base = model.trunk(tokens, actions)
        for t in range(k):
            tok2, act2 = tokens.clone(), actions.clone()
            tok2[:, t + 1 :] += torch.randn_like(tok2[:, t + 1 :])
            act2[:, t:] += 1.0  # a_t is after s_t: X(s_t) must not see it
            out = model.trunk(tok2, act2)
            assert torch.allclose(out[:, : 2 * t + 1], base[:, : 2 * t + 1], atol=1e-6), t
            if t + 1 < k:
                assert not torch.allclose(out[:, 2 * t + 2 :], base[:, 2 * t + 2 :])


def test_attention_weights_path_matches_fused_path(model):
    k, d = model.cfg.context_steps, model.cfg.n_embd
    tokens, actions = torch.randn(1, k, d), torch.randn(1, k, 1)
    with torch.no_grad():
        fused = model.trunk(tokens, actions)
        explicit, maps = model.trunk(tokens, actions, need_weights=True)
    assert torch.allclose(fused, explicit, atol=1e-5)
    assert len(maps) == model.cfg.n_layer and maps[0].shape == (1, model.cfg.n_head, 2 * k, 2 * k)
    assert torch.all(maps[0][0, :, 0, 1:] == 0)  # the first token attends only to itself


def test_presets_and_validation():
    paper = preset("paper")
    assert (paper.n_layer, paper.n_head, paper.n_embd, paper.context_steps) == (12, 8, 128, 16)
    assert paper.pointnet_point_mlp == (64, 128, 1024) and paper.pointnet_head_mlp == (256,)
    assert preset("paper", n_layer=24).n_layer == 24
    small = preset("small")
    assert small.num_points == math.ceil(720 / small.beam_stride)
    with pytest.raises(ConfigError, match="unknown preset"):
        preset("huge")
    with pytest.raises(ConfigError, match="divisible"):
        preset("small", n_head=5)
    with pytest.raises(ConfigError, match="context_steps"):
        preset("small", context_steps=1)
    with pytest.raises(ConfigError, match="unknown config keys: bogus"):
        PactConfig.from_dict({**small.to_dict(), "bogus": 1})
    assert PactConfig.from_dict(small.to_dict()) == small
