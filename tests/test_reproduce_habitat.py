"""`pact reproduce --modality rgb` end to end at the tiny rgb scale: a real `sim.habitat` recording,
real training of the rgb_small-shaped model, held-out evaluation and the Habitat report (H1, H2,
H3 against the paper's Habitat tables), into tmp_path; plus the guards of the modality switch."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from pact.reproduce import h1, h2, h3, paper
from pact.reproduce.render import fmt as _f
from pact.reproduce.report import REPORT
from pact.reproduce.runner import ReproduceError, all_units, reproduce
from pact.reproduce.scale import get_scale
from pact.reproduce.store import ResultStore

HABITAT_SECTIONS = (
    "# Reproducing PACT's Habitat rows on our RGB simulator",
    "## Verdicts",
    "## H1: PACT representation vs training from scratch",
    "## H2: frozen PACT with heads vs joint multi-head training from scratch",
    "## H3: pretraining objective",
    "## Not run for the Habitat rows",
    "## Wall time",
)
LIDAR_ONLY = ("## Model size", "## Sequence length K", "## Prompting", "## Attention maps")


@pytest.fixture(scope="module")
def rgb_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("reproduce_rgb")
    reproduce(get_scale("tiny", "rgb"), out / "out", out / "work", seed=0, estimate=False,
              command="pact reproduce --modality rgb --scale tiny")  # fmt: skip
    return out


def test_rgb_scale_runs_only_the_habitat_groups():
    scale = get_scale("tiny", "rgb")
    assert scale.modality == "rgb" and scale.model_config().observation == "rgb"
    groups = {u.group for u in all_units(scale)}
    assert groups == {"data", "pretrain", "h1", "h2", "h3"}
    pretrain = [u.id for u in all_units(scale) if u.group == "pretrain"]
    assert len(pretrain) == 3  # the three objectives at the default depth and K, no sweeps
    assert get_scale("default", "rgb").data_sizes[-1] <= get_scale("default", "rgb").episodes
    assert get_scale("default").modality == "lidar"


def test_habitat_report_has_h1_h2_h3_tables_with_our_and_the_papers_numbers(rgb_run):
    out = rgb_run / "out"
    text = (out / REPORT).read_text()
    for heading in HABITAT_SECTIONS:
        assert heading in text, heading
    for heading in LIDAR_ONLY:
        assert heading not in text, heading
    assert "Pending" not in text and "pending" not in text
    assert (out / "h1_convergence.png").stat().st_size > 1000
    scale, store = get_scale("tiny", "rgb"), ResultStore(out)
    assert set(store.all()) == {u.id for u in all_units(scale)}
    data = store.get("data.record")["result"]
    assert data["record"]["image_size"] == 32 and data["episodes"] == scale.episodes  # sim.habitat's recorder
    # every H1 cell is "ours / paper" with the stored value and the paper's Habitat number
    for task, table in (("odometry", paper.HABITAT_H1_ODOMETRY_ATE), ("mapping", paper.HABITAT_H1_MAPPING_MSE)):
        for n, pn in zip(scale.data_sizes, paper.HABITAT.sizes, strict=True):
            for variant in h1.VARIANTS:
                value = store.get(h1.unit_id(task, variant, n))["result"]["value"]
                assert re.search(rf"\**{re.escape(_f(value))}\** / {table[pn][variant]:g} ", text), (task, n, variant)
    for n, pn in zip(scale.data_sizes, paper.HABITAT.sizes, strict=True):
        joint = store.get(h2.unit_id(n))["result"]["joint"]
        assert f"| {n} / {pn} | {_f(joint['ate_m'])} / {paper.HABITAT_H2_JOINT[pn]['joint']['ate_m']:g} |" in text
    h3_table = store.get(h3.SUMMARY_UNIT)["result"]["table"]
    for o in h3.OBJECTIVES:
        ate = paper.HABITAT_H3_OBJECTIVES[o]["ate_m"]
        assert f"| {o} | {_f(h3_table[o]['ate_m'])} / {ate:g} |" in text
    assert "pact reproduce --modality rgb --scale tiny" in text
    verdicts = re.findall(r"^\| (H[123][^|]*)\| (.+) \| (.+) \|$", text, re.M)
    assert len(verdicts) >= 8 and not [v for v in verdicts if "pending" in v[1]]


def test_lidar_only_groups_are_refused_for_rgb(rgb_run):
    with pytest.raises(ReproduceError, match="for rgb"):
        reproduce(get_scale("tiny", "rgb"), rgb_run / "out", rgb_run / "work", only=["model_size"], estimate=False)


def test_cli_bad_modality():
    cmd = [sys.executable, "-m", "pact", "reproduce", "--modality", "depth", "--report-only"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "--modality must be one of lidar, rgb" in done.stderr
