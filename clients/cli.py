"""`pact robot sim`, `pact robot replay` and `pact robot habitat`: robots that talk to a running PACT server.

All join the server's Zenoh network as a peer that connects to ``--connect`` (the backbone's
endpoint, ``server.transport.DEFAULT_ENDPOINT`` by default) and listens on an ephemeral
loopback port.
"""

from __future__ import annotations

from pathlib import Path

import typer

from server.transport import DEFAULT_ENDPOINT as DEFAULT_CONNECT  # light: zenoh loads only when used


def _options(mode: str, connect: list[str], listen: list[str]):
    """Peer mode listens on an ephemeral loopback port unless told otherwise; client mode (towards
    a router, e.g. the compose deployment) listens on nothing."""
    from server.transport import ZenohOptions

    if mode == "client":
        return ZenohOptions(mode="client", connect=connect)
    return ZenohOptions(mode="peer", listen=listen or ["tcp/127.0.0.1:0"], connect=connect)


def recording(out: Path | None, robot_id: str, options):
    """A recorder of ``robot_id``'s traffic into ``out`` while the block runs (nothing when None)."""
    from contextlib import nullcontext

    if out is None:
        return nullcontext()
    from clients.logs.recorder import Recorder

    return Recorder(out, [robot_id], options)


MODE = typer.Option("peer", "--mode", help="Zenoh mode: peer (next to the server) or client (towards a router)")


