"""`pact data import|export|record` and `pact view live`: robot logs in and out (docs/data.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def _fail(message: str) -> None:
    typer.secho(message, fg="red", err=True)
    raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    """Add `pact data ...` and `pact view ...` to ``app``."""
    data = typer.Typer(help="Robot logs in and out: ROS bags into datasets, datasets and served robots into MCAP.")
    view = typer.Typer(help="Watch served robots in Foxglove.")
    app.add_typer(data, name="data")
    app.add_typer(view, name="view")

    @data.command("import")
    def import_cmd(
        bag: Path = typer.Argument(..., help="ROS 1 .bag (or a folder of them), ROS 2 bag (sqlite3 or MCAP)"),
        out: Path = typer.Option(..., "--out", help="new dataset directory (must not exist or be empty)"),
        scan_topic: str = typer.Option("/scan", help="sensor_msgs/LaserScan topic"),
        cmd_topic: str = typer.Option("/ackermann_cmd", help="AckermannDrive(Stamped) or Twist(Stamped) topic"),
        odom_topic: str = typer.Option(None, help="nav_msgs/Odometry topic for the poses"),
        tf: str = typer.Option(None, "--tf", help="poses from /tf instead: the robot's frame (e.g. base_link)"),
        map_yaml: Path = typer.Option(None, "--map", help="map_server YAML to render local-map labels from"),
        speed_from: str = typer.Option("cmd", help="speed from the command (cmd) or the pose stream (odom)"),
        max_gap: float = typer.Option(3.0, help="split episodes where no scan came for this many periods"),
        max_jump: float = typer.Option(1.0, help="split episodes where the pose jumps more than this (m)"),
        min_steps: int = typer.Option(8, min=1, help="drop episodes shorter than this"),
        wheelbase: float = typer.Option(None, help="m, for Twist commands (default: the simulated car's)"),
        progress: bool = typer.Option(True, help="show a progress bar"),
    ) -> None:
        """Import a bag's scans, commands and poses as a dataset (one step per scan).

        A scan's action is the newest command stamped before the next scan; poses are
        interpolated at each scan's stamp; scans are resampled onto the model's 720-beam
        layout. Prints a JSON summary: episodes, steps, topics, what was dropped and why.
        """
        from clients.logs.bagread import BagError
        from clients.logs.importer import ImportSettings, import_bag
        from sim.dataset import DatasetError
        from sim.maps import MapError

        options = dict(scan_topic=scan_topic, cmd_topic=cmd_topic, odom_topic=odom_topic, tf_frame=tf,
                       map_yaml=str(map_yaml) if map_yaml else None, speed_from=speed_from, max_gap_periods=max_gap,
                       max_jump_m=max_jump, min_steps=min_steps)  # fmt: skip
        if wheelbase is not None:
            options["wheelbase"] = wheelbase
        try:
            summary = import_bag(ImportSettings(bag=str(bag), out=str(out), **options), progress=progress)
        except (BagError, DatasetError, MapError, ValueError, FileNotFoundError) as err:
            _fail(f"cannot import {bag}: {err}")
        typer.echo(json.dumps(summary, indent=2))
        if summary["stopped"]:
            typer.secho(f"the bag is damaged: imported what was readable; {summary['stopped']}", fg="yellow", err=True)
