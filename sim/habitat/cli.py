"""`pact sim habitat record | view | bench`: the RGB PointNav stand-in for Habitat."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from sim.cli_options import DATASET_OUT, EPISODES, MAP, PNG_OUT, SEED, WORKERS, fail

habitat_app = typer.Typer(
    help="Habitat stand-in: first-person RGB, discrete actions, A* PointNav expert on the same floor plans.",
    no_args_is_help=True,
)


@habitat_app.command()
def record(
    map_source: str = MAP,
    episodes: int = EPISODES,
    out: Path = DATASET_OUT,
    image_size: int = typer.Option(64, "--image-size", min=8, help="Square image side recorded (Habitat: 224)."),
    fov: float = typer.Option(90.0, "--fov", help="Horizontal field of view, degrees."),
    workers: int = WORKERS,
    seed: int = SEED,
    max_steps: int = typer.Option(500, "--max-steps", min=1, help="Step limit per episode (Habitat: 500)."),
    min_goal_distance: float = typer.Option(3.0, "--min-goal-distance", help="Min metres start-goal (straight line)."),
    max_goal_distance: float = typer.Option(12.0, "--max-goal-distance", help="Max metres start-goal (straight line)."),
    dart_prob: float = typer.Option(
        0.0, "--dart-prob", help="DART: probability a step executes a random move (the label stays the expert's)."
    ),
) -> None:
    """Record PointNav expert episodes (rgb dataset: image, action index, pose, local map)."""
    from sim.dataset import DatasetError
    from sim.habitat.record import HabitatRecordConfig, record_dataset
    from sim.maps import MapError
    from sim.record import dataset_size_bytes
    from sim.simulator import SimError, load_map

    try:
        cfg = HabitatRecordConfig(
            episodes=episodes, seed=seed, workers=workers, max_steps=max_steps, image_size=image_size, fov_deg=fov,
            min_goal_distance=min_goal_distance, max_goal_distance=max_goal_distance, dart_prob=dart_prob,
        )  # fmt: skip
        occ = load_map(map_source, seed)
        meta = record_dataset(occ, out, cfg, map_source=map_source)
    except (MapError, SimError, DatasetError, ValueError) as e:
        fail(str(e))
    typer.echo(
        f"recorded {len(meta['episodes'])} episodes, {meta['total_steps']} steps "
        f"(mean {meta['mean_episode_steps']:.0f}) in {meta['wall_time_s']:.1f} s; status {meta['status_counts']}, "
        f"mean SPL {meta['mean_spl']:.3f}; {dataset_size_bytes(out) / 1e6:.1f} MB at {out}"
    )


@habitat_app.command()
def view(
    dataset: Path = typer.Argument(..., help="rgb dataset directory written by `pact sim habitat record`."),
    episode: int = typer.Option(0, "--episode", help="Episode index (position in the sorted episode list)."),
    frames: int = typer.Option(5, "--frames", min=1, max=12, help="First-person frames shown."),
    out: Path = PNG_OUT,
) -> None:
    """Draw one episode: a strip of first-person frames and the top-down path to the goal."""
    from sim.dataset import DatasetError, open_dataset
    from sim.habitat.view import render_episode

    try:
        ds = open_dataset(dataset)
        if ds.observation != "rgb":
            fail(f"{dataset} is a {ds.observation} dataset; use `pact sim view`")
        names = ds.episode_names()
        if not 0 <= episode < len(names):
            fail(f"episode index {episode} out of range: the dataset has {len(names)} episodes")
        render_episode(ds, names[episode], out, frames=frames)
    except DatasetError as e:
        fail(str(e))
    typer.echo(f"wrote {out}")


@habitat_app.command()
def bench(
    frames: int = typer.Option(500, "--frames", min=10, help="Frames (and steps) timed per image size."),
    sizes: list[int] = typer.Option([224, 64], "--size", help="Square image sides to time (repeat the option)."),
    map_source: str = typer.Option("procedural", "--map", help="Map YAML or 'procedural'."),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Renderer frames per second and full agent steps per second per core; prints one JSON line."""
    from sim.habitat.bench import run_bench

    typer.echo(json.dumps(run_bench(map_source, tuple(sizes), frames, seed)))
