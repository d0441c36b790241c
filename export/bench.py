"""`pact export bench`: per-graph latency of ONNX Runtime vs PyTorch eager.

Random-weight models of a preset (latency does not depend on the weights) at several trunk
depths. Only the trunk depends on the depth, so the tokenizer and heads are timed once. Each
cell is the median of ``repeats`` runs after a warm-up, runtimes interleaved, with the thread count
given (1 by default: the serving layout gives each process one intra-op thread).

ORT sessions come from ``export.bundle.load_bundle``, so the options are the ones served.
Variants add the optional speed-ups of ``export.optimize`` for the tokenizer and the trunk
(the two graphs the backbone runs per scan); ``run_accuracy`` measures what they cost.
The ``bf16`` variant is the AOTInductor package ``pact export --bf16`` writes (``export.compiled``):
bfloat16 on this CPU's AMX units, which ONNX Runtime's CPU provider lacks.
"""

from __future__ import annotations

import json
import os
import statistics
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
from rich.console import Console
from rich.table import Table
from tqdm import tqdm

from export.bundle import load_bundle
from export.exporter import export_bundle
from export.modules import graph_modules
from export.optimize import VARIANTS, variant_graph
from export.spec import HEAD_GRAPHS, VARIANT_GRAPHS
from export.verify import random_inputs
from model.configuration_pact import preset
from model.modeling_pact import PactModel


