"""First-person renderer: column depths and wall heights against the analytic geometry of a known
room, left/right placement, field of view and image size, the goal pillar's colour and occlusion."""

import math

import numpy as np
import pytest
from sim_fixtures import box_room

from sim.habitat.render import (
    BEACON,
    CAMERA_HEIGHT_M,
    CEILING,
    FLOOR,
    WALL,
    WALL_HEIGHT_M,
    WALL_PALETTE,
    Camera,
    Renderer,
)  # fmt: skip
from sim.maps import OCCUPIED, OccupancyMap

ROOM = box_room(10.0, 6.0)  # inner faces at x = 0.05, 9.95 and y = 0.05, 5.95
FAR = (0.0, -100.0)  # a goal pillar far off the map: never in view


def expected_depths(camera: Camera, pose) -> np.ndarray:
    """Perpendicular distance from the camera to the box room's walls, per image column."""
    x, y, th = pose
    cols = np.arange(camera.width) + 0.5
    off = np.arctan((camera.width / 2 - cols) / camera.focal_px)
    dx, dy = np.cos(th + off), np.sin(th + off)
    with np.errstate(divide="ignore"):
        tx = np.where(dx > 0, (9.95 - x) / dx, (0.05 - x) / dx)
        ty = np.where(dy > 0, (5.95 - y) / dy, (0.05 - y) / dy)
    return np.minimum(np.abs(tx), np.abs(ty)) * np.cos(off)


@pytest.mark.parametrize(
    "camera, pose",
    [
        (Camera(), (8.0, 3.0, 0.0)),
        (Camera(), (2.0, 5.0, 0.3)),
        (Camera(48, 96, 60.0), (5.0, 1.0, 2.0)),
        (Camera(64, 64, 120.0), (1.0, 1.0, -2.5)),
    ],
)
def test_column_depths_match_the_room(camera, pose):
    _, _, depth = Renderer(ROOM.blocked, ROOM.origin[:2], ROOM.resolution, camera).render_layers(pose, FAR)
    np.testing.assert_allclose(depth, expected_depths(camera, pose), rtol=1e-4, atol=1e-4)


def test_wall_straight_ahead_fills_the_computed_rows():
    camera = Camera()
    image, label, depth = Renderer(ROOM.blocked, ROOM.origin[:2], ROOM.resolution, camera).render_layers(
        (8.0, 3.0, 0.0), FAR
    )
    assert image.shape == (224, 224, 3) and image.dtype == np.uint8
    d = 9.95 - 8.0  # the front wall, 1.95 m ahead, seen by every column at 90 deg fov
    np.testing.assert_allclose(depth, d, rtol=1e-4)
    f, rows = camera.focal_px, np.arange(camera.height) + 0.5
    z = CAMERA_HEIGHT_M + (camera.height / 2 - rows) / f * d  # height on the wall each row sees
    expected = ((z >= 0) & (z <= WALL_HEIGHT_M)).sum()
    assert abs(expected - f * WALL_HEIGHT_M / d) <= 1  # about 144 of 224 rows
    assert ((label == WALL).sum(axis=0) == expected).all()
    # ceiling above the wall, floor below it, in every column
    assert (label[0] == CEILING).all() and (label[-1] == FLOOR).all()
    top = np.argmax(label == WALL, axis=0)
    assert (label[: top.min()] == CEILING).all()


def test_an_obstacle_shows_on_its_side_and_nearer_walls_are_taller():
    grid = ROOM.grid.copy()
    grid[40:50, 100:110] = OCCUPIED  # a 0.5 m block at x 5.0-5.5, y 2.0-2.5
    occ = OccupancyMap(grid, ROOM.resolution, ROOM.origin)
    camera = Camera(64, 128, 90.0)
    r = Renderer(occ.blocked, occ.origin[:2], occ.resolution, camera)
    # along +x from y = 3.5 the block is to the right (lower y); along -x from x = 8 it is on the left
    for pose, side in (((2.0, 3.5, 0.0), slice(64, 128)), ((8.0, 3.5, math.pi), slice(0, 64))):
        _, label, depth = r.render_layers(pose, FAR)
        block = depth < expected_depths(camera, pose) - 0.1  # columns the block hides the room's walls in
        assert block.any() and block[side].sum() == block.sum()
        rows = (label == WALL).sum(axis=0)
        order = np.argsort(depth)
        assert (np.diff(rows[order]) <= 0).all()  # wall height on screen falls with distance


def test_goal_pillar_is_magenta_in_the_right_place_and_occluded_by_walls():
    camera = Camera()
    r = Renderer(ROOM.blocked, ROOM.origin[:2], ROOM.resolution, camera)
    pose = (2.0, 3.0, 0.0)
    image, label, _ = r.render_layers(pose, (5.0, 4.0))  # 3 m ahead, 1 m to the left
    cols = np.flatnonzero((label == BEACON).any(axis=0))
    expected = camera.width / 2 - camera.focal_px * math.tan(math.atan2(1.0, 3.0))
    assert cols.size > 0 and abs(cols.mean() + 0.5 - expected) < 1.5
    rgb = image.astype(int)
    magenta = (np.minimum(rgb[..., 0], rgb[..., 2]) - rgb[..., 1]) > 80
    assert (magenta == (label == BEACON)).all()  # nothing else in the scene has its colour
    pal = WALL_PALETTE.astype(int)
    assert ((np.minimum(pal[:, 0], pal[:, 2]) - pal[:, 1]) < 80).all()
    # the same pillar behind an interior wall is hidden
    grid = ROOM.grid.copy()
    grid[:, 70:72] = OCCUPIED  # a wall at x = 3.5 across the room
    walled = OccupancyMap(grid, ROOM.resolution, ROOM.origin)
    _, label, _ = Renderer(walled.blocked, walled.origin[:2], walled.resolution, camera).render_layers(pose, (5.0, 4.0))
    assert not (label == BEACON).any()


def test_camera_rejects_bad_sizes_and_fov():
    for kwargs in ({"height": 4}, {"width": 0}, {"fov_deg": 5.0}, {"fov_deg": 180.0}):
        with pytest.raises(ValueError):
            Camera(**kwargs)
    assert Camera.of((48, 96), 60.0) == Camera(48, 96, 60.0)
