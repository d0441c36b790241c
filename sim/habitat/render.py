"""First-person RGB camera: a compiled column raycaster over the occupancy grid (the one owner
of the camera's facts).

Each image column casts one ray (Amanatides-Woo DDA, cell by cell) from the camera to the first
blocked cell; the wall's height on screen follows from its perpendicular distance (no fisheye),
with square pixels and the horizon in the middle row. Walls are ``WALL_HEIGHT_M`` tall; the
camera sits ``CAMERA_HEIGHT_M`` above the floor. Above the wall is ceiling, below it floor, both
cast per pixel: the floor carries a 0.5 m checkerboard so forward motion shows in the image.

Wall colour comes from a hash of the wall's face (which side of the cell the ray hit) and the
1.5 m patch of the map the hit wall cell lies in, so a stretch of wall keeps one colour and different
walls differ (landmarks for localization); a faint per-cell modulation gives texture. Everything
is shaded by distance. The goal is a floor-to-ceiling pillar (radius ``BEACON_RADIUS_M``) in
``BEACON_RGB``, a saturated colour no wall, floor or ceiling uses, occluded by walls like
anything else, so a policy that sees only RGB can find the PointNav goal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

DEFAULT_IMAGE_SIZE = 224  # Habitat's 224 x 224 RGB sensor
DEFAULT_FOV_DEG = 90.0  # horizontal
CAMERA_HEIGHT_M = 1.25
WALL_HEIGHT_M = 2.5
BEACON_RADIUS_M = 0.15
BEACON_RGB = (255, 0, 200)
WALL_PATCH_M = 1.5
FLOOR_TILE_M = 0.5
# muted wall colours: saturation <= 0.45, far from the beacon's magenta
WALL_PALETTE = np.array(
    [
        (200, 190, 170), (150, 170, 200), (170, 200, 160), (210, 170, 130), (140, 140, 150),
        (190, 160, 160), (120, 160, 150), (200, 200, 140), (160, 130, 110), (110, 130, 170),
        (180, 180, 200), (150, 120, 140),
    ],
    dtype=np.float32,
)  # fmt: skip
FLOOR_RGB = ((110, 100, 90), (80, 72, 66))
CEILING_RGB = (225, 225, 215)
# pixel labels from render_layers
CEILING, FLOOR, WALL, BEACON = range(4)


@dataclass(frozen=True)
class Camera:
    """Image size (rows, columns) and horizontal field of view; vertical fov follows (square pixels)."""

    height: int = DEFAULT_IMAGE_SIZE
    width: int = DEFAULT_IMAGE_SIZE
    fov_deg: float = DEFAULT_FOV_DEG

    def __post_init__(self) -> None:
        if not (self.height >= 8 and self.width >= 8):
            raise ValueError(f"image size must be at least 8 x 8 pixels, got {self.height} x {self.width}")
        if not 10.0 <= self.fov_deg <= 170.0:
            raise ValueError(f"fov_deg must be within [10, 170] degrees, got {self.fov_deg}")

    @classmethod
    def of(cls, image_size: int | tuple[int, int] = DEFAULT_IMAGE_SIZE, fov_deg: float = DEFAULT_FOV_DEG) -> Camera:
        """From an int (square) or (height, width)."""
        h, w = (image_size, image_size) if isinstance(image_size, int) else (int(v) for v in image_size)
        return cls(int(h), int(w), float(fov_deg))

    @property
    def focal_px(self) -> float:
        return (self.width / 2) / math.tan(math.radians(self.fov_deg) / 2)

    def meta(self) -> dict:
        return {
            "kind": "rgb_camera",
            "height": self.height,
            "width": self.width,
            "channels": 3,
            "dtype": "uint8",
            "layout": "HWC",
            "fov_deg": self.fov_deg,
            "camera_height_m": CAMERA_HEIGHT_M,
            "wall_height_m": WALL_HEIGHT_M,
            "beacon": {"rgb": list(BEACON_RGB), "radius_m": BEACON_RADIUS_M},
        }


@numba.njit(cache=True, nogil=True, inline="always")
def _hash(a, b, c):
    h = (a * 73856093) ^ (b * 19349663) ^ (c * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return (h ^ (h >> 16)) & 0x7FFFFFFF


@numba.njit(cache=True, nogil=True, inline="always")
def _shade(d):
    return 1.0 / (1.0 + 0.09 * d)


@numba.njit(cache=True, nogil=True)
def render_view(
    blocked, origin_x, origin_y, res, x, y, theta, focal, cam_h, wall_h, goal_x, goal_y, beacon_r, palette,
    patch, tile, floor_a, floor_b, ceiling, beacon, out, label, depth,
):  # fmt: skip
    """Render the view from (x, y, theta) into ``out`` uint8 [H, W, 3]; ``label`` uint8 [H, W]
    gets CEILING/FLOOR/WALL/BEACON per pixel and ``depth`` float32 [W] each column's
    perpendicular distance (m) to the wall it sees. Column 0 is the leftmost (most counter-clockwise)."""
    hgt, wid = label.shape
    hh, h_grid, w_grid = hgt / 2.0, blocked.shape[0], blocked.shape[1]
    gx, gy = (x - origin_x) / res, (y - origin_y) / res
    i0, j0 = int(math.floor(gy)), int(math.floor(gx))
    npal = palette.shape[0]
    for c in range(wid):
        off = math.atan((wid / 2.0 - (c + 0.5)) / focal)
        dx, dy = math.cos(theta + off), math.sin(theta + off)
        cos_off = math.cos(off)
        # --- DDA to the first blocked cell (off the grid counts as blocked) ---
        i, j = i0, j0
        step_j = 1 if dx > 0 else -1
        step_i = 1 if dy > 0 else -1
        t_dx = abs(1.0 / dx) if dx != 0 else math.inf
        t_dy = abs(1.0 / dy) if dy != 0 else math.inf
        t_x = ((j + 1 - gx) if dx > 0 else (gx - j)) * t_dx
        t_y = ((i + 1 - gy) if dy > 0 else (gy - i)) * t_dy
        t, face = 0.0, 0
        while 0 <= i < h_grid and 0 <= j < w_grid and blocked[i, j] == 0:
            if t_x < t_y:
                t, j, t_x = t_x, j + step_j, t_x + t_dx
                face = 0 if step_j > 0 else 1
            else:
                t, i, t_y = t_y, i + step_i, t_y + t_dy
                face = 2 if step_i > 0 else 3
        dist = t * res  # along the ray, metres
        perp = max(dist * cos_off, 1e-3)
        depth[c] = perp
        k = _hash(int(j * res / patch), int(i * res / patch), face) % npal  # the hit cell's patch
        grain = 0.93 + 0.07 * ((_hash(i, j, 7) & 255) / 255.0)
        side = 1.0 if face < 2 else 0.82
        ws = _shade(perp) * grain * side
        wr, wg, wb = palette[k, 0] * ws, palette[k, 1] * ws, palette[k, 2] * ws
        # --- the goal pillar: ray/circle intersection, in front of the wall ---
        bx, by = x - goal_x, y - goal_y
        pb = bx * dx + by * dy
        disc = pb * pb - (bx * bx + by * by - beacon_r * beacon_r)
        b_perp = math.inf
        if disc >= 0:
            tb = -pb - math.sqrt(disc)
            if tb < 0:
                tb = -pb + math.sqrt(disc)
            if 0 < tb < dist:
                b_perp = max(tb * cos_off, 1e-3)
        bs = 0.55 + 0.45 * _shade(b_perp)
        for r in range(hgt):
            e = (hh - (r + 0.5)) / focal  # tan of the pixel's elevation
            if b_perp < math.inf:
                zb = cam_h + e * b_perp
                if 0.0 <= zb <= wall_h:
                    out[r, c, 0], out[r, c, 1], out[r, c, 2] = beacon[0] * bs, beacon[1] * bs, beacon[2] * bs
                    label[r, c] = 3
                    continue
            z = cam_h + e * perp
            if 0.0 <= z <= wall_h:
                out[r, c, 0], out[r, c, 1], out[r, c, 2] = wr, wg, wb
                label[r, c] = 2
            elif z < 0.0:
                fd = cam_h / -e  # perpendicular floor distance
                fx, fy = x + fd / cos_off * dx, y + fd / cos_off * dy
                fs = _shade(fd)
                if (int(math.floor(fx / tile)) + int(math.floor(fy / tile))) % 2 == 0:
                    out[r, c, 0], out[r, c, 1], out[r, c, 2] = floor_a[0] * fs, floor_a[1] * fs, floor_a[2] * fs
                else:
                    out[r, c, 0], out[r, c, 1], out[r, c, 2] = floor_b[0] * fs, floor_b[1] * fs, floor_b[2] * fs
                label[r, c] = 1
            else:
                cs = 0.35 + 0.65 * _shade((wall_h - cam_h) / e)
                out[r, c, 0], out[r, c, 1], out[r, c, 2] = ceiling[0] * cs, ceiling[1] * cs, ceiling[2] * cs
                label[r, c] = 0


class Renderer:
    """Renders first-person views of one map with one camera; reuses its buffers between frames."""

    def __init__(self, blocked: np.ndarray, origin: tuple[float, float], res: float, camera: Camera):
        self.blocked = np.ascontiguousarray(blocked, dtype=np.uint8)
        self.origin = (float(origin[0]), float(origin[1]))
        self.res = float(res)
        self.camera = camera
        self._label = np.empty((camera.height, camera.width), np.uint8)
        self._depth = np.empty(camera.width, np.float32)
        self._floor = (np.array(FLOOR_RGB[0], np.float32), np.array(FLOOR_RGB[1], np.float32))
        self._ceiling = np.array(CEILING_RGB, np.float32)
        self._beacon = np.array(BEACON_RGB, np.float32)

    def render_layers(self, pose, goal) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(image uint8 [H, W, 3], label uint8 [H, W], column depth float32 [W]) at ``pose``, goal at ``goal``."""
        out = np.empty((self.camera.height, self.camera.width, 3), np.uint8)
        render_view(
            self.blocked, self.origin[0], self.origin[1], self.res, float(pose[0]), float(pose[1]), float(pose[2]),
            self.camera.focal_px, CAMERA_HEIGHT_M, WALL_HEIGHT_M, float(goal[0]), float(goal[1]), BEACON_RADIUS_M,
            WALL_PALETTE, WALL_PATCH_M, FLOOR_TILE_M, self._floor[0], self._floor[1], self._ceiling, self._beacon,
            out, self._label, self._depth,
        )  # fmt: skip
        return out, self._label.copy(), self._depth.copy()

    def render(self, pose, goal) -> np.ndarray:
        """uint8 [H, W, 3] RGB view at ``pose`` (x, y, theta) with the goal pillar at ``goal`` (x, y)."""
        return self.render_layers(pose, goal)[0]
