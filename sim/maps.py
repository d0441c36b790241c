"""Occupancy maps in the ROS map_server format (YAML + PGM/PNG), loaded and saved.

In memory a map is a ``nav_msgs/OccupancyGrid``-style int8 grid: 0 free .. 100 occupied,
-1 unknown, row 0 at the *lowest* y (the image's bottom row; map_server images put the largest
y on top). Cell (i, j) covers x in origin_x + [j, j+1)*res, y in origin_y + [i, i+1)*res.
Unknown cells count as occupied for collision and raycasting (``OccupancyMap.blocked``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml
from PIL import Image, UnidentifiedImageError

FREE = 0
OCCUPIED = 100
UNKNOWN = -1
BLOCKED_AT = 50  # a known cell with occupancy >= this is an obstacle
MODES = ("trinary", "scale", "raw")


class MapError(ValueError):
    """A map file that cannot be used; the message names the file and what is wrong."""


@dataclass(frozen=True, eq=False)
class OccupancyMap:
    """A 2D occupancy grid with its map-frame placement (compared and hashed by identity)."""

    grid: np.ndarray  # int8 [H, W]
    resolution: float  # m per cell
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # pose of cell (0, 0)'s lower-left corner
    name: str = "map"
    blocked: np.ndarray = field(init=False, repr=False, compare=False)  # uint8 [H, W], 1 = obstacle or unknown

    def __post_init__(self) -> None:
        grid = np.asarray(self.grid)
        if grid.ndim != 2 or grid.size == 0:
            raise MapError(f"{self.name}: the grid must be a non-empty 2D array, got shape {grid.shape}")
        if not (math.isfinite(self.resolution) and self.resolution > 0):
            raise MapError(f"{self.name}: resolution must be a positive number, got {self.resolution}")
        if len(self.origin) != 3 or not all(math.isfinite(float(v)) for v in self.origin):
            raise MapError(f"{self.name}: origin must be [x, y, yaw] numbers, got {self.origin}")
        if abs(float(self.origin[2])) > 1e-9:
            raise MapError(f"{self.name}: a rotated origin (yaw {self.origin[2]}) is not supported; use yaw 0")
        grid = grid.astype(np.int8, copy=False)
        if ((grid < UNKNOWN) | (grid > OCCUPIED)).any():
            raise MapError(f"{self.name}: grid values must be -1 (unknown) or 0..100")
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "origin", tuple(float(v) for v in self.origin))
        blocked = ((grid < 0) | (grid >= BLOCKED_AT)).astype(np.uint8)
        object.__setattr__(self, "blocked", blocked)

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.shape

    @property
    def size_m(self) -> tuple[float, float]:
        """(width along x, height along y) in metres."""
        return self.grid.shape[1] * self.resolution, self.grid.shape[0] * self.resolution

    def cell_centres(self, i: np.ndarray, j: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Map-frame centres of cells (i, j)."""
        return (
            self.origin[0] + (np.asarray(j) + 0.5) * self.resolution,
            self.origin[1] + (np.asarray(i) + 0.5) * self.resolution,
        )

    def meta(self) -> dict:
        return {
            "name": self.name,
            "resolution": self.resolution,
            "origin": list(self.origin),
            "width": int(self.grid.shape[1]),
            "height": int(self.grid.shape[0]),
        }


def _read_yaml(path: Path) -> dict:
    try:
        text = path.read_text()
    except OSError as e:
        raise MapError(f"{path}: cannot read: {e.strerror or e}") from e
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        raise MapError(f"{path}: not valid YAML: {e}") from e
    if not isinstance(doc, dict):
        raise MapError(f"{path}: a map YAML must be a mapping with image, resolution and origin")
    missing = [k for k in ("image", "resolution", "origin") if k not in doc]
    if missing:
        raise MapError(f"{path}: missing required key(s) {missing}")
    return doc


def _number(path: Path, doc: dict, key: str, default: float) -> float:
    value = doc.get(key, default)
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise MapError(f"{path}: {key} must be a number, got {value!r}") from None
    if not math.isfinite(value):
        raise MapError(f"{path}: {key} must be finite, got {value}")
    return value


