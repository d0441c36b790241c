"""`pact export`: write a verified ONNX bundle from a checkpoint; `pact export bench` and
`pact export inspect` as subcommands of the same group.

Shape: `export` is a typer group whose callback does the export when no subcommand is given,
so `pact export --checkpoint RUN --out DIR` stays the one obvious command and the benchmark
lives beside it (`pact export bench`) rather than as a second top-level name.
"""

from __future__ import annotations

from pathlib import Path

import typer

from model.configuration_pact import LIDAR_TOKENIZERS

HEADS_DEFAULT = "policy,odometry,mapping"


def _split(values: list[str]) -> list[str]:
    """Accept `--heads a,b` and `--heads a --heads b` alike."""
    return [v.strip() for value in values for v in value.split(",") if v.strip()]


def register(app: typer.Typer) -> None:
    """Add `pact export` (with `bench` and `inspect`) to ``app``."""
    group = typer.Typer(
        help="Export a checkpoint to an ONNX bundle (tokenizer, trunk, heads), benchmark or inspect bundles.",
        no_args_is_help=False,
    )

    @group.callback(invoke_without_command=True)
    def export(
        ctx: typer.Context,
        checkpoint: Path = typer.Option(
            None, "--checkpoint", "-c", help="Run directory with config.json + model.safetensors (pact train)."
        ),
        out: Path = typer.Option(None, "--out", "-o", help="Bundle directory to write (replaced if it is a bundle)."),
        heads: list[str] = typer.Option(
            [HEADS_DEFAULT], "--heads", help="Heads to export, comma-separated: policy, odometry, mapping."
        ),
        data: Path = typer.Option(
            None, "--data", help="A dataset (pact sim record) whose recorded scans are added to the parity check."
        ),
        int8: bool = typer.Option(
            False, "--int8", help="Also write int8 tokenizer + trunk, with their accuracy vs fp32 in the manifest."
        ),
        bf16: bool = typer.Option(
            False,
            "--bf16",
            help="Also compile bf16 tokenizer + trunk (PyTorch AOTInductor, AMX) for THIS machine, with their "
            "accuracy vs fp32 in the manifest. Needs a C++ compiler; serve with --variant bf16. Only for a CPU with "
            "AMX or AVX512-BF16: elsewhere bf16 runs emulated, ~10x slower than fp32 (a warning says so).",
        ),
        name: str = typer.Option(
            None, "--name", help="Model name a model repository serves it as (with --version; pact up --models)."
        ),
        version: str = typer.Option(
            None, "--version", help="Its version, e.g. 2 (write it to DIR/NAME/VERSION for pact up --models DIR)."
        ),
    ) -> None:
        """Export RUN to a bundle of ONNX graphs + manifest.json, verified against PyTorch.

        Every graph is compared with PyTorch eager on random and realistic inputs (and recorded
        scans with --data) at batch 1 and 32; if any differs by more than 1e-4, nothing is
        written and the command fails.
        """
        if ctx.invoked_subcommand is not None:
            return
        if checkpoint is None or out is None:
            typer.echo(ctx.get_help())
            raise typer.Exit(0 if checkpoint is None and out is None else 2)
        from export.exporter import ExportError, export_bundle
        from export.identity import check_name_version
        from export.verify import ParityError
        from model.checkpoint import CheckpointError, load_checkpoint

        identity = None
        if (name is None) != (version is None):
            typer.echo("error: --name and --version go together", err=True)
            raise typer.Exit(2)
        if name is not None:
            try:
                check_name_version(name, version)
                identity = (name, version)
            except ValueError as err:
                typer.echo(f"error: {err}", err=True)
                raise typer.Exit(2) from None
        try:
            model, metrics = load_checkpoint(checkpoint)
            path = export_bundle(
                model, out, heads=_split(heads), metrics=metrics, data=data, int8=int8, bf16=bf16, identity=identity
            )
        except (CheckpointError, ExportError, ParityError) as err:
            typer.secho(f"export failed: {err}", fg="red", err=True)
            raise typer.Exit(1) from None
        _print_summary(path)

    @group.command("inspect")
    def inspect(
        bundle: Path = typer.Argument(..., help="Bundle directory."),
        variant: str = typer.Option("fp32", help="Check the fp32 graphs, or the int8 or bf16 tokenizer + trunk."),
    ) -> None:
        """Validate a bundle the way the server loads it (hashes, opset, shapes) and summarise it."""
        from export.bundle import BundleError, load_bundle

        try:
            load_bundle(bundle, cache=False, variant=variant)
        except BundleError as err:
            typer.secho(f"invalid bundle: {err}", fg="red", err=True)
            raise typer.Exit(1) from None
        _print_summary(bundle)

    @group.command("bench")
    def bench(
        layers: str = typer.Option("3,6,12,24", help="Trunk depths of the paper preset to benchmark."),
        batches: str = typer.Option("1,8,32", help="Batch sizes."),
        preset_name: str = typer.Option("paper", "--preset", help="Model preset (random weights)."),
        tokenizer: str = typer.Option(
            None, "--tokenizer", help=f"LiDAR tokenizer instead of the preset's: {' | '.join(LIDAR_TOKENIZERS)}."
        ),
        threads: int = typer.Option(1, help="ONNX Runtime intra-op threads and torch threads."),
        repeats: int = typer.Option(20, help="Timed runs per cell (after warm-up); the median is reported."),
        variants: str = typer.Option(
            "fp32",
            help="Variants to add: fused (ORT transformer fusion), int8 (ORT dynamic quantization), "
            "bf16 (AOTInductor, what `pact export --bf16` writes; compiling adds ~1 min per depth).",
        ),
        accuracy: bool = typer.Option(
            False, "--accuracy", help="Instead of latency, measure each variant's accuracy against fp32."
        ),
        checkpoint: Path = typer.Option(
            None, "--checkpoint", "-c", help="With --accuracy: a trained run instead of random weights."
        ),
        out: Path = typer.Option(None, "--out", "-o", help="Also write bench.json and bench.png to this directory."),
        data: Path = typer.Option(
            None, "--data", help="With --accuracy: measure on a recorded episode of this dataset (vs expert, poses)."
        ),
        steps: int = typer.Option(64, help="With --accuracy: trajectory length (windows) to measure on."),
    ) -> None:
        """Per-graph latency (ms, median) of ONNX Runtime vs PyTorch eager on random-weight models.

        With --accuracy, the token / embedding cosine, action MAE and odometry ATE of each
        variant (fused, int8, bf16) against fp32 ONNX Runtime instead.
        """
        from export.bench import run_accuracy, run_benchmark

        if accuracy:
            run_accuracy(
                preset_name=preset_name,
                layers=[int(x) for x in _split([layers])],
                variants=_split([variants]),
                checkpoint=checkpoint,
                data=data,
                steps=steps,
            )
            return
        run_benchmark(
            preset_name=preset_name,
            tokenizer=tokenizer,
            layers=[int(x) for x in _split([layers])],
            batches=[int(x) for x in _split([batches])],
            threads=threads,
            repeats=repeats,
            variants=_split([variants]),
            out=out,
        )

    app.add_typer(group, name="export")


