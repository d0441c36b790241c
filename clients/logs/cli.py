"""`pact data import|export|floorplan|relabel|record` and `pact view live`: robot logs in and out (docs/data.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from server.transport import DEFAULT_ENDPOINT


def _fail(message: str) -> None:
    typer.secho(message, fg="red", err=True)
    raise typer.Exit(2)


def register(app: typer.Typer) -> None:
    """Add `pact data ...` and `pact view ...` to ``app``."""
    data = typer.Typer(help="Robot logs in and out: ROS bags into datasets, datasets and served robots into MCAP.")
    view = typer.Typer(help="Watch served robots in Foxglove.")
    app.add_typer(data, name="data")
    app.add_typer(view, name="view")

    from clients.logs.scanmap import RESOLUTION_M
    from clients.logs.source import MAX_JUMP_M, MIN_DISTINCT_STAMPS
    from clients.logs.splits import FORMAT_RULE, MIN_EPISODES

    jumps = ", ".join(f"{v:g} m for a {k}" for k, v in MAX_JUMP_M.items())

    @data.command("import")
    def import_cmd(
        bag: Path = typer.Argument(
            ..., help="ROS 1 .bag (or a folder of them), ROS 2 bag folder (sqlite3 or MCAP), or a CARMEN log (or .gz)"
        ),
        out: Path = typer.Option(..., "--out", help="new dataset directory (must not exist or be empty)"),
        scan_topic: str = typer.Option("/scan", help="sensor_msgs/LaserScan topic"),
        cmd_topic: str = typer.Option("/ackermann_cmd", help="AckermannDrive(Stamped) or Twist(Stamped) topic"),
        odom_topic: str = typer.Option(None, help="nav_msgs/Odometry topic for the poses"),
        tf: str = typer.Option(None, "--tf", help="poses from /tf instead: the robot's frame (e.g. base_link)"),
        map_yaml: Path = typer.Option(None, "--map", help="map_server YAML to render local-map labels from"),
        map_from_scans: bool = typer.Option(
            False,
            "--map-from-scans",
            help="render the local-map labels from an occupancy grid of the log's own scans at their poses "
            "(SLAM-corrected poses; returns and free space up to the local map's half diagonal), saved as the "
            "dataset's map.yaml; unobserved cells stay unknown (docs/data.md)",
        ),
        map_resolution: float = typer.Option(
            None, help=f"m, the cells of the --map-from-scans grid (default {RESOLUTION_M})"
        ),
        scan_rate: float = typer.Option(
            None,
            "--scan-rate",
            help="CARMEN logs whose stamps carry no time (fewer than "
            f"{MIN_DISTINCT_STAMPS:.0%} of the scans with a stamp of their own): take time from the file order "
            "instead, scan i at i / HZ seconds",
        ),
        speed_from: str = typer.Option("cmd", help="speed from the command (cmd) or the pose stream (odom)"),
        max_gap: float = typer.Option(3.0, help="split episodes where no scan came for this many periods"),
        max_jump: float = typer.Option(
            None, help=f"split episodes where the pose jumps more than this (m; default {jumps})"
        ),
        min_steps: int = typer.Option(8, min=1, help="drop episodes shorter than this"),
        episode_seconds: float = typer.Option(
            None, help="also cut episodes every this many seconds of log (default: one episode per log segment)"
        ),
        holdout: float = typer.Option(
            None,
            help=f"hold out about this fraction of the episodes each as val and test, spread evenly over the "
            f"log (at least one each from {MIN_EPISODES} episodes; docs/data.md); default: {FORMAT_RULE}",
        ),
        wheelbase: float = typer.Option(None, help="m, for Twist commands (default: the simulated car's)"),
        robot: str = typer.Option(
            "car",
            help="car: each action is a steering angle (a Twist's through --wheelbase); diffdrive: the command's "
            "(v, omega) as given, for a differential-drive robot's /cmd_vel or CARMEN's tv/rv (docs/data.md)",
        ),
        progress: bool = typer.Option(True, help="show a progress bar"),
    ) -> None:
        """Import a bag's or a CARMEN log's scans, commands and poses as a dataset (one step per scan).

        A scan's action is the newest command stamped before the next scan; poses are
        interpolated at each scan's stamp; scans keep the sensor's own beam layout. Prints a
        JSON summary: episodes, steps, splits, topics, what was dropped and why.
        """
        from clients.logs.bagread import BagError
        from clients.logs.importer import ImportSettings, import_bag
        from sim.dataset import NO_ACTIONS, DatasetError
        from sim.maps import MapError

        options = dict(scan_topic=scan_topic, cmd_topic=cmd_topic, odom_topic=odom_topic, tf_frame=tf,
                       map_yaml=str(map_yaml) if map_yaml else None, speed_from=speed_from, max_gap_periods=max_gap,
                       max_jump_m=max_jump, min_steps=min_steps, episode_seconds=episode_seconds,
                       holdout=holdout, map_from_scans=map_from_scans, map_resolution=map_resolution,
                       scan_rate_hz=scan_rate, robot=robot)  # fmt: skip
        if wheelbase is not None:
            options["wheelbase"] = wheelbase
        try:
            settings = ImportSettings(bag=str(bag), out=str(out), **options)
            summary = import_bag(settings, progress=progress)
        except (BagError, DatasetError, MapError, ValueError, FileNotFoundError) as err:
            _fail(f"cannot import {bag}: {err}")
        typer.echo(json.dumps(summary, indent=2))
        if summary["stopped"]:
            typer.secho(f"the log is damaged: imported what was readable; {summary['stopped']}", fg="yellow", err=True)
        if not summary["splits"]["val"] or not summary["splits"]["test"]:
            typer.secho("no val or test episode: --holdout F holds some out (docs/data.md)", fg="yellow", err=True)
        if summary["action_source"] == NO_ACTIONS:
            typer.secho("the log records no commands or velocities: every action is zero", fg="yellow", err=True)

    @data.command("export")
    def export_cmd(
        dataset: Path = typer.Argument(..., help="dataset directory (pact sim record, pact data import)"),
        episode: int = typer.Option(0, "--episode", min=0, help="episode index (in name order)"),
        out: Path = typer.Option(..., "--out", help="MCAP file to write (e.g. ep.mcap)"),
    ) -> None:
        """Write one episode as MCAP (ROS 2 LaserScan, Odometry + /tf, OccupancyGrid, Ackermann)
        for Foxglove: scan, path and local map in odom -> base_link."""
        from clients.logs.export import export_episode
        from sim.dataset import DatasetError

        try:
            summary = export_episode(dataset, episode, out)
        except (DatasetError, IndexError) as err:
            _fail(f"cannot export episode {episode} of {dataset}: {err}")
        typer.echo(json.dumps(summary, indent=2))

    @data.command("floorplan")
    def floorplan_cmd(
        dataset: Path = typer.Argument(..., help="dataset with good (SLAM) poses, e.g. from pact data import"),
        out: Path = typer.Option(..., "--out", help="map_server YAML to write (its PNG beside it)"),
        resolution: float = typer.Option(RESOLUTION_M, "--resolution", help="metres per cell"),
    ) -> None:
        """Draw the building a log was recorded in as a floor plan the simulator drives in
        (`pact sim record --map OUT`): walls where the scans returned, free where they passed,
        unknown (a wall to the simulator) elsewhere."""
        from clients.logs.floorplan import floorplan_from_dataset
        from clients.logs.scanmap import check_resolution
        from sim.dataset import DatasetError
        from sim.maps import FREE, OCCUPIED, save_map

        try:
            check_resolution(resolution)
            plan, scans = floorplan_from_dataset(dataset, resolution=resolution)
        except (DatasetError, ValueError) as err:
            _fail(f"cannot draw a floor plan from {dataset}: {err}")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            save_map(plan, out)
        except OSError as err:
            _fail(f"cannot write {out}: {err}")
        height, width = (n * plan.resolution for n in plan.shape)
        summary = {"map": str(out), "scans": scans, "size_m": [round(width, 2), round(height, 2)],
                   "free": round(float((plan.grid == FREE).mean()), 3),
                   "occupied": round(float((plan.grid == OCCUPIED).mean()), 3),
                   "next": f"pact sim record --map {out} --episodes N --out DIR"}  # fmt: skip
        typer.echo(json.dumps(summary, indent=2))

    @data.command("relabel")
    def relabel_cmd(
        dataset: Path = typer.Argument(..., help="dataset directory (pact sim record or pact data import)"),
    ) -> None:
        """Redraw a dataset's local-map labels from its own map.yaml and poses, for a dataset drawn
        with an earlier label convention (training and pact eval refuse one; docs/sim.md)."""
        from sim.dataset import DatasetError
        from sim.relabel import relabel

        try:
            drawn = relabel(dataset)
        except DatasetError as err:
            _fail(str(err))
        typer.echo(json.dumps({"dataset": str(dataset), "maps": drawn}, indent=2))

    @data.command("record")
    def record_cmd(
        out: Path = typer.Option(..., "--out", help="MCAP file to write (e.g. run.mcap)"),
        robot: list[str] = typer.Option([], "--robot", help="robot id(s) to record (default: every robot)"),
        duration: float = typer.Option(None, help="seconds to record (default: until Ctrl-C)"),
        connect: list[str] = typer.Option([DEFAULT_ENDPOINT], help="Zenoh endpoint(s) of the server"),
    ) -> None:
        """Record served robots' traffic over Zenoh into MCAP: scan, action, pose, predicted
        local map and per-stage latency; Ctrl-C (or --duration) finishes the file."""
        from clients.logs.recorder import Recorder
        from server.protocol import ProtocolError
        from server.transport import ZenohOptions

        try:
            recorder = Recorder(out, robot or None, ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=connect))
        except (ProtocolError, ValueError) as err:
            _fail(f"cannot record: {err}")
        wait(duration)
        recorder.close()
        typer.echo(json.dumps({"out": str(out), "messages": recorder.counts}, indent=2))

    @view.command("live")
    def live_cmd(
        port: int = typer.Option(
            8765, help="WebSocket port on 127.0.0.1 (Foxglove: open connection, ws://127.0.0.1:PORT)"
        ),
        robot: list[str] = typer.Option([], "--robot", help="robot id(s) to show (default: every robot)"),
        duration: float = typer.Option(None, help="seconds to serve (default: until Ctrl-C)"),
        connect: list[str] = typer.Option([DEFAULT_ENDPOINT], help="Zenoh endpoint(s) of the server"),
    ) -> None:
        """Serve every robot's scan, pose, predicted map, action and latency live to Foxglove
        (a Foxglove WebSocket server on 127.0.0.1), straight from the Zenoh topics."""
        from clients.logs.liveview import LiveView
        from server.transport import ZenohOptions

        view_ = LiveView(port, robot or None, ZenohOptions(listen=["tcp/127.0.0.1:0"], connect=connect))
        typer.echo(f"Foxglove: open ws://127.0.0.1:{view_.port}", err=True)
        wait(duration)
        view_.close()


def wait(duration: float | None) -> None:
    """Block for ``duration`` seconds, or until Ctrl-C when None (Ctrl-C ends either early)."""
    import threading

    try:
        threading.Event().wait(duration)
    except KeyboardInterrupt:
        pass
