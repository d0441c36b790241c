"""`pact reproduce`: run the paper's experiments on our simulator and write docs/results/REPORT.md."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import typer

# Where each modality's report and work go unless --out / --work-dir say otherwise.
DEFAULT_DIRS = {
    "lidar": (Path("docs/results"), Path("runs/reproduce")),
    "rgb": (Path("docs/results/habitat"), Path("runs/reproduce_rgb")),
}


def register(app: typer.Typer) -> None:
    @app.command("reproduce")
    def reproduce(
        modality: str = typer.Option(
            "lidar", help="lidar: the MuSHR rows (all groups) | rgb: the Habitat rows (pretrain, h1, h2, h3)"
        ),
        out: Path = typer.Option(
            None,
            help="REPORT.md, figures, and the result JSONs (data/) [default: docs/results; rgb: docs/results/habitat]",
        ),
        scale: str = typer.Option(
            "default", help="tiny (~1 min, tests) | default (~1 h on a quiet 2-core CPU) | large (4x) | a multiplier"
        ),
        seed: int = typer.Option(0, help="seeds the recording, model init, batches and dropout"),
        work_dir: Path = typer.Option(
            None,
            help="recorded data and training runs (checkpoints, resumable) [default: runs/reproduce; rgb: "
            "runs/reproduce_rgb]",
        ),
        data: Path = typer.Option(None, help="use this recorded dataset instead of recording WORK_DIR/data"),
        only: list[str] = typer.Option(
            None, help="run only these groups (repeatable): pretrain h1 h2 h3 model_size prompting attention"
        ),
        report_only: bool = typer.Option(False, help="rewrite REPORT.md and the figures from OUT/data/*.json"),
        estimate: bool = typer.Option(True, help="time a few training steps first and print the estimate"),
        threads: int = typer.Option(1, help="PyTorch threads (1 is faster on a shared machine; 2 on a quiet one)"),
    ) -> None:
        """Reproduce PACT's claims (H1-H3, model size, K, prompting, attention) as a report with figures.

        `--modality rgb` runs the Habitat rows (H1-H3 on the first-person RGB stand-in, sim/habitat)
        into their own report (docs/results/habitat/REPORT.md).

        Resumable: each finished experiment is a JSON under OUT/data/; run the same command again
        after a kill and it continues (training runs resume from their last checkpoint).
        """
        from pact.reproduce.report import write_report

        if modality not in DEFAULT_DIRS:
            typer.echo(f"error: --modality must be one of {', '.join(DEFAULT_DIRS)}, got {modality!r}", err=True)
            raise typer.Exit(code=2)
        out = out or DEFAULT_DIRS[modality][0]
        work_dir = work_dir or DEFAULT_DIRS[modality][1]
        if report_only:
            try:
                typer.echo(f"wrote {write_report(out)}")
            except FileNotFoundError as err:
                typer.echo(f"error: {err}", err=True)
                raise typer.Exit(code=2) from None
            return
        from pact.reproduce.runner import ReproduceError
        from pact.reproduce.runner import reproduce as run
        from pact.reproduce.scale import get_scale

        try:
            sc = get_scale(scale, modality)
        except ValueError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(code=2) from None
        command = "pact " + shlex.join(sys.argv[1:]) if sys.argv[1:2] == ["reproduce"] else "pact reproduce"
        try:
            path = run(sc, out, work_dir, seed, data, only, estimate, command, threads)
        except ReproduceError as err:
            typer.echo(f"error: {err}", err=True)
            raise typer.Exit(code=2) from None
        typer.echo(f"wrote {path}")
