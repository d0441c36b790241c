"""SE(2) augmentation of scan windows (model/augmentation.py): a scan re-projected to a moved pose
reads what the simulator's raycaster measures from that pose, the moved deltas are the deltas
between the moved poses and the motion a registration finds between the moved scans, and an
odometry finetune trains on them."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from model_fixtures import tiny_config

from model.augmentation import Se2Jitter, compose, jitter_window, moved_deltas, reproject
from model.data import WindowDataset, load_episodes, pose_deltas
from model.training import TrainSettings, train
from sim.office import generate_office
from sim.scanners import SCANNERS
from sim.sensor import BeamLayout, resample_ranges
from sim.simulator import Simulator

MODEL_BEAMS = BeamLayout.default()  # 720 beams over the full circle, the model's layout
SICK = SCANNERS["sick-lms5xx"].layout()  # 180 degrees


@pytest.fixture(scope="module")
def sim() -> Simulator:
    return Simulator(generate_office(seed=0), seed=0)


def agreement(moved: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(share of the truth's returns the moved scan reads within 5 cm, share of its returns that are invented)."""
    both = np.isfinite(truth) & np.isfinite(moved)
    with np.errstate(invalid="ignore"):  # inf - inf where neither has a return
        close = both & (np.abs(moved - truth) < 0.05)
    invented = np.isfinite(moved) & ~np.isfinite(truth)
    return close.sum() / np.isfinite(truth).sum(), invented.sum() / max(1, np.isfinite(moved).sum())


@pytest.mark.parametrize("recorded", [MODEL_BEAMS, SICK], ids=["360-degree", "sick-180-resampled"])
def test_a_moved_scan_reads_what_the_raycaster_sees_from_there(sim: Simulator, recorded: BeamLayout):
    rng = np.random.default_rng(3)
    scores = []
    for _ in range(8):
        sim.reset()
        pose = sim.pose.copy()
        offset = rng.uniform([-0.15, -0.15, -0.2], [0.15, 0.15, 0.2])
        before = resample_ranges(sim.scan_of(recorded), recorded, MODEL_BEAMS)
        sim.pose = compose(torch.tensor(pose), torch.tensor(offset)).numpy()
        truth = resample_ranges(sim.scan_of(recorded), recorded, MODEL_BEAMS)
        moved = reproject(torch.tensor(before)[None], torch.tensor(offset, dtype=torch.float32)[None], MODEL_BEAMS)[0]
        scores.append(agreement(moved.numpy(), truth))
    read, invented = np.mean(scores, axis=0)
    assert read > 0.9, f"the moved scan reads only {read:.0%} of the returns seen from the moved pose"
    assert invented < 0.01, f"{invented:.1%} of the moved scan's returns are where the raycaster sees nothing"


def test_no_move_changes_nothing_and_a_quarter_turn_shifts_the_beams():
    rng = np.random.default_rng(0)
    ranges = torch.tensor(rng.uniform(0.5, 9.0, (2, MODEL_BEAMS.num_beams)), dtype=torch.float32)
    ranges[0, 10], ranges[1, 20], ranges[1, 30] = math.inf, math.nan, -math.inf
    still = reproject(ranges, torch.zeros(2, 3), MODEL_BEAMS)
    torch.testing.assert_close(still, ranges, equal_nan=True, rtol=0, atol=1e-5)
    quarter = reproject(ranges, torch.tensor([[0.0, 0.0, math.pi / 2]] * 2), MODEL_BEAMS)
    # Turned left by 90 degrees, what was at beam i + 180 is now at beam i; beam 20 looked at
    # nothing (NaN) and still does.
    want = ranges.roll(-180, 1)
    want[1, 20] = math.nan
    torch.testing.assert_close(quarter, want, equal_nan=True, rtol=0, atol=1e-4)


def test_a_half_circle_scanner_turned_keeps_its_field_of_view():
    ranges = torch.full((1, MODEL_BEAMS.num_beams), math.nan)
    ranges[0, 180:540] = 3.0  # -90..+90 degrees seen, the back half NaN (resampled from a 180-degree scanner)
    moved = reproject(ranges, torch.tensor([[0.0, 0.0, math.radians(20)]]), MODEL_BEAMS)[0]
    seen = torch.isfinite(moved).nonzero().flatten()
    # Turned 20 degrees (40 beams) left, the wall moves right; the 40 beams on the left see what
    # the scanner never looked at, and outside -90..+90 degrees it still looks at nothing.
    assert seen.min() == 180 and seen.max() == 540 - 40 - 1
    assert torch.isnan(moved[540 - 40 :]).all() and torch.isnan(moved[:180]).all()


