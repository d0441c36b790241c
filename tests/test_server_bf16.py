"""The bf16 variant served by a real backbone process (`pact serve backbone --variant bf16`):
a robot gets embeddings and actions, and the embeddings are the fp32 path's to within bf16."""

import time

import numpy as np
import pytest
from export_fixtures import needs_cxx, variant_bundle  # noqa: F401 - pytest fixture
from server_fixtures import Stack, make_scan, wait_until

from export.bundle import load_bundle
from export.optimize import VARIANT_MIN_COSINE, cosine_rows
from server import protocol as p
from server.backbone import BackboneConfig, BackboneCore

pytestmark = [pytest.mark.timeout(120), needs_cxx]


def test_a_bf16_backbone_serves_embeddings_close_to_fp32(variant_bundle, tmp_path):  # noqa: F811
    stack = Stack(variant_bundle, tmp_path, backbone_args=("--variant", "bf16"))
    stack.start("backbone")
    wait_until(lambda: "(bf16, K=" in stack.log("backbone"), 60, "the backbone to load the bf16 graphs")
    stack.start("policy")  # peers connect to the backbone's endpoint, so they start once it listens
    fleet = stack.fleet(["r1"])
    try:
        wait_until(lambda: "serving" in stack.log("policy"), 60, "the policy head")
        rng = np.random.default_rng(3)
        scans = [make_scan(seq, rng, action=0.01 * seq) for seq in range(12)]
        for scan in scans:
            fleet.put("r1", p.encode_scan(scan))
            time.sleep(1 / 13)
        wait_until(lambda: fleet.count("r1", "action") >= len(scans), 60, "an action for every scan")
        served = {e.seqs[-1]: e.states[-1] for e in fleet.outputs("r1", "embedding")}
    finally:
        fleet.close()
        codes = stack.stop_all()
    assert codes == {"backbone": 0, "policy": 0}, stack.log("backbone")[-2000:]

    reference = BackboneCore(load_bundle(variant_bundle, graphs=["tokenizer", "trunk"]), BackboneConfig())
    for scan in scans:
        reference.add_scan("r1", p.encode_scan(scan), 0)
        (expected,) = reference.step(0)
        got = served[scan.seq]
        assert cosine_rows(got[None], expected.states[-1][None])[0] > VARIANT_MIN_COSINE
    assert not np.array_equal(got, expected.states[-1])  # the bf16 graphs really served it
