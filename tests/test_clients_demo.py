"""The demo end to end: real export, real server processes, a closed-loop robot, a report,
and nothing left running afterwards."""

from __future__ import annotations

import json
import subprocess
import sys

import psutil
import pytest


def processes_mentioning(text: str) -> list[psutil.Process]:
    found = []
    for p in psutil.process_iter(["cmdline"]):
        try:
            if any(text in part for part in p.info["cmdline"] or []):
                found.append(p)
        except psutil.Error:
            pass
    return found


@pytest.mark.timeout(240)
def test_demo_drives_reports_and_leaves_no_process(tmp_path):
    from model.checkpoint import save_checkpoint
    from model.configuration_pact import preset
    from model.modeling_pact import PactModel

    run = save_checkpoint(tmp_path / "run", PactModel(preset("small")), {"note": "random"})
    out = tmp_path / "report"
    cache = tmp_path / "bundles"
    done = subprocess.run(
        [sys.executable, "-m", "clients.demo", "--checkpoint", str(run), "--duration", "4", "--out", str(out),
         "--cache", str(cache)],
        capture_output=True, text=True, timeout=220,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    drive = json.loads((out / "drive.json").read_text())
    assert drive["steps"] >= 40 and drive["metres_driven"] > 0
    assert drive["e2e_ms"]["n"] > 0 and drive["odometry_ate_m"] is not None and drive["map_mse"] is not None
    assert (out / "trajectory.png").stat().st_size > 10_000 and (out / "local_maps.png").stat().st_size > 5_000
    assert not processes_mentioning(str(cache)), "a server process outlived the demo"
