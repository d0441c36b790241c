"""Procedural office floor plans: a main corridor, cross corridors, rooms with doorways, clutter.

Seeded and deterministic, so a dataset needs no external map files. The default size matches the
paper's office (about 75 x 30 m at 0.05 m/cell) with a half-metre unknown border around the
building, as a SLAM-built map would have.
"""

from __future__ import annotations

import numpy as np

from sim.maps import FREE, OCCUPIED, UNKNOWN, OccupancyMap

WALL = 0.15  # m, interior walls
OUTER_WALL = 0.25  # m
BORDER = 0.5  # m of unknown space around the building
DOOR_CLEAR = 1.4  # m radius kept free of clutter around each doorway


class _Plan:
    """A grid being drawn in building coordinates (metres from the building's lower-left corner)."""

    def __init__(self, width_m: float, height_m: float, res: float, rng: np.random.Generator):
        self.res = res
        self.rng = rng
        self.width = width_m
        self.height = height_m
        shape = (round((height_m + 2 * BORDER) / res), round((width_m + 2 * BORDER) / res))
        self.grid = np.full(shape, UNKNOWN, dtype=np.int8)
        self.doors: list[tuple[float, float]] = []

    def rect(self, x0: float, y0: float, x1: float, y1: float, value: int) -> None:
        i0, i1 = (round((min(y0, y1) + BORDER) / self.res), round((max(y0, y1) + BORDER) / self.res))
        j0, j1 = (round((min(x0, x1) + BORDER) / self.res), round((max(x0, x1) + BORDER) / self.res))
        self.grid[max(i0, 0) : max(i1, 0), max(j0, 0) : max(j1, 0)] = value

    def disc(self, cx: float, cy: float, r: float, value: int) -> None:
        i, j = np.ogrid[: self.grid.shape[0], : self.grid.shape[1]]
        yy, xx = (i + 0.5) * self.res - BORDER, (j + 0.5) * self.res - BORDER
        self.grid[(xx - cx) ** 2 + (yy - cy) ** 2 <= r * r] = value

    def walls_around(self, x0: float, y0: float, x1: float, y1: float) -> None:
        h = WALL / 2
        self.rect(x0 - h, y0 - h, x1 + h, y0 + h, OCCUPIED)
        self.rect(x0 - h, y1 - h, x1 + h, y1 + h, OCCUPIED)
        self.rect(x0 - h, y0 - h, x0 + h, y1 + h, OCCUPIED)
        self.rect(x1 - h, y0 - h, x1 + h, y1 + h, OCCUPIED)

    def door(self, x: float, y: float, horizontal_wall: bool, width: float) -> None:
        """Cut a doorway of ``width`` centred at (x, y) through a wall along x (or along y)."""
        t = WALL
        if horizontal_wall:
            self.rect(x - width / 2, y - t, x + width / 2, y + t, FREE)
        else:
            self.rect(x - t, y - width / 2, x + t, y + width / 2, FREE)
        self.doors.append((x, y))

    def near_door(self, x: float, y: float, extra: float) -> bool:
        return any((x - dx) ** 2 + (y - dy) ** 2 < (DOOR_CLEAR + extra) ** 2 for dx, dy in self.doors)


def _split(rng: np.random.Generator, a: float, b: float, lo: float, hi: float) -> list[float]:
    """Cut points a = p0 < p1 < ... < pn = b with gaps in [lo, hi] (the last gap may reach hi + lo)."""
    cuts = [a]
    while b - cuts[-1] > hi + lo:
        cuts.append(cuts[-1] + rng.uniform(lo, hi))
    cuts.append(b)
    return cuts


def _clutter_room(plan: _Plan, x0: float, y0: float, x1: float, y1: float) -> None:
    """Desks, tables and bins, kept off the walls' inner 0.1 m and away from doorways."""
    rng = plan.rng
    area = (x1 - x0) * (y1 - y0)
    for _ in range(rng.poisson(area / 14)):
        if rng.random() < 0.7:
            w, d = rng.uniform(1.2, 1.8), rng.uniform(0.6, 0.9)
            if rng.random() < 0.5:
                w, d = d, w
            if x1 - x0 < w + 0.3 or y1 - y0 < d + 0.3:
                continue
            # Desks go against a wall half of the time, as in real offices.
            cx = rng.uniform(x0 + 0.1 + w / 2, x1 - 0.1 - w / 2)
            cy = rng.uniform(y0 + 0.1 + d / 2, y1 - 0.1 - d / 2)
            if rng.random() < 0.5:
                cy = y0 + WALL / 2 + d / 2 if rng.random() < 0.5 else y1 - WALL / 2 - d / 2
            if not plan.near_door(cx, cy, max(w, d) / 2):
                plan.rect(cx - w / 2, cy - d / 2, cx + w / 2, cy + d / 2, OCCUPIED)
        else:
            r = rng.uniform(0.15, 0.35)
            if x1 - x0 < 2 * r + 0.4 or y1 - y0 < 2 * r + 0.4:
                continue
            cx, cy = rng.uniform(x0 + r + 0.2, x1 - r - 0.2), rng.uniform(y0 + r + 0.2, y1 - r - 0.2)
            if not plan.near_door(cx, cy, r):
                plan.disc(cx, cy, r, OCCUPIED)


