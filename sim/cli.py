"""`pact sim record | view | bench`: record expert datasets, picture an episode, measure speed."""

from __future__ import annotations

from pathlib import Path

import typer

from sim.cli_options import DATASET_OUT, EPISODES, MAP, PNG_OUT, SEED, WORKERS, fail

sim_app = typer.Typer(
    help="Simulated MuSHR-style car with a 720-beam LiDAR: record expert datasets, view them, benchmark.",
    no_args_is_help=True,
)


@sim_app.command()
def record(
    map_source: str = MAP,
    episodes: int = EPISODES,
    out: Path = DATASET_OUT,
    workers: int = WORKERS,
    seed: int = SEED,
    max_steps: int = typer.Option(1500, "--max-steps", min=1, help="Step limit per episode (13 steps per second)."),
    min_goal_distance: float = typer.Option(30.0, "--min-goal-distance", help="Metres between start and goal (>= 5)."),
    speed: float = typer.Option(2.5, "--speed", help="Constant car speed, m/s."),
    range_noise: float = typer.Option(0.0, "--range-noise", help="Gaussian LiDAR range noise std, m."),
    dropout: float = typer.Option(0.0, "--dropout", help="Probability that a beam reads no return (+inf)."),
    dart_noise: float = typer.Option(
        0.0,
        "--dart-noise",
        help="DART: std (rad) of a perturbation added to the EXECUTED steering; the expert's "
        "clean steering is still the recorded action (recoveries from off-course states). 0: none.",
    ),
    dart_hold: float = typer.Option(0.5, "--dart-hold", help="DART: correlation time (s) of that perturbation."),
    waypoint_radius: float = typer.Option(
        0.0,
        "--waypoint-radius",
        help="> 0: goals are waypoints; within this many metres of one the expert gets a new random goal, so "
        "episodes end only at a crash or --max-steps (the expert never drives its final approach into a wall).",
    ),
    expert: str = typer.Option(
        "goal",
        "--expert",
        help="The expert's objective: 'goal' (drive to random goals, the paper's recipe) or 'wander' (no goal: head "
        "for the most open space ahead, so every turn is one the scan explains; episodes end at a crash or "
        "--max-steps).",
    ),
    policy: str = typer.Option(
        None,
        "--policy",
        help="DAgger: a trained run directory whose policy drives; the expert only labels every state it visits "
        "(expert_action). Train the next policy on the union with `pact train ... --add-data`.",
    ),
    beta: float = typer.Option(
        0.0, "--beta", help="DAgger: share of steps that execute the expert's steering instead of the policy's."
    ),
) -> None:
    """Record expert episodes on a map into a dataset directory (meta.json + episodes/*/*.npy).

    With --policy, a DAgger round: the policy drives and the expert labels (model/dagger.py)."""
    from sim.dataset import DatasetError
    from sim.maps import MapError
    from sim.record import RecordConfig, dataset_size_bytes, record_dataset
    from sim.simulator import SimError, load_map

    settings = dict(
        episodes=episodes, seed=seed, workers=workers, max_steps=max_steps, min_goal_distance=min_goal_distance,
        speed=speed, range_noise_std=range_noise, dropout=dropout, dart_noise=dart_noise, dart_hold_s=dart_hold,
        waypoint_radius=waypoint_radius, expert=expert,
    )  # fmt: skip
    if policy is None and beta:
        fail("--beta mixes the expert into a DAgger round: it needs --policy RUN")
    try:
        occ = load_map(map_source, seed)
        if policy is None:
            meta = record_dataset(occ, out, RecordConfig(**settings), map_source=map_source)
        else:
            from model.dagger import DaggerConfig, record_dagger  # torch only for a DAgger round

            meta = record_dagger(occ, out, DaggerConfig(**settings, policy=policy, beta=beta), map_source=map_source)
    except (MapError, SimError, DatasetError, ValueError) as e:
        fail(str(e))
    size = dataset_size_bytes(out)
    typer.echo(
        f"recorded {len(meta['episodes'])} episodes, {meta['total_steps']} steps "
        f"(mean {meta['mean_episode_steps']:.0f}) in {meta['wall_time_s']:.1f} s; "
        f"status {meta['status_counts']}; {size / 1e6:.1f} MB at {out}"
    )


@sim_app.command()
def view(
    dataset: Path = typer.Argument(..., help="Dataset directory written by `pact sim record`."),
    episode: int = typer.Option(0, "--episode", help="Episode index (position in the sorted episode list)."),
    step: int = typer.Option(-1, "--step", help="Step whose scan and local map are shown (-1 = middle)."),
    out: Path = PNG_OUT,
) -> None:
    """Draw one episode: map, trajectory, goal, one LiDAR scan and its local-map ground truth."""
    from sim.dataset import DatasetError, open_dataset
    from sim.view import render_episode

    try:
        ds = open_dataset(dataset)
        names = ds.episode_names()
        if not 0 <= episode < len(names):
            fail(f"episode index {episode} out of range: the dataset has {len(names)} episodes")
        render_episode(ds, names[episode], out, step=step)
    except DatasetError as e:
        fail(str(e))
    typer.echo(f"wrote {out}")


@sim_app.command()
def bench(
    steps: int = typer.Option(3000, "--steps", min=100, help="Full steps to time (after a warm-up)."),
    map_source: str = typer.Option("procedural", "--map", help="Map YAML or 'procedural'."),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Time full steps (raycast + expert + local map + dynamics) on one core; prints one JSON line."""
    import json

    from sim.bench import run_bench

    typer.echo(json.dumps(run_bench(map_source, steps, seed)))


from sim.habitat.cli import habitat_app  # noqa: E402  (the `pact sim habitat ...` sub-app)

sim_app.add_typer(habitat_app, name="habitat")


def register(app: typer.Typer) -> None:
    """Add `pact sim ...` to the root app."""
    app.add_typer(sim_app, name="sim")
