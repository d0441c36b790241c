"""`pact export bench`: every graph gets a cell per runtime asked for, the bf16 packages included."""

from __future__ import annotations

import json

from export_fixtures import HAS_CXX

from export.bench import run_benchmark
from export.spec import HEAD_GRAPHS, VARIANT_GRAPHS


def test_bench_times_every_graph_in_every_runtime_and_writes_its_files(tmp_path):
    extra = "bf16" if HAS_CXX else "int8"  # bf16 needs g++ (see export_fixtures)
    rows = run_benchmark(preset_name="small", layers=[1], batches=[2], threads=1, repeats=1,
                         variants=["fp32", extra], out=tmp_path)  # fmt: skip
    assert [r["graph"] for r in rows] == ["tokenizer", "trunk", *HEAD_GRAPHS]
    for row in rows:
        runtimes = ("torch", "ort", extra) if row["graph"] in VARIANT_GRAPHS else ("torch", "ort")
        assert all(row[k] > 0 for k in runtimes), row
    assert len(json.loads((tmp_path / "bench.json").read_text())["rows"]) == len(rows)
    assert (tmp_path / "bench.png").stat().st_size > 0
