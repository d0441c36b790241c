"""A mapping head that reads the newest scan (``mapping_reads_scan``) exports with the scan as its
graph's second input, and is served: the backbone sends each robot's newest scan (model layout)
with its embedding, and a served robot's map is what PactPolicy draws in-process from the same
scans, over real Zenoh and a real ONNX Runtime. With ``mapping_memory_scans`` the head also keeps
each robot's earlier scans, placed by the bundle's odometry graph, and the map adds them as
PactPolicy's does (model/scan_memory.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from export_fixtures import graph_inputs_and_recorded_parity, small_model
from model_fixtures import record
from server_fixtures import drive_stack, make_scan

from export.bundle import load_bundle
from export.exporter import export_bundle
from model.inference import PactPolicy
from model.modeling_pact import PactModel
from model.scan_memory import CellGeometry, compose, in_frame_of
from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore
from server.heads import load_served, occupancy_percent

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module", params=[0, 4], ids=["one-scan", "memory"])
def model(request) -> PactModel:
    memory = {"mapping_memory_scans": request.param, "odometry_registers_scans": True} if request.param else {}
    return small_model(n_layer=1, mapping_decoder="polar", mapping_polar_bins=90, mapping_reads_scan=True, **memory)


@pytest.fixture(scope="module")
def bundle_dir(model, tmp_path_factory) -> Path:
    data = record(tmp_path_factory.mktemp("data") / "ds", episodes=4, max_steps=60)
    return export_bundle(model, tmp_path_factory.mktemp("bundle") / "scanmap", data=data)  # raises on parity


def test_the_mapping_graph_takes_the_scan_and_matches_torch_on_recorded_scans(bundle_dir):
    inputs = graph_inputs_and_recorded_parity(bundle_dir, "mapping")
    assert inputs == [("state", ["B", 128]), ("scan", ["B", 720])]


def test_the_backbone_sends_the_newest_scan_and_the_head_needs_it(model, bundle_dir):
    bundle = load_bundle(bundle_dir)
    core = BackboneCore(bundle, BackboneConfig())
    rng = np.random.default_rng(0)
    scans = [make_scan(seq, rng) for seq in range(3)]
    for scan in scans:
        core.add_scan("a", p.encode_scan(scan), 0)
        (embedding,) = core.step(0)
        np.testing.assert_array_equal(embedding.scans[-1], scan.ranges)
    (sent,) = p.decode_embedding_batch(p.encode_embedding_batch([embedding]))
    np.testing.assert_array_equal(sent.scans, [s.ranges for s in scans[-2:]])  # one per state it covers
    (head,) = [h.core for h in load_served(["mapping"], bundle_dir, threads=1)[0].values()]
    with torch.no_grad():
        state, scan = torch.tensor(sent.states[-1:]), torch.tensor(sent.scans[-1:])
        want = model.heads["mapping"](state, scan).numpy()[0]
        if model.cfg.mapping_memory_scans:  # the scan before, where the odometry head says it was taken
            before, pair = torch.tensor(sent.states[-2:-1]), torch.tensor(sent.scans[-2:])
            delta = model.heads["odometry"](before, torch.tensor(sent.actions[-1:]), state, pair[:1], pair[1:])[0]
            taken = in_frame_of(compose(np.zeros(3), delta.numpy()), np.zeros(3))
            cells = CellGeometry(model.cfg.scan, 64, 15.0)
            earlier = cells.log_odds(cells.points(sent.scans[-2]), taken)
            assert earlier.any()
            want = want + earlier
            newest = cells.log_odds(cells.points(sent.scans[-1]), np.zeros(3))
            observed = (earlier != 0) | (newest != 0)  # the cells either held scan saw
    out = head.run([sent], [0])[0]
    np.testing.assert_array_equal(out.occupancy, occupancy_percent(want))
    if model.cfg.mapping_memory_scans:
        np.testing.assert_array_equal(out.observed, observed)
        assert 0.05 < observed.mean() < 0.95
    else:
        assert out.observed is None
    sent.scans = None  # a backbone that sends no scan (another bundle): refused with a reason, not guessed
    with pytest.raises(p.ProtocolError, match="reads the scan"):
        head.run([sent], [0])


def test_a_served_robot_gets_the_map_pact_policy_draws_in_process(model, bundle_dir, tmp_path):
    sent, served = drive_stack(bundle_dir, tmp_path, "mapbot", model.cfg.context_steps + 2, "map", seed=5)
    policy = PactPolicy(model, heads=("mapping",))
    for scan in sent:
        want = occupancy_percent(policy.step(scan.ranges, applied=scan.action).map_logits)
        assert np.abs(served[scan.seq].occupancy.astype(int) - want.astype(int)).max() <= 1, f"seq {scan.seq}"


def test_the_memory_keeps_the_last_scans_and_starts_again_after_a_gap(model, bundle_dir):
    if not model.cfg.mapping_memory_scans:
        pytest.skip("a head without memory keeps no scans")
    core = BackboneCore(load_bundle(bundle_dir), BackboneConfig())
    rng = np.random.default_rng(1)
    embeddings = []
    for seq in range(10):
        core.add_scan("a", p.encode_scan(make_scan(seq, rng)), 0)
        embeddings.extend(core.step(0))
    (head,) = [h.core for h in load_served(["mapping"], bundle_dir, threads=1)[0].values()]
    held = model.cfg.mapping_memory_scans
    for e in embeddings[:7]:
        head.run([e], [0])
    assert [seq for seq, _, _ in head.memory.robots["a"].scans.steps] == list(range(7 - held - 1, 7))
    head.run([embeddings[9]], [0])  # scans 7 and 8 never reached this head: 6 cannot place 8 or 9
    assert [seq for seq, _, _ in head.memory.robots["a"].scans.steps] == [8, 9]