def _open_plan(plan: _Plan, x0: float, y0: float, x1: float, y1: float) -> None:
    """Rows of desk islands with aisles of at least 1.8 m."""
    rng = plan.rng
    island_w, island_d = rng.uniform(2.4, 3.6), rng.uniform(1.2, 1.6)
    aisle = rng.uniform(1.8, 2.4)
    y = y0 + aisle
    while y + island_d < y1 - aisle:
        x = x0 + aisle
        while x + island_w < x1 - aisle:
            if not plan.near_door(x + island_w / 2, y + island_d / 2, island_w / 2):
                plan.rect(x, y, x + island_w, y + island_d, OCCUPIED)
            x += island_w + aisle
        y += island_d + aisle


def _band(plan: _Plan, xa: float, xb: float, y_wall: float, y_outer: float) -> None:
    """Rooms between x = xa..xb from the corridor wall y_wall out to the building wall y_outer."""
    rng = plan.rng
    lo, hi = min(y_wall, y_outer), max(y_wall, y_outer)
    if xb - xa < 3.0 or hi - lo < 3.0:
        return
    if rng.random() < 0.2:  # one open-plan area with a wide opening
        plan.walls_around(xa, lo, xb, hi)
        plan.door((xa + xb) / 2, y_wall, True, min(3.0, xb - xa - 1.0))
        _open_plan(plan, xa, lo, xb, hi)
        return
    cuts = _split(rng, xa, xb, 4.0, 8.0)
    deep = hi - lo > 9.0
    y_mid = (lo + hi) / 2 + rng.uniform(-1.0, 1.0)
    for k, (rx0, rx1) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
        rooms = [(lo, y_mid), (y_mid, hi)] if deep else [(lo, hi)]
        for ry0, ry1 in rooms:
            plan.walls_around(rx0, ry0, rx1, ry1)
        door_w = rng.uniform(1.2, 1.6)
        plan.door(rng.uniform(rx0 + 0.4 + door_w / 2, rx1 - 0.4 - door_w / 2), y_wall, True, door_w)
        if deep:  # the inner room opens into the outer one
            plan.door(rng.uniform(rx0 + 0.4 + door_w / 2, rx1 - 0.4 - door_w / 2), y_mid, True, door_w)
        if k > 0 and rng.random() < 0.35:  # a connecting door to the previous room
            plan.door(rx0, rng.uniform(lo + 1.2, hi - 1.2), False, door_w)
        for ry0, ry1 in rooms:
            _clutter_room(plan, rx0 + WALL / 2, ry0 + WALL / 2, rx1 - WALL / 2, ry1 - WALL / 2)


def generate_office(seed: int = 0, width_m: float = 75.0, height_m: float = 30.0, resolution: float = 0.05):
    """A seeded office floor plan as an OccupancyMap (origin at the unknown border's corner)."""
    if width_m < 20 or height_m < 12:
        raise ValueError(f"an office needs at least 20 x 12 m, got {width_m} x {height_m}")
    rng = np.random.default_rng(seed)
    plan = _Plan(width_m, height_m, resolution, rng)
    plan.rect(0, 0, width_m, height_m, OCCUPIED)
    ow = OUTER_WALL
    plan.rect(ow, ow, width_m - ow, height_m - ow, FREE)

    corridor_w = rng.uniform(2.4, 3.2)
    yc = rng.uniform(0.4, 0.6) * height_m
    c_lo, c_hi = yc - corridor_w / 2, yc + corridor_w / 2
    n_cross = 2 if width_m > 40 else 1
    xs = np.sort(rng.uniform(0.2, 0.8, n_cross)) * width_m
    xs = [x for k, x in enumerate(xs) if k == 0 or x - xs[k - 1] > 10]
    cross_w = [rng.uniform(2.2, 2.8) for _ in xs]
    edges = [ow] + [e for x, w in zip(xs, cross_w, strict=True) for e in (x - w / 2, x + w / 2)] + [width_m - ow]
    for xa, xb in zip(edges[0::2], edges[1::2], strict=True):
        _band(plan, xa, xb, c_lo, ow)
        _band(plan, xa, xb, c_hi, height_m - ow)
    # Pillars along the corridor walls, clear of doorways.
    for x in np.arange(rng.uniform(3, 8), width_m - 3, rng.uniform(6, 10)):
        y = c_lo + 0.45 if rng.random() < 0.5 else c_hi - 0.45
        if not plan.near_door(x, y, 0.3):
            plan.disc(x, y, 0.2, OCCUPIED)
    return OccupancyMap(plan.grid, resolution, (-BORDER, -BORDER, 0.0), name=f"office_seed{seed}")
