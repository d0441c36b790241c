"""`pact reproduce` end to end at the tiny scale: real recording, training, evaluation, export,
closed loop and report, into tmp_path; then resume (nothing re-runs), --report-only, and the
guard against mixing scales in one output directory."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from pact.reproduce import h1, h2, model_size
from pact.reproduce.render import fmt as _f
from pact.reproduce.report import REPORT
from pact.reproduce.runner import ReproduceError, all_units, reproduce
from pact.reproduce.scale import get_scale
from pact.reproduce.store import ResultStore

SECTIONS = (
    "## Verdicts",
    "## H1: PACT representation vs training from scratch",
    "## H2: frozen PACT with heads vs joint multi-head training from scratch",
    "## H3: pretraining objective",
    "## Model size",
    "## Sequence length K",
    "## Prompting: the generative property",
    "## Attention maps of the default model",
    "## Wall time",
)
FIGURES = (
    "h1_convergence.png",
    "model_size.png",
    "model_size_action_mae.png",
    "seq_len_action_mae.png",
    "prompting_heatmaps.png",
    "attention.png",
)


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("reproduce")
    out, work = root / "out", root / "work"
    reproduce(get_scale("tiny"), out, work, seed=0, estimate=False, command="pact reproduce --scale tiny")
    return out, work


def test_report_has_every_section_figure_and_stored_number(tiny_run):
    out, _ = tiny_run
    text = (out / REPORT).read_text()
    for heading in SECTIONS:
        assert heading in text, heading
    assert "Pending" not in text
    for name in FIGURES:
        assert (out / name).stat().st_size > 1000, name
        assert f"]({name})" in text
    scale = get_scale("tiny")
    store = ResultStore(out)
    assert set(store.all()) == {u.id for u in all_units(scale)}
    # numbers in the tables are the stored ones
    for task in h1.TASKS:
        for variant in h1.VARIANTS:
            value = store.get(h1.unit_id(task, variant, scale.data_sizes[0]))["result"]["value"]
            assert _f(value) in text
    joint = store.get(h2.unit_id(scale.data_sizes[-1]))["result"]["joint"]
    assert f"| {_f(joint['ate_m'])} / " in text
    lat = store.get(model_size.LATENCY_UNIT)["result"]["rows"][0]
    assert lat["paper_way"] > 0 and lat["server"] > 0 and lat["paper_model"] > 0
    assert _f(lat["paper_way"]) in text
    manifest = store.manifest()
    assert manifest["seed"] == 0 and manifest["scale"]["name"] == "tiny" and manifest["hardware"]["cpu_count"] >= 1
    assert "pact reproduce --scale tiny" in text
    # every verdict is computed, none pending
    verdicts = re.findall(r"^\| (H[123]|Model size|Sequence length|Prompting)[^|]*\| (.+) \|$", text, re.M)
    assert len(verdicts) >= 7 and not [v for v in verdicts if "pending" in v[1]]


def test_resume_reruns_nothing_and_report_only_redraws(tiny_run):
    out, work = tiny_run
    store = ResultStore(out)
    before = {p.name: p.stat().st_mtime_ns for p in store.dir.glob("*.json") if p.name != "manifest.json"}
    runs_before = {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/model.safetensors")}
    reproduce(get_scale("tiny"), out, work, seed=0, estimate=False)
    after = {p.name: p.stat().st_mtime_ns for p in store.dir.glob("*.json") if p.name != "manifest.json"}
    assert after == before
    assert {p: p.stat().st_mtime_ns for p in (work / "runs").glob("*/model.safetensors")} == runs_before
    assert len(store.manifest()["sessions"]) == 2

    (out / "attention.png").unlink()
    from pact.reproduce.report import write_report

    write_report(out)
    assert (out / "attention.png").is_file()


def test_other_scale_or_seed_in_the_same_out_dir_is_refused(tiny_run):
    out, work = tiny_run
    with pytest.raises(ReproduceError, match="use another --out"):
        reproduce(get_scale("tiny"), out, work, seed=1, estimate=False)


def test_killed_unit_leaves_no_result_and_is_redone(tiny_run, tmp_path):
    """A unit whose JSON is missing (killed before its atomic write) runs again; others do not."""
    out, work = tiny_run
    store = ResultStore(out)
    victim = "prompting"
    first = json.loads(store.path(victim).read_text())
    store.path(victim).unlink()
    reproduce(get_scale("tiny"), out, work, seed=0, estimate=False)
    again = json.loads(store.path(victim).read_text())
    assert again["result"]["straight"]["runs"][0]["xy"] == first["result"]["straight"]["runs"][0]["xy"]
    assert not list(store.dir.glob(".*.tmp"))


def test_scale_specs():
    assert get_scale("2").pretrain_steps == 2 * get_scale("default").pretrain_steps
    assert get_scale("large").data_sizes[-1] == sum(1 for i in range(800) if i % 20 < 18)
    with pytest.raises(ValueError, match="--scale"):
        get_scale("huge")


def test_partial_results_give_a_report_with_pending_sections(tiny_run, tmp_path):
    import shutil

    out, _ = tiny_run
    partial = tmp_path / "partial"
    shutil.copytree(out / "data", partial / "data")
    for name in ("prompting", *(u.id for u in all_units(get_scale("tiny")) if u.group == "h2")):
        (partial / "data" / f"{name}.json").unlink()
    from pact.reproduce.report import write_report

    text = write_report(partial).read_text()
    assert "**incomplete**" in text
    h2_section = text.split("## H2")[1].split("## ")[0]
    assert "**Pending**" in h2_section and "h2.joint.n2" in h2_section
    assert "| Prompting: straight prompts give straighter courses | pending |" in text
    assert "## H1: PACT representation vs training from scratch" in text and "h1_convergence.png" in text


def test_cli_report_only_and_bad_scale(tiny_run, tmp_path):
    import subprocess
    import sys

    out, _ = tiny_run

    def pact(*args: str) -> subprocess.CompletedProcess:
        cmd = [sys.executable, "-m", "pact", "reproduce", *args]
        return subprocess.run(cmd, capture_output=True, text=True, timeout=120)

    done = pact("--report-only", "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert f"wrote {out / REPORT}" in done.stdout
    bad = pact("--scale", "huge", "--out", str(tmp_path))
    assert bad.returncode == 2 and "--scale must be" in bad.stderr
    empty = pact("--report-only", "--out", str(tmp_path))
    assert empty.returncode == 2 and "no results" in empty.stderr


def test_results_stored_under_the_odometry_heads_old_name_are_read_under_the_new_one(tmp_path):
    """docs/results/data keeps its files from before the rename (h1.localization.*.json)."""
    store = ResultStore(tmp_path)
    store.put("h1.localization.pact-F.n10", {"value": 1.5}, 2.0)
    store.write_manifest({"units": {"h1.localization.pact-F.n10": {}}})
    assert store.has("h1.odometry.pact-F.n10") and store.get("h1.odometry.pact-F.n10")["result"] == {"value": 1.5}
    assert list(store.all()) == ["h1.odometry.pact-F.n10"] and list(store.manifest()["units"]) == list(store.all())


@pytest.mark.parametrize(("deep_offset", "word"), [(-1.0, "holds"), (+1.0, "contradicted"), (0.0, "inconclusive")])
def test_model_size_crash_claim_is_read_from_deployments_under_the_interval_rule(tiny_run, tmp_path, deep_offset, word):
    """The deepest depth's per-deployment metres against the shallowest's, paired by start: shorter
    at every start holds, longer at every start is contradicted, the same metres is a tie."""
    import shutil

    from pact.reproduce.report import write_report

    out, _ = tiny_run
    copy = tmp_path / "copy"
    shutil.copytree(out / "data", copy / "data")
    store = ResultStore(copy)
    shallow_metres = [4.0, 9.0, 2.5, 7.0, 5.5, 3.0]
    for layers, offset in zip(get_scale("tiny").layers, (0.0, deep_offset), strict=True):
        record = store.get(model_size.closed_loop_id(layers))
        metres = [m + offset for m in shallow_metres]
        record["result"]["closed_loop"]["paper_way"] |= {"metres": metres, "metres_mean": sum(metres) / len(metres)}
        store.put(model_size.closed_loop_id(layers), record["result"], record["wall_s"])
    text = write_report(copy).read_text()
    row = next(ln for ln in text.splitlines() if ln.startswith("| Model size: deeper models crash earlier"))
    assert f"**{word}**" in row
    assert "over 6 deployments from the same starts" in text
