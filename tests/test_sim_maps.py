"""Maps: map_server round trips (trinary, negate, scale, raw), image orientation, bad files, offices."""

import numpy as np
import pytest
import yaml
from PIL import Image

from sim.maps import FREE, OCCUPIED, UNKNOWN, MapError, OccupancyMap, load_map_yaml, save_map
from sim.office import generate_office


def _grid(seed=0, shape=(30, 40), levels=(FREE, OCCUPIED, UNKNOWN)):
    return np.random.default_rng(seed).choice(np.array(levels, dtype=np.int8), size=shape)


@pytest.mark.parametrize("negate", [False, True])
@pytest.mark.parametrize("ext", [".png", ".pgm"])
def test_trinary_round_trip(tmp_path, negate, ext):
    occ = OccupancyMap(_grid(), 0.05, (-2.0, 3.5, 0.0), name="t")
    path = save_map(occ, tmp_path / "m.yaml", mode="trinary", negate=negate, image_ext=ext)
    back = load_map_yaml(path)
    np.testing.assert_array_equal(back.grid, occ.grid)
    assert back.resolution == 0.05 and back.origin == (-2.0, 3.5, 0.0)
    doc = yaml.safe_load(path.read_text())
    assert doc["image"] == "m" + ext and doc["negate"] == int(negate)


def test_saved_trinary_uses_map_saver_values_and_top_row_is_largest_y(tmp_path):
    grid = np.full((4, 3), FREE, dtype=np.int8)
    grid[0, 0] = OCCUPIED  # lowest y, lowest x
    grid[3, 2] = UNKNOWN  # highest y, highest x
    save_map(OccupancyMap(grid, 0.1), tmp_path / "m.yaml")
    pixels = np.asarray(Image.open(tmp_path / "m.png"))
    assert pixels[3, 0] == 0  # bottom-left of the image = row 0 of the grid
    assert pixels[0, 2] == 205  # top-right = highest y
    assert pixels[1, 1] == 254


def test_scale_round_trip_keeps_intermediate_values(tmp_path):
    grid = _grid(1, levels=(FREE, OCCUPIED, UNKNOWN, 10, 37, 50, 81, 99))
    occ = OccupancyMap(grid, 0.05)
    back = load_map_yaml(save_map(occ, tmp_path / "m.yaml", mode="scale"))
    exact = np.isin(grid, (FREE, OCCUPIED, UNKNOWN))
    np.testing.assert_array_equal(back.grid[exact], grid[exact])
    assert np.abs(back.grid[~exact].astype(int) - grid[~exact]).max() <= 1  # 8-bit quantisation
    with pytest.raises(MapError, match="png"):
        save_map(occ, tmp_path / "n.yaml", mode="scale", image_ext=".pgm")


def test_raw_round_trip(tmp_path):
    occ = OccupancyMap(_grid(2, levels=(FREE, 20, OCCUPIED, UNKNOWN)), 0.05)
    back = load_map_yaml(save_map(occ, tmp_path / "m.yaml", mode="raw"))
    np.testing.assert_array_equal(back.grid, occ.grid)


def test_loading_follows_map_server_thresholds(tmp_path):
    # Hand-made image: p = (255 - v) / 255; occupied_thresh 0.65, free_thresh 0.25.
    values = np.array([[0, 80, 150, 200, 254]], dtype=np.uint8)
    Image.fromarray(values).save(tmp_path / "h.pgm")
    doc = {"image": "h.pgm", "resolution": 0.5, "origin": [0, 0, 0], "negate": 0,
           "occupied_thresh": 0.65, "free_thresh": 0.25}  # fmt: skip
    (tmp_path / "h.yaml").write_text(yaml.safe_dump(doc))
    assert load_map_yaml(tmp_path / "h.yaml").grid.tolist() == [[100, 100, UNKNOWN, 0, 0]]
    doc["mode"] = "scale"
    (tmp_path / "h.yaml").write_text(yaml.safe_dump(doc))
    # v = 150 -> p = 0.412 -> (0.412 - 0.25) / 0.4 * 100 = 40.4 -> 40
    assert load_map_yaml(tmp_path / "h.yaml").grid.tolist() == [[100, 100, 40, 0, 0]]
    doc.update(mode="trinary", negate=1)
    (tmp_path / "h.yaml").write_text(yaml.safe_dump(doc))
    # negate: p = v / 255 = 0, 0.31, 0.59, 0.78, 1.0
    assert load_map_yaml(tmp_path / "h.yaml").grid.tolist() == [[0, UNKNOWN, UNKNOWN, 100, 100]]


def test_unknown_and_occupied_cells_block():
    occ = OccupancyMap(np.array([[FREE, 49, 50, OCCUPIED, UNKNOWN]], dtype=np.int8), 1.0)
    assert occ.blocked.tolist() == [[0, 0, 1, 1, 1]]


@pytest.mark.parametrize(
    "yaml_text, match",
    [
        ("image: [unclosed", "not valid YAML"),
        ("- just\n- a list\n", "mapping"),
        ("image: m.png\nresolution: 0.05\n", "missing required"),
        ("image: m.png\nresolution: fast\norigin: [0, 0, 0]\n", "resolution must be a number"),
        ("image: m.png\nresolution: -1\norigin: [0, 0, 0]\n", "positive"),
        ("image: m.png\nresolution: 0.05\norigin: [0, 0]\n", "origin"),
        ("image: m.png\nresolution: 0.05\norigin: [0, 0, 0.5]\n", "yaw"),
        ("image: m.png\nresolution: 0.05\norigin: [0, 0, 0]\nmode: fancy\n", "mode"),
        ("image: m.png\nresolution: 0.05\norigin: [0, 0, 0]\nfree_thresh: 0.9\n", "free_thresh"),
        ("image: missing.png\nresolution: 0.05\norigin: [0, 0, 0]\n", "not found"),
        ("image: bad.png\nresolution: 0.05\norigin: [0, 0, 0]\n", "not a readable image"),
    ],
)
def test_bad_map_files_give_clear_errors(tmp_path, yaml_text, match):
    Image.fromarray(np.full((4, 4), 254, np.uint8)).save(tmp_path / "m.png")
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\nthis is not a png")
    (tmp_path / "map.yaml").write_text(yaml_text)
    with pytest.raises(MapError, match=match):
        load_map_yaml(tmp_path / "map.yaml")


def test_office_generator_is_seeded_and_office_sized():
    a, b, c = generate_office(3), generate_office(3), generate_office(4)
    np.testing.assert_array_equal(a.grid, b.grid)
    assert not np.array_equal(a.grid, c.grid)
    w, h = a.size_m
    assert 75 <= w <= 77 and 30 <= h <= 32
    free = (a.grid == FREE).mean()
    assert 0.5 < free < 0.95  # rooms and corridors, with walls and clutter
    assert (a.grid == UNKNOWN).any()  # the border around the building


@pytest.mark.parametrize("name", ["office_a", "office_b", "office_c"])
def test_checked_in_example_maps_load(name):
    from pathlib import Path

    import sim

    occ = load_map_yaml(Path(sim.__file__).parent / "maps" / f"{name}.yaml")
    assert occ.resolution == 0.05 and occ.shape == (620, 1520)