def _read_image(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Grey values (uint8, averaged over colour channels as map_server does) and alpha if any."""
    try:
        with Image.open(path) as img:
            img.load()
            alpha = np.asarray(img.getchannel("A")) if "A" in img.getbands() else None
            bands = img.convert("RGB") if img.mode not in ("L", "LA", "1", "P") else img.convert("L")
            grey = np.asarray(bands, dtype=np.float64)
    except FileNotFoundError:
        raise MapError(f"{path}: image file not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise MapError(f"{path}: not a readable image: {e}") from e
    if grey.ndim == 3:
        grey = grey.mean(axis=2)
    return np.rint(grey).astype(np.uint8), alpha


def load_map_yaml(yaml_path: str | os.PathLike) -> OccupancyMap:
    """Load a map_server map (``mode`` trinary, scale or raw) as an OccupancyMap."""
    path = Path(yaml_path)
    doc = _read_yaml(path)
    mode = str(doc.get("mode", "trinary"))
    if mode not in MODES:
        raise MapError(f"{path}: mode must be one of {MODES}, got {mode!r}")
    resolution = _number(path, doc, "resolution", 0.0)
    origin = doc["origin"]
    if not (isinstance(origin, list | tuple) and len(origin) == 3):
        raise MapError(f"{path}: origin must be a list [x, y, yaw], got {origin!r}")
    origin = tuple(_number(path, {"origin": v}, "origin", 0.0) for v in origin)
    negate = bool(int(_number(path, doc, "negate", 0)))
    occ_t = _number(path, doc, "occupied_thresh", 0.65)
    free_t = _number(path, doc, "free_thresh", 0.25)
    if not 0.0 <= free_t < occ_t <= 1.0:
        raise MapError(f"{path}: need 0 <= free_thresh < occupied_thresh <= 1, got {free_t}, {occ_t}")
    image = Path(str(doc["image"]))
    image = image if image.is_absolute() else path.parent / image
    grey, alpha = _read_image(image)

    if mode == "raw":
        values = grey.astype(np.int16)
        grid = np.where(values <= OCCUPIED, values, UNKNOWN)
    else:
        p = grey / 255.0 if negate else 1.0 - grey / 255.0
        grid = np.full(grey.shape, UNKNOWN, dtype=np.int16)
        grid[p > occ_t] = OCCUPIED
        grid[p < free_t] = FREE
        if mode == "scale":
            mid = (p >= free_t) & (p <= occ_t)
            grid[mid] = np.rint((p[mid] - free_t) / (occ_t - free_t) * 100.0)
            if alpha is not None:
                grid[alpha < 255] = UNKNOWN
    return OccupancyMap(grid=np.flipud(grid).astype(np.int8), resolution=resolution, origin=origin, name=path.stem)


def _atomic_write(path: Path, write) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def save_map(
    occ: OccupancyMap,
    yaml_path: str | os.PathLike,
    *,
    mode: str = "trinary",
    negate: bool = False,
    image_ext: str = ".png",
    occupied_thresh: float = 0.65,
    free_thresh: float = 0.196,
) -> Path:
    """Write ``occ`` as map_server YAML + image beside it (same stem); returns the YAML path.

    Trinary images use the map_saver values 254 free, 0 occupied, 205 unknown (the default
    free_thresh 0.196 is ROS 1 map_saver's, under which 205 reads back as unknown). Scale images
    invert the loader's mapping so intermediate occupancies come back within one step, with
    unknown as a transparent pixel (PNG only). Raw images store the grid value, 255 unknown.
    """
    if mode not in MODES:
        raise MapError(f"mode must be one of {MODES}, got {mode!r}")
    if image_ext not in (".png", ".pgm"):
        raise MapError(f"image_ext must be .png or .pgm, got {image_ext!r}")
    yaml_path = Path(yaml_path)
    image_path = yaml_path.with_suffix(image_ext)
    grid = np.flipud(occ.grid).astype(np.float64)
    unknown = grid < 0
    alpha = None
    if mode == "raw":
        pixels = np.where(unknown, 255, grid)
    elif mode == "trinary":
        # 205 is map_saver's unknown; use it whenever it reads back as unknown under these thresholds.
        mid_px = 255 * (1 - (occupied_thresh + free_thresh) / 2)
        unknown_px = 205 if free_thresh <= 1 - 205 / 255 <= occupied_thresh else mid_px
        pixels = np.where(unknown, unknown_px, np.where(grid >= BLOCKED_AT, 0, 254))
        pixels = 255 - np.rint(pixels) if negate else pixels
    else:
        p = free_thresh + grid / 100.0 * (occupied_thresh - free_thresh)
        p[grid <= 0] = 0.0
        p[grid >= OCCUPIED] = 1.0
        if unknown.any():
            if image_ext != ".png":
                raise MapError("scale mode marks unknown cells with transparency, which needs a .png image")
            alpha = np.where(unknown, 0, 255).astype(np.uint8)
        pixels = 255.0 * p if negate else 255.0 * (1.0 - p)
    pixels = np.rint(pixels)
    pixels = pixels.astype(np.uint8)
    img = Image.fromarray(pixels, mode="L") if alpha is None else Image.fromarray(np.dstack([pixels, alpha]), "LA")
    fmt = "PNG" if image_ext == ".png" else "PPM"
    _atomic_write(image_path, lambda tmp: img.save(tmp, format=fmt))
    doc = {
        "image": image_path.name,
        "mode": mode,
        "resolution": occ.resolution,
        "origin": list(occ.origin),
        "negate": int(negate),
        "occupied_thresh": occupied_thresh,
        "free_thresh": free_thresh,
    }
    _atomic_write(yaml_path, lambda tmp: tmp.write_text(yaml.safe_dump(doc, sort_keys=False)))
    return yaml_path
