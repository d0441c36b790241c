"""An odometry head that registers the scans (``odometry_registers_scans``) measures the motion
the scans show: it beats its own learned prior and ICP's order of magnitude on simulated
trajectories, leans on the prior where the scans say nothing, exports with scans t-1 and t as
inputs and matches torch on recorded scans, and is served: the backbone sends the scans of the
steps each embedding covers and a served robot's pose is what PactPolicy integrates in-process,
over real Zenoh and a real ONNX Runtime."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from export_fixtures import graph_inputs_and_recorded_parity, small_model
from model_fixtures import record
from server_fixtures import drive_stack, make_scan

from export.bundle import load_bundle
from export.exporter import export_bundle
from model.data import integrate_deltas, load_episodes, pose_deltas
from model.inference import PactPolicy
from model.modeling_pact import PactModel
from model.registration import ScanRegistration
from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore
from server.heads import HeadCore

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def model() -> PactModel:
    return small_model(n_layer=1, odometry_registers_scans=True)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return record(tmp_path_factory.mktemp("data") / "ds", episodes=4, max_steps=60)


@pytest.fixture(scope="module")
def bundle_dir(model, data, tmp_path_factory) -> Path:
    return export_bundle(model, tmp_path_factory.mktemp("bundle") / "scanodom", data=data)  # raises on parity


def test_registration_recovers_the_recorded_motion_and_keeps_the_prior_where_scans_say_nothing(model, data):
    scan = model.cfg.scan
    registration = ScanRegistration(scan.num_beams, scan.angle_min, scan.angle_increment, scan.range_min)
    errors, zero = [], []
    for ep in load_episodes(data, None, scan=scan):
        ranges = torch.from_numpy(ep.ranges)
        truth = pose_deltas(ep.pose)[1:]
        found = registration(ranges[:-1], ranges[1:], torch.zeros(len(truth), 3), torch.ones(3)).numpy()
        errors.append(np.abs(found - truth).mean(0))
        zero.append(np.abs(truth).mean(0))
    error, still = np.mean(errors, 0), np.mean(zero, 0)
    assert error[0] < 0.1 * still[0] and error[2] < 0.1 * still[2], (error, still)  # forward motion and turns
    # No returns at all: nothing to register, the prior stands.
    empty = torch.full((2, scan.num_beams), math.inf)
    prior = torch.tensor([[0.2, 0.01, 0.05], [-0.1, 0.0, -0.2]])
    torch.testing.assert_close(registration(empty, empty, prior, torch.ones(3)), prior)


def test_the_registering_head_integrates_far_closer_to_the_truth_than_its_prior(model, data):
    (ep,) = load_episodes(data, None, limit=1, scan=model.cfg.scan)
    policy = PactPolicy(model, heads=("odometry",))
    head = model.heads["odometry"]
    registered, prior = [np.zeros(3)], [np.zeros(3)]
    for t in range(len(ep)):
        out = policy.step(ep.ranges[t], None if t == 0 else ep.action[t - 1])
        if t:
            registered.append(out.pose_delta)
            head.reads_scan = False  # the same step without the registration: the MLP's estimate alone
            prior.append(policy.outputs().pose_delta)
            head.reads_scan = True
    drift = {
        name: np.hypot(*(integrate_deltas(np.array(deltas), ep.pose[0])[:, :2] - ep.pose[:, :2]).T).max()
        for name, deltas in (("registered", registered), ("prior", prior))
    }
    assert drift["registered"] < 0.1 * drift["prior"], drift  # an untrained prior: metres off


def test_the_odometry_graph_takes_both_scans_and_matches_torch_on_recorded_scans(bundle_dir):
    inputs = graph_inputs_and_recorded_parity(bundle_dir, "odometry")
    assert [name for name, _ in inputs] == ["prev_state", "prev_action", "state", "prev_scan", "scan"]


def test_the_backbone_sends_every_covered_steps_scan_and_the_head_needs_them(model, bundle_dir):
    bundle = load_bundle(bundle_dir)
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(0)
    scans = [make_scan(seq, rng) for seq in range(4)]
    core.add_scan("a", p.encode_scan(scans[0]), 0)
    core.step(0)
    for scan in scans[1:]:  # two scans before one trunk call: the embedding covers three steps
        core.add_scan("a", p.encode_scan(scan), 0)
    (embedding,) = core.step(0)
    assert embedding.seqs == [0, 1, 2, 3] and len(embedding.scans) == 4
    (sent,) = p.decode_embedding_batch(p.encode_embedding_batch([embedding]))
    np.testing.assert_array_equal(sent.scans, [scans[s].ranges for s in sent.seqs])
    head = HeadCore("odometry", bundle.heads["odometry"], "o")
    assert head.reads_scan
    pose = head.run([sent], [0])[0]
    with torch.no_grad():
        i = len(sent.seqs) - 1
        args = [torch.tensor(a[None]) for a in (sent.states[i - 1], sent.actions[i - 1], sent.states[i])]
        want = model.heads["odometry"](*args, torch.tensor(sent.scans[i - 1 : i]), torch.tensor(sent.scans[i:])).numpy()
    np.testing.assert_allclose(pose.delta, want[0], atol=1e-4)
    sent.scans = None  # a backbone that sends no scans (another bundle): refused with a reason, not guessed
    with pytest.raises(p.ProtocolError, match="registers the scans"):
        HeadCore("odometry", bundle.heads["odometry"], "o").run([sent], [0])


def test_a_served_robot_gets_the_pose_pact_policy_integrates_in_process(model, bundle_dir, tmp_path):
    sent, served = drive_stack(bundle_dir, tmp_path, "odombot", model.cfg.context_steps + 2, "pose", seed=5)
    policy = PactPolicy(model, heads=("odometry",))
    for scan in sent:
        out = policy.step(scan.ranges, applied=scan.action)
        if out.pose_delta is not None and scan.seq in served:
            np.testing.assert_allclose(served[scan.seq].delta, out.pose_delta, atol=1e-3, err_msg=f"seq {scan.seq}")