def interleaved_ms(fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Median ms of each callable, run in alternating rounds so that load from other processes
    (this machine is shared) hits every runtime alike rather than whichever ran during a burst."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(t) for name, t in times.items()}


RUNTIME_LABELS = {"torch": "PyTorch eager", "ort": "ORT fp32", "bf16": "AOTInductor bf16"}


def runtime_label(runtime: str) -> str:
    return RUNTIME_LABELS.get(runtime, f"ORT {runtime}")


def _torch_call(module: torch.nn.Module, args: tuple[np.ndarray, ...]) -> Callable[[], object]:
    tensors = tuple(torch.from_numpy(a) for a in args)

    def run():
        with torch.inference_mode():
            return module(*tensors)

    return run


def run_benchmark(
    *,
    preset_name: str,
    layers: list[int],
    batches: list[int],
    threads: int,
    repeats: int,
    variants: list[str],
    out: Path | None = None,
    tokenizer: str | None = None,
) -> list[dict]:
    """Time every (graph, depth, batch, runtime) cell, print the table, return the rows; with
    ``out``, also write ``bench.json`` and a plot ``bench.png`` of trunk latency vs depth there.
    ``tokenizer`` replaces the preset's LiDAR tokenizer (``PactConfig.lidar_tokenizer``)."""
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {', '.join(unknown)}; choose from {', '.join(VARIANTS)}")
    torch.set_num_threads(threads)
    rng = np.random.default_rng(0)
    rows: list[dict] = []
    cells = [("tokenizer", layers[0], b) for b in batches] + [("trunk", n, b) for n in layers for b in batches]
    cells += [(h, layers[0], b) for h in HEAD_GRAPHS for b in batches]
    progress = tqdm(total=len(cells), desc="bench", unit="cell")
    overrides = {} if tokenizer is None else {"lidar_tokenizer": tokenizer}
    with tempfile.TemporaryDirectory(prefix="pact-bench-") as tmp:
        for n_layer in layers:
            torch.manual_seed(0)
            model = PactModel(preset(preset_name, n_layer=n_layer, **overrides)).eval()
            bundle_dir = export_bundle(model, Path(tmp) / f"L{n_layer}", verify=False, bf16="bf16" in variants)
            bundle = load_bundle(bundle_dir, intra_op_threads=threads, cache=False)
            modules = graph_modules(model)
            names = ["trunk"] if n_layer != layers[0] else ["tokenizer", "trunk", *HEAD_GRAPHS]
            extra = {
                (name, v): variant_graph(bundle, name, v, threads)
                for name in names
                if name in VARIANT_GRAPHS
                for v in variants
                if v != "fp32"
            }
            for name in names:
                for batch in batches:
                    args = random_inputs(model.cfg, batch, rng)[name]
                    fns = {"torch": _torch_call(modules[name], args), "ort": partial(bundle.graphs[name], *args)}
                    fns |= {v: partial(g, *args) for (graph_name, v), g in extra.items() if graph_name == name}
                    row = {"graph": name, "layers": n_layer if name == "trunk" else None, "batch": batch}
                    row |= interleaved_ms(fns, repeats)
                    rows.append(row)
                    progress.update()
    progress.close()
    extra = [v for v in variants if v != "fp32"]
    label = preset_name if tokenizer is None else f"{preset_name} ({tokenizer} tokenizer)"
    _print_table(rows, label, threads, repeats, extra)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        meta = {"preset": preset_name, "tokenizer": tokenizer, "threads": threads, "repeats": repeats}
        meta["load_average"] = os.getloadavg()
        (out / "bench.json").write_text(json.dumps({**meta, "rows": rows}, indent=2) + "\n")
        _plot(rows, ["torch", "ort", *extra], out / "bench.png", preset_name)
    return rows


def _plot(rows: list[dict], runtimes: list[str], path: Path, preset_name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    trunk = [r for r in rows if r["graph"] == "trunk"]
    batches = sorted({r["batch"] for r in trunk})
    fig, axes = plt.subplots(1, len(batches), figsize=(4 * len(batches), 3.5), squeeze=False)
    for ax, batch in zip(axes[0], batches, strict=True):
        cells = sorted((r for r in trunk if r["batch"] == batch), key=lambda r: r["layers"])
        for runtime in runtimes:
            label = runtime_label(runtime)
            ax.plot([r["layers"] for r in cells], [r[runtime] for r in cells], marker="o", label=label)
        ax.set(title=f"trunk, batch {batch}", xlabel="layers", ylabel="ms (median)")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.suptitle(f"PACT trunk latency, preset {preset_name} (shared 2-core machine)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _print_table(rows: list[dict], preset_name: str, threads: int, repeats: int, extra: list[str]) -> None:
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    title = f"latency, ms (median of {repeats}), preset {preset_name}, {threads} thread(s), load average {load}"
    table = Table(title=title)
    titles = [runtime_label(v) for v in extra]
    for column in ("graph", "layers", "batch", "torch eager", "ORT fp32", "speed-up", *titles):
        table.add_column(column, justify="right")
    for row in rows:
        cells = [
            row["graph"],
            "-" if row["layers"] is None else str(row["layers"]),
            str(row["batch"]),
            f"{row['torch']:.3f}",
            f"{row['ort']:.3f}",
            f"{row['torch'] / row['ort']:.1f}x",
        ]
        cells += [f"{row[v]:.3f}" if v in row else "" for v in extra]
        table.add_row(*cells)
    Console(width=140).print(table)


ACCURACY_COLUMNS = {  # row key -> (column title, format)
    "token_cos_min": ("token cos min", ".6f"),
    "embedding_cos_mean": ("emb cos mean", ".6f"),
    "embedding_cos_min": ("emb cos min", ".6f"),
    "embedding_max_abs_diff": ("emb max|d|", ".3g"),
    "action_mae": ("action MAE vs fp32", ".3g"),
    "action_mean_abs": ("mean |action|", ".3g"),
    "ate_vs_fp32_m": ("ATE vs fp32 m", ".3g"),
    "path_length_m": ("path m", ".3g"),
    "action_mae_vs_expert_fp32": ("fp32 MAE vs expert", ".4g"),
    "action_mae_vs_expert": ("MAE vs expert", ".4g"),
    "ate_fp32_m": ("fp32 ATE m", ".4g"),
    "ate_m": ("ATE m", ".4g"),
}


def run_accuracy(
    *,
    preset_name: str,
    layers: list[int],
    variants: list[str],
    checkpoint: Path | None,
    data: Path | None = None,
    steps: int = 64,
) -> list[dict]:
    """Print and return the accuracy of each variant against fp32 ORT (``export.optimize.accuracy``),
    on a realistic drive or, with ``data``, on a recorded episode (then also against the expert
    and the recorded poses)."""
    from export.optimize import accuracy
    from export.verify import load_recording

    rows = []
    with tempfile.TemporaryDirectory(prefix="pact-acc-") as tmp:
        sources = []
        if checkpoint is not None:
            from model.checkpoint import load_checkpoint

            sources.append((f"checkpoint {checkpoint.name}", load_checkpoint(checkpoint)[0]))
        else:
            for n_layer in layers:
                torch.manual_seed(0)
                sources.append((f"{preset_name} L{n_layer} random", PactModel(preset(preset_name, n_layer=n_layer))))
        for label, model in tqdm(sources, desc="accuracy", unit="model"):
            recording = None if data is None else load_recording(data, model.cfg)
            path = export_bundle(model.eval(), Path(tmp) / f"b{len(rows)}", verify=False, bf16="bf16" in variants)
            bundle = load_bundle(path, cache=False)
            for row in accuracy(model, bundle, [v for v in variants if v != "fp32"], recording=recording, steps=steps):
                rows.append({"model": label, **row})
    title = f"optional speed-ups vs fp32 ORT ({rows[0]['inputs']}, {rows[0]['steps']} steps)" if rows else "no rows"
    table = Table(title=title)
    keys = [key for key in ACCURACY_COLUMNS if any(key in row for row in rows)]
    for column in ("model", "variant", *(ACCURACY_COLUMNS[key][0] for key in keys)):
        table.add_column(column, justify="right")
    for row in rows:
        cells = [format(row[key], ACCURACY_COLUMNS[key][1]) if key in row else "" for key in keys]
        table.add_row(row["model"], row["variant"], *cells)
    Console(width=200).print(table)
    return rows
