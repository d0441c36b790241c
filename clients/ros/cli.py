"""`pact ros bridge`: the ROS 2 bridge node (rclpy is imported only when it runs)."""

from __future__ import annotations

from pathlib import Path

import typer

EXAMPLE_PARAMS = Path(__file__).with_name("bridge.params.yaml")


def register(app: typer.Typer) -> None:
    ros = typer.Typer(help="ROS 2: bridge a robot's LaserScan, drive commands, odometry and map to PACT.")
    app.add_typer(ros, name="ros")

    @ros.command(
        "bridge",
        context_settings={"allow_extra_args": True, "ignore_unknown_options": True},
        epilog="Anything after --ros-args goes to ROS (remaps, -p name:=value). "
        f"Every parameter, with its default: {EXAMPLE_PARAMS}.",
    )
    def bridge(
        ctx: typer.Context,
        robot: str = typer.Option(None, "--robot", help="Robot id on PACT (parameter robot_id)."),
        connect: list[str] = typer.Option(
            None, "--connect", help="Zenoh endpoint of the PACT stack, e.g. tcp/10.0.0.5:7447 (repeatable)."
        ),
        zenoh_config: Path = typer.Option(
            None, "--zenoh-config", exists=True, dir_okay=False, help="Zenoh config file (parameter zenoh_config)."
        ),
        params_file: Path = typer.Option(
            None, "--params-file", exists=True, dir_okay=False, help="A ROS 2 params YAML for the node pact_bridge."
        ),
    ) -> None:
        """One robot's rclpy node: /scan in (any LaserScan geometry, resampled onto the served model's
        beams), /cmd_vel out (TwistStamped, bicycle model), /pact/odom, /pact/local_map and
        /diagnostics; stops the base when no action comes within the budget."""
        from clients.ros.bridge import run

        ros_args = list(ctx.args)
        if ros_args[:1] == ["--ros-args"]:
            ros_args = ros_args[1:]
        elif ros_args:
            raise typer.BadParameter(f"unexpected arguments {ros_args}; ROS arguments go after --ros-args")
        if params_file is not None:
            ros_args = ["--params-file", str(params_file), *ros_args]
        overrides = {}
        if robot is not None:
            overrides["robot_id"] = robot
        if connect:
            overrides["connect"] = ",".join(connect)
        if zenoh_config is not None:
            overrides["zenoh_config"] = str(zenoh_config)
        run(overrides, ros_args)
