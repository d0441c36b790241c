"""`pact export bench`: every graph gets a cell per runtime asked for, bf16 included."""

from __future__ import annotations

import json

from export.bench import run_benchmark
from export.spec import HEAD_GRAPHS


def test_bench_times_every_graph_in_every_runtime_and_writes_its_files(tmp_path):
    rows = run_benchmark(preset_name="small", layers=[1], batches=[2], threads=1, repeats=1, variants=["fp32"],
                         out=tmp_path, torch_bf16=True)  # fmt: skip
    assert [r["graph"] for r in rows] == ["tokenizer", "trunk", *HEAD_GRAPHS]
    for row in rows:
        assert all(row[k] > 0 for k in ("torch", "ort", "torch bf16")), row
    assert len(json.loads((tmp_path / "bench.json").read_text())["rows"]) == len(rows)
    assert (tmp_path / "bench.png").stat().st_size > 0