def test_moved_deltas_are_the_deltas_between_the_moved_poses():
    rng = np.random.default_rng(1)
    poses = np.cumsum(rng.uniform([-0.1, -0.1, -0.3], [0.3, 0.1, 0.3], (9, 3)), axis=0)  # 1 before + K = 8
    offsets = torch.tensor(rng.uniform(-0.2, 0.2, (9, 3)))
    moved_poses = compose(torch.tensor(poses), offsets).numpy()
    deltas = torch.tensor(pose_deltas(poses.astype(np.float32)))[1:].double()
    want = pose_deltas(moved_poses.astype(np.float32))[1:]
    got = moved_deltas(deltas[None], offsets[None])[0].numpy()
    np.testing.assert_allclose(got[1:], want[1:], atol=1e-5)  # row 0 is the window's first: no target
    np.testing.assert_allclose(got[0], want[0], atol=1e-5)  # here it has one: the scan before was moved too


def test_a_scan_pair_window_moves_each_scan_once():
    rng = np.random.default_rng(2)
    scans = torch.tensor(rng.uniform(1.0, 8.0, (2, 9, MODEL_BEAMS.num_beams)), dtype=torch.float32)
    pairs = torch.stack([scans[:, :-1], scans[:, 1:]], 2)  # [B, K, 2, N]: (scan t-1, scan t)
    batch = {"ranges": pairs, "delta": torch.zeros(2, 8, 3), "action": torch.zeros(2, 8, 1)}
    torch.manual_seed(0)
    out = jitter_window(batch, Se2Jitter(0.1, 0.1), MODEL_BEAMS, pairs=True)
    torch.testing.assert_close(out["ranges"][:, 1:, 0], out["ranges"][:, :-1, 1], equal_nan=True)
    assert not torch.equal(out["ranges"], pairs) and out["action"] is batch["action"]
    assert out["delta"].abs().max() > 0.01  # the robot stood still; its moved scans did not


def test_the_registration_finds_the_moved_motion_in_moved_windows(dataset):
    """The labels follow the scans: registering a moved window's scans recovers its moved deltas,
    not the recorded ones (the recorded motion is 0.19 m a step; the moves up to 0.3 m apart)."""
    from model.registration import ScanRegistration

    data = WindowDataset(load_episodes(dataset, "train"), 8)
    batch = torch.utils.data.default_collate([data[i] for i in range(0, 160, 10)])
    torch.manual_seed(0)
    moved = jitter_window(batch, Se2Jitter(0.15, math.radians(10)), MODEL_BEAMS, pairs=False)
    match = ScanRegistration(MODEL_BEAMS.num_beams, MODEL_BEAMS.angle_min, MODEL_BEAMS.angle_increment, 0.0)
    scans, delta = moved["ranges"], moved["delta"][:, 1:].flatten(0, 1)
    prior = torch.zeros_like(delta)  # the registration alone, from standing still
    found = match(scans[:, :-1].flatten(0, 1), scans[:, 1:].flatten(0, 1), prior, torch.full((3,), 1e-3))
    recorded = batch["delta"][:, 1:].flatten(0, 1)
    to_moved = (found[:, :2] - delta[:, :2]).norm(dim=1).median()
    to_recorded = (found[:, :2] - recorded[:, :2]).norm(dim=1).median()
    assert to_moved < 0.02 and to_recorded > 5 * to_moved, (to_moved, to_recorded)


def test_a_finetune_trains_on_moved_scans_and_other_tasks_refuse_them(dataset, tmp_path):
    common = dict(batch_size=8, workers=0, log_every=1, ckpt_every=100)
    pre = train(TrainSettings("joint", str(dataset), str(tmp_path / "joint"), steps=2, **common), tiny_config())
    moved = dict(augment_shift_m=0.1, augment_turn_deg=5.0)
    ft = train(TrainSettings("finetune", str(dataset), str(tmp_path / "ft"), task="odometry", init=str(pre),
                             odometry_registers_scans=True, steps=3, **moved, **common))  # fmt: skip
    settings = json.loads((ft / "metrics.json").read_text())["settings"]
    assert settings["augment_shift_m"] == 0.1 and settings["augment_turn_deg"] == 5.0
    with pytest.raises(ValueError, match="finetune --task odometry"):
        TrainSettings("finetune", "d", "o", task="mapping", init=str(pre), **moved).validate()
    with pytest.raises(ValueError, match="finetune --task odometry"):
        TrainSettings("joint", "d", "o", augment_turn_deg=5.0).validate()