def register(app: typer.Typer) -> None:
    """Add `pact robot sim|replay|habitat` to ``app``."""
    robot = typer.Typer(
        help="Robot clients: a closed-loop simulated MuSHR car, a dataset replay, or the Habitat-style RGB agent."
    )
    app.add_typer(robot, name="robot")

    @robot.command("sim")
    def sim(
        map_source: str = typer.Option("procedural", "--map", help="map_server YAML, or 'procedural' (seeded office)"),
        duration: float = typer.Option(60.0, help="seconds to drive"),
        rate: float = typer.Option(13.0, help="LiDAR rate, Hz (the action deadline is one period)"),
        seed: int = typer.Option(0, help="seed of the map (procedural) and of starts and goals"),
        speed: float = typer.Option(2.5, help="car speed, m/s"),
        robot_id: str = typer.Option("sim-robot", "--robot-id", help="robot id: A-Z a-z 0-9 _ - (1-64 chars)"),
        mode: str = MODE,
        connect: list[str] = typer.Option([DEFAULT_CONNECT], help="Zenoh endpoint(s) of the server"),
        listen: list[str] = typer.Option([], help="Zenoh endpoint(s) to listen on (default: ephemeral loopback)"),
        report: Path = typer.Option(None, help="write drive.json, trajectory.png, local_maps.png into this folder"),
        record: Path = typer.Option(
            None,
            help="also record the served traffic (scan, action, pose, map, latency) "
            "to this MCAP file (Foxglove opens it)",
        ),
    ) -> None:
        """Drive the simulated car in closed loop on actions received over Zenoh.

        Each tick publishes a scan with the applied steering and waits up to one period for
        its action; a late action is counted and the last one received is applied instead.
        Prints metres driven, crashes, late actions, latency, odometry ATE and map MSE.
        """
        import json

        from clients.live import LiveLine
        from clients.robot import SimRobot
        from server.protocol import ProtocolError

        try:
            options = _options(mode, connect, listen)
            car = SimRobot(map_source, robot_id=robot_id, options=options, rate_hz=rate, seed=seed, speed=speed)
        except (ProtocolError, ValueError, OSError) as err:
            typer.secho(f"cannot start the robot: {err}", fg="red", err=True)
            raise typer.Exit(2) from None
        with car, recording(record, robot_id, _options(mode, connect, listen)), LiveLine(car.client, rate) as live:
            result = car.drive(duration, on_step=live.step)
        typer.echo(json.dumps(result.metrics(), indent=2))
        if result.e2e_ms["n"] == 0:
            typer.secho(f"no action arrived in {result.steps} scans: is the server reachable at {', '.join(connect)}?",
                        fg="red", err=True)  # fmt: skip
        if report is not None:
            from clients.report import write_drive_report

            write_drive_report(report, result, car.sim.map, {"map": map_source, "seed": seed, "rate_hz": rate})
            typer.echo(f"report written to {report}")
        if result.e2e_ms["n"] == 0:
            raise typer.Exit(1)

    @robot.command("replay")
    def replay_cmd(
        dataset: Path = typer.Argument(..., help="dataset directory (pact sim record)"),
        split: str = typer.Option("test", help="train, val, test, or 'all'"),
        episodes: int = typer.Option(None, help="replay at most this many episodes"),
        speed: float = typer.Option(
            1.0,
            help="playback speed relative to the recorded clock (above 2x, serve with pact serve backbone "
            "--max-rate-hz 0: by default it rejects a robot sending faster than twice the fastest served scanner)",
        ),
        robot_id: str = typer.Option("replay", "--robot-id", help="robot id: A-Z a-z 0-9 _ - (1-64 chars)"),
        mode: str = MODE,
        connect: list[str] = typer.Option([DEFAULT_CONNECT], help="Zenoh endpoint(s) of the server"),
        listen: list[str] = typer.Option([], help="Zenoh endpoint(s) to listen on (default: ephemeral loopback)"),
        json_out: Path = typer.Option(None, "--json", help="write the metrics here"),
    ) -> None:
        """Publish a recorded dataset at its native rate and compare the answers with it.

        Prints end-to-end latency, action MAE against the recorded expert, odometry ATE
        against the recorded poses and local-map MSE against the recorded ground truth.
        """
        import json

        from tqdm import tqdm

        from clients.replay import replay
        from clients.report import write_json
        from sim.dataset import DatasetError

        with tqdm(desc="scans", unit="scan") as bar:
            try:
                result = replay(
                    str(dataset),
                    robot_id=robot_id,
                    options=_options(mode, connect, listen),
                    split=None if split == "all" else split,
                    max_episodes=episodes,
                    speed=speed,
                    on_scan=lambda _seq: bar.update(),
                )
            except (DatasetError, ValueError) as err:
                typer.secho(f"cannot replay: {err}", fg="red", err=True)
                raise typer.Exit(2) from None
        typer.echo(json.dumps(result.metrics(), indent=2))
        if json_out is not None:
            write_json(json_out, result.metrics())

    @robot.command("habitat")
    def habitat(
        map_source: str = typer.Option("procedural", "--map", help="map_server YAML, or 'procedural' (seeded office)"),
        episodes: int = typer.Option(10, min=1, help="PointNav episodes to run"),
        seed: int = typer.Option(
            0, help="episode i's start and goal are HabitatSim(seed=SEED+i)'s (evaluation_rgb deploys from 10000)"
        ),
        map_seed: int = typer.Option(0, help="seed of a procedural map"),
        fov: float = typer.Option(90.0, help="camera horizontal field of view, degrees (as recorded)"),
        image_size: int = typer.Option(None, help="frame side in pixels (default: the served model's)"),
        encoding: str = typer.Option("png", help="frame compression on the wire: png (lossless, as trained) or jpeg"),
        quality: int = typer.Option(90, min=1, max=100, help="JPEG quality"),
        max_steps: int = typer.Option(500, min=1, help="step limit per episode (Habitat PointNav: 500)"),
        min_distance: float = typer.Option(3.0, help="least start-goal distance, m"),
        max_distance: float = typer.Option(10.0, help="largest start-goal distance, m"),
        timeout: float = typer.Option(2.0, help="seconds to wait for each frame's action before giving up the episode"),
        robot_id: str = typer.Option("habitat-agent", "--robot-id", help="robot id: A-Z a-z 0-9 _ - (1-64 chars)"),
        mode: str = MODE,
        connect: list[str] = typer.Option([DEFAULT_CONNECT], help="Zenoh endpoint(s) of the server"),
        listen: list[str] = typer.Option([], help="Zenoh endpoint(s) to listen on (default: ephemeral loopback)"),
        json_out: Path = typer.Option(None, "--json", help="write the metrics here"),
        report: Path = typer.Option(None, help="write agent.json, episodes.png, local_maps.png into this folder"),
    ) -> None:
        """Run the Habitat-style RGB agent closed loop on discrete actions received over Zenoh.

        Each step renders the first-person view, publishes it (JPEG or PNG) with the action
        applied after the previous frame, waits for that frame's action and applies it; an
        episode ends at stop or after --max-steps. Needs a server with an rgb/discrete bundle.
        Prints success rate, SPL, steps, latency, odometry ATE and map MSE.
        """
        import json

        from tqdm import tqdm

        from clients.habitat import AgentError, HabitatAgent
        from clients.report import write_json
        from server.protocol import ProtocolError
        from sim.simulator import SimError

        try:
            agent = HabitatAgent(
                map_source,
                robot_id=robot_id,
                options=_options(mode, connect, listen),
                image_size=image_size,
                fov_deg=fov,
                seed=seed,
                map_seed=map_seed,
                encoding=encoding,
                quality=quality,
                max_steps=max_steps,
                min_distance=min_distance,
                max_distance=max_distance,
                reply_timeout_s=timeout,
            )
        except (AgentError, ProtocolError, SimError, ValueError, OSError) as err:
            typer.secho(f"cannot start the agent: {err}", fg="red", err=True)
            raise typer.Exit(2) from None
        with agent, tqdm(desc="frames", unit="frame") as bar:
            try:
                result = agent.run(episodes, on_step=lambda *_: bar.update())
            except AgentError as err:
                typer.secho(f"cannot drive the agent: {err}", fg="red", err=True)
                raise typer.Exit(2) from None
        typer.echo(json.dumps(result.metrics(), indent=2))
        if json_out is not None:
            write_json(json_out, result.metrics())
        if report is not None:
            from clients.habitat_report import write_habitat_report

            settings = {
                "map": map_source,
                "seed": seed,
                "map_seed": map_seed,
                "encoding": encoding,
                "max_steps": max_steps,
            }
            write_habitat_report(report, result, agent.sim.map, {"settings": settings})
            typer.echo(f"report written to {report}")
        if result.e2e_ms["n"] == 0:
            typer.secho(f"no action arrived: is the server reachable at {', '.join(connect)}?", fg="red", err=True)
            raise typer.Exit(1)