def _print_summary(path: Path) -> None:
    import json

    from rich.console import Console
    from rich.table import Table

    manifest = json.loads((path / "manifest.json").read_text())
    table = Table(title=f"bundle {path} (preset {manifest['preset']}, opset {manifest['opset']})")
    for column in ("graph", "inputs", "outputs", "MB", "max |ORT - torch|"):
        table.add_column(column)
    worst: dict[str, float] = {}
    for case in manifest.get("verification", {}).get("cases", []):
        worst[case["graph"]] = max(worst.get(case["graph"], 0.0), case["max_abs_diff"])

    def fmt(tensors: list[dict]) -> str:
        return ", ".join(t["name"] + "[" + ",".join(map(str, t["shape"])) + "]" for t in tensors)

    for name, entry in manifest["graphs"].items():
        diff = f"{worst[name]:.2g}" if name in worst else "-"
        table.add_row(name, fmt(entry["inputs"]), fmt(entry["outputs"]), f"{entry['bytes'] / 1e6:.2f}", diff)
    console = Console()
    console.print(table)
    for variant, info in manifest.get("variants", {}).items():
        acc = info["accuracy_vs_fp32"]
        console.print(
            f"variant {variant}: {', '.join(info['graphs'])}; embedding cosine vs fp32 "
            f"min {acc['embedding_cos_min']:.5f}, mean {acc['embedding_cos_mean']:.5f}"
        )
